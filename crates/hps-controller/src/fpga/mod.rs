//! The FPGA register map of the DE0-Nano-SoC design, and [`FpgaBoard`], which
//! implements [`Board`] on top of any 32-bit register space ([`RegisterIo`]).
//!
//! This is the only module that names registers, offsets or bit positions. The register
//! spaces themselves are in [`mmap`]: `/dev/mem` (the real board) or a shared file that
//! another process can play the FPGA on.
//!
//! All offsets are relative to the HPS-to-FPGA lightweight bridge at
//! [`LW_BRIDGE_BASE`]; every access is a 32-bit volatile read or write, and each PIO's
//! data register is at +0 of its 16-byte slot. The offsets are hexadecimal, copied
//! exactly from the design (they look decimal).

pub mod mmap;

use crate::hal::{Board, BoardError, BoardErrorKind, Inputs, MAX_DUTY, N_ADC};
use crate::{N_AUX, N_AXES};

/// Physical base of the lightweight HPS-to-FPGA bridge.
pub const LW_BRIDGE_BASE: u64 = 0xFF20_0000;
/// Span of the bridge mapped by the backends (2 MiB).
pub const LW_BRIDGE_SPAN: usize = 0x20_0000;

/// System id register (R): reads [`SYSID_VALUE`] on the right bitstream.
pub const SYSID: u32 = 0x10000;
/// Expected system id.
pub const SYSID_VALUE: u32 = 0xACD5_1302;
/// Board LEDs (W8).
pub const LED_PIO: u32 = 0x10040;
/// Direction bits of the 8 H-bridges (W8), see [`direction_bits`].
pub const GPIO_PIO_1: u32 = 0x20160;
/// Reset/disable mask (W32), passed through the heartbeat block, see [`reset_mask`].
pub const QUAD_RESET_PIO: u32 = 0x20270;
/// Motor encoder counters 0..7 (R32, signed, x4 quadrature).
pub const QUAD_PIO: [u32; N_AXES] = [
    0x20380, 0x20490, 0x20500, 0x20610, 0x20720, 0x20830, 0x20940, 0x21050,
];
/// Auxiliary (joint-side) encoder counters 8..11 (R32).
pub const QUAD_AUX_PIO: [u32; N_AUX] = [0x21060, 0x21070, 0x21080, 0x21090];
/// PWM duty 0..7 (W32, bits `[10:0]`; 11-bit counter at 50 MHz = 24.41 kHz).
pub const PWM_PIO: [u32; N_AXES] = [
    0x22840, 0x22950, 0x23060, 0x23170, 0x23280, 0x23390, 0x23400, 0x23510,
];
/// Limit switch lines (R8).
pub const LIMIT_PIO: u32 = 0x23610;
/// FPGA watchdog (W32): toggle bit 0 at least every 15 ms.
pub const HEARTBEAT: u32 = 0x23710;
/// Emergency-stop input (R1).
pub const E_STOP: u32 = 0x23810;
/// LTC2308 ADC: write +0 to start a conversion, read +4*i for channel i (bits `[11:0]`).
pub const ADC_0: u32 = 0x23900;

/// Bits of [`QUAD_RESET_PIO`] and what the heartbeat block forces.
pub mod reset_mask {
    /// Bits `[7:0]`: force PWM 0..7 low.
    pub const PWM_OFF: u32 = 0x0000_00FF;
    /// Bits `[19:8]`: zero encoder counters 0..11.
    pub const ENCODERS_ZERO: u32 = 0x000F_FF00;
    /// Bits `[27:20]`: hold the (unused) FPGA PIDs in reset.
    pub const FPGA_PID_RESET: u32 = 0x0FF0_0000;
    /// Bit 28: reset the clock divider.
    pub const CLOCK_DIV_RESET: u32 = 0x1000_0000;
    /// Disable mask used by the daemon: PWM off and FPGA PIDs in reset, encoders KEPT.
    pub const DISABLE: u32 = PWM_OFF | FPGA_PID_RESET;
    /// What the watchdog / e-stop force: everything (encoders zeroed too).
    pub const FULL: u32 = PWM_OFF | ENCODERS_ZERO | FPGA_PID_RESET | CLOCK_DIV_RESET;
}

/// Direction byte for [`GPIO_PIO_1`] from signed commands: motor j < 4 uses bit j+4,
/// set when u >= 0; motor j >= 4 uses bit j-4, set when u < 0 (inverted polarity).
pub fn direction_bits(duty: &[i16; N_AXES]) -> u8 {
    let mut b = 0u8;
    for (j, &u) in duty.iter().enumerate() {
        if j < 4 {
            if u >= 0 {
                b |= 1 << (j + 4);
            }
        } else if u < 0 {
            b |= 1 << (j - 4);
        }
    }
    b
}

/// Inverse of [`direction_bits`] for a register observer (mock FPGA, tests): the sign
/// of each axis' command.
pub fn signs_from_direction_bits(bits: u8) -> [i8; N_AXES] {
    let mut s = [0i8; N_AXES];
    for (j, v) in s.iter_mut().enumerate() {
        let positive = if j < 4 {
            bits & (1 << (j + 4)) != 0
        } else {
            bits & (1 << (j - 4)) == 0
        };
        *v = if positive { 1 } else { -1 };
    }
    s
}

/// A 32-bit register space, addressed by byte offset from the bridge base.
pub trait RegisterIo {
    /// Volatile 32-bit read.
    fn read32(&self, offset: u32) -> u32;
    /// Volatile 32-bit write.
    fn write32(&mut self, offset: u32, value: u32);
}

/// A register space in ordinary memory (tests, benchmarks): a zeroed
/// [`LW_BRIDGE_SPAN`]-byte window.
pub struct MemoryRegisters {
    words: Vec<u32>,
}

impl Default for MemoryRegisters {
    fn default() -> Self {
        MemoryRegisters {
            words: vec![0; LW_BRIDGE_SPAN / 4],
        }
    }
}

impl RegisterIo for MemoryRegisters {
    fn read32(&self, offset: u32) -> u32 {
        self.words.get(offset as usize / 4).copied().unwrap_or(0)
    }
    fn write32(&mut self, offset: u32, value: u32) {
        if let Some(w) = self.words.get_mut(offset as usize / 4) {
            *w = value;
        }
    }
}

/// Errors of the register-backed board.
#[derive(Debug, thiserror::Error)]
pub enum FpgaError {
    /// Mapping the register space failed.
    #[error("mapping {what}: {source}")]
    Map {
        /// What was mapped.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The system id register does not hold [`SYSID_VALUE`].
    #[error("system id {found:#010x} is not {SYSID_VALUE:#010x}: wrong FPGA bitstream")]
    WrongSysId {
        /// What was read.
        found: u32,
    },
}

impl BoardError for FpgaError {
    fn kind(&self) -> BoardErrorKind {
        match self {
            FpgaError::Map { .. } => BoardErrorKind::Io,
            FpgaError::WrongSysId { .. } => BoardErrorKind::WrongHardware,
        }
    }
}

/// [`Board`] over a register space.
pub struct FpgaBoard<R: RegisterIo> {
    regs: R,
    heartbeat: u32,
    /// ADC channels to convert (the original skipped channel 7).
    adc_channels: usize,
}

impl<R: RegisterIo> FpgaBoard<R> {
    /// Wraps a register space. With `check_sysid`, refuses a bitstream whose system id is
    /// not [`SYSID_VALUE`]. Leaves the outputs disabled.
    pub fn new(mut regs: R, check_sysid: bool) -> Result<Self, FpgaError> {
        if check_sysid {
            let found = regs.read32(SYSID);
            if found != SYSID_VALUE {
                return Err(FpgaError::WrongSysId { found });
            }
        }
        regs.write32(QUAD_RESET_PIO, reset_mask::DISABLE);
        for &o in &PWM_PIO {
            regs.write32(o, 0);
        }
        Ok(FpgaBoard {
            regs,
            heartbeat: 0,
            adc_channels: N_ADC,
        })
    }

    /// The register space (e.g. to inspect a file-backed one).
    pub fn registers(&self) -> &R {
        &self.regs
    }
}

impl<R: RegisterIo> Board for FpgaBoard<R> {
    type Error = FpgaError;

    fn read_inputs(&mut self, out: &mut Inputs) -> Result<(), FpgaError> {
        for (v, &o) in out.encoders.iter_mut().zip(QUAD_PIO.iter()) {
            *v = self.regs.read32(o) as i32;
        }
        for (v, &o) in out.aux.iter_mut().zip(QUAD_AUX_PIO.iter()) {
            *v = self.regs.read32(o) as i32;
        }
        out.limit_lines = (self.regs.read32(LIMIT_PIO) & 0xFF) as u8;
        out.estop = self.regs.read32(E_STOP) & 1 != 0;
        // Start a conversion; each channel read stalls until its value is ready.
        self.regs.write32(ADC_0, 0);
        for (i, v) in out.adc.iter_mut().enumerate().take(self.adc_channels) {
            *v = (self.regs.read32(ADC_0 + 4 * i as u32) & 0x0FFF) as u16;
        }
        Ok(())
    }

    fn write_pwm(&mut self, duty: &[i16; N_AXES]) -> Result<(), FpgaError> {
        // Direction first, then magnitudes, so a motor never runs with a stale direction
        // at the new duty for longer than one register write.
        self.regs.write32(GPIO_PIO_1, direction_bits(duty) as u32);
        for (&u, &o) in duty.iter().zip(PWM_PIO.iter()) {
            let mag = u.unsigned_abs().min(MAX_DUTY) as u32;
            self.regs.write32(o, mag & 0x7FF);
        }
        Ok(())
    }

    fn set_disabled(&mut self, disabled: bool) -> Result<(), FpgaError> {
        self.regs.write32(
            QUAD_RESET_PIO,
            if disabled { reset_mask::DISABLE } else { 0 },
        );
        Ok(())
    }

    fn pet_watchdog(&mut self) -> Result<(), FpgaError> {
        self.heartbeat ^= 1;
        self.regs.write32(HEARTBEAT, self.heartbeat);
        Ok(())
    }

    fn set_leds(&mut self, leds: u8) -> Result<(), FpgaError> {
        self.regs.write32(LED_PIO, leds as u32);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    #[derive(Default)]
    struct MapRegs(HashMap<u32, u32>);
    impl RegisterIo for MapRegs {
        fn read32(&self, o: u32) -> u32 {
            self.0.get(&o).copied().unwrap_or(0)
        }
        fn write32(&mut self, o: u32, v: u32) {
            self.0.insert(o, v);
        }
    }

    #[test]
    fn direction_polarity_matches_the_board() {
        // All positive: bits 4..7 set (motors 0..3), bits 0..3 clear (motors 4..7).
        assert_eq!(direction_bits(&[1; 8]), 0xF0);
        assert_eq!(direction_bits(&[-1; 8]), 0x0F);
        assert_eq!(direction_bits(&[0; 8]), 0xF0);
        let d = [5, -5, 5, -5, 5, -5, 5, -5];
        assert_eq!(
            signs_from_direction_bits(direction_bits(&d)),
            [1, -1, 1, -1, 1, -1, 1, -1]
        );
    }

    #[test]
    fn board_writes_registers_and_checks_sysid() {
        assert!(matches!(
            FpgaBoard::new(MapRegs::default(), true),
            Err(FpgaError::WrongSysId { found: 0 })
        ));
        let mut regs = MapRegs::default();
        regs.write32(SYSID, SYSID_VALUE);
        regs.write32(QUAD_PIO[2], (-5i32) as u32);
        regs.write32(E_STOP, 1);
        let mut b = FpgaBoard::new(regs, true).expect("sysid ok");
        assert_eq!(b.registers().read32(QUAD_RESET_PIO), reset_mask::DISABLE);
        b.write_pwm(&[3000, -100, 0, 0, 7, 0, 0, -2047])
            .expect("write");
        assert_eq!(b.registers().read32(PWM_PIO[0]), 2047, "clamped to 11 bits");
        assert_eq!(b.registers().read32(PWM_PIO[1]), 100);
        assert_eq!(b.registers().read32(PWM_PIO[7]), 2047);
        let mut inp = Inputs::default();
        b.read_inputs(&mut inp).expect("read");
        assert_eq!(inp.encoders[2], -5);
        assert!(inp.estop);
        b.pet_watchdog().expect("pet");
        let h1 = b.registers().read32(HEARTBEAT);
        b.pet_watchdog().expect("pet");
        assert_ne!(h1, b.registers().read32(HEARTBEAT), "heartbeat toggles");
        b.set_disabled(false).expect("enable");
        assert_eq!(b.registers().read32(QUAD_RESET_PIO), 0);
        assert_eq!(
            reset_mask::DISABLE,
            0x0FF0_00FF,
            "the firmware's fault mask"
        );
    }
}
