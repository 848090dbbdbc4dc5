//! Memory-mapped register spaces: `/dev/mem` on the board, or a plain file of
//! [`LW_BRIDGE_SPAN`] bytes that another process maps too (hardware-in-the-loop, or a
//! test observing the PWM registers from outside).

use super::{FpgaError, LW_BRIDGE_BASE, LW_BRIDGE_SPAN, RegisterIo};
use memmap2::{MmapOptions, MmapRaw};
use std::fs::OpenOptions;
use std::path::Path;

/// A mapped register window; all accesses are aligned 32-bit volatile operations.
pub struct MappedRegisters {
    map: MmapRaw,
}

impl MappedRegisters {
    /// Maps the lightweight bridge through `/dev/mem` (O_RDWR | O_SYNC). Needs root or
    /// CAP_SYS_RAWIO.
    pub fn devmem() -> Result<Self, FpgaError> {
        use std::os::unix::fs::OpenOptionsExt;
        let what = || format!("/dev/mem at {LW_BRIDGE_BASE:#x}");
        let f = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_SYNC)
            .open("/dev/mem")
            .map_err(map_err(&what))?;
        let map = MmapOptions::new()
            .offset(LW_BRIDGE_BASE)
            .len(LW_BRIDGE_SPAN)
            .map_raw(&f)
            .map_err(map_err(&what))?;
        Ok(MappedRegisters { map })
    }

    /// Maps a register file, creating it (zero-filled, [`LW_BRIDGE_SPAN`] bytes) if needed.
    pub fn file(path: &Path) -> Result<Self, FpgaError> {
        let what = || format!("register file {}", path.display());
        let f = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(map_err(&what))?;
        let len = f.metadata().map_err(map_err(&what))?.len();
        if len < LW_BRIDGE_SPAN as u64 {
            f.set_len(LW_BRIDGE_SPAN as u64).map_err(map_err(&what))?;
        }
        let map = MmapOptions::new()
            .len(LW_BRIDGE_SPAN)
            .map_raw(&f)
            .map_err(map_err(&what))?;
        Ok(MappedRegisters { map })
    }

    fn ptr(&self, offset: u32) -> Option<*mut u32> {
        let o = offset as usize;
        if !o.is_multiple_of(4) || o + 4 > self.map.len() {
            return None;
        }
        // SAFETY: o + 4 <= len, so the pointer stays inside the mapping; it is 4-aligned
        // because the mapping is page-aligned and o % 4 == 0.
        Some(unsafe { self.map.as_mut_ptr().add(o) }.cast::<u32>())
    }
}

impl RegisterIo for MappedRegisters {
    fn read32(&self, offset: u32) -> u32 {
        match self.ptr(offset) {
            // SAFETY: in-bounds, aligned pointer into a live mapping (see `ptr`). Volatile
            // because the other side (FPGA or another process) changes it.
            Some(p) => u32::from_le(unsafe { p.read_volatile() }),
            None => 0,
        }
    }

    fn write32(&mut self, offset: u32, value: u32) {
        if let Some(p) = self.ptr(offset) {
            // SAFETY: as in read32.
            unsafe { p.write_volatile(value.to_le()) };
        }
    }
}

/// The error of a failed open/map step, naming what was being mapped.
fn map_err(what: &dyn Fn() -> String) -> impl Fn(std::io::Error) -> FpgaError + '_ {
    move |source| FpgaError::Map {
        what: what(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_registers_are_shared_between_mappings() {
        let path = std::env::temp_dir().join(format!("hps-regs-{}.bin", std::process::id()));
        let mut a = MappedRegisters::file(&path).expect("map a");
        let b = MappedRegisters::file(&path).expect("map b");
        a.write32(0x22840, 1234);
        assert_eq!(b.read32(0x22840), 1234, "another mapping sees the write");
        assert_eq!(a.read32(LW_BRIDGE_SPAN as u32), 0, "out of range reads 0");
        assert_eq!(
            std::fs::metadata(&path).expect("meta").len(),
            LW_BRIDGE_SPAN as u64
        );
        drop((a, b));
        let _ = std::fs::remove_file(&path);
    }
}
