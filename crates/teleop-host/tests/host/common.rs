//! Shared helpers.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A fresh, empty directory under the system temp dir (short path: UNIX sockets live here).
pub fn temp_dir(tag: &str) -> PathBuf {
    let n = COUNTER.fetch_add(1, Ordering::SeqCst);
    let d = std::env::temp_dir().join(format!("ctb-{}-{tag}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create temp dir");
    d
}

/// A synthetic chest CT of the MIRD phantom (2.5 mm voxels, 18 cm of the chest around
/// the demo's lung target, no nodule) written as `dir/chest.nrrd`; the path and the
/// volume.
pub fn write_chest_ct(dir: &std::path::Path) -> (PathBuf, imaging::volume::Volume) {
    use imaging::synth::{SynthCt, mird_ct};
    let (v, _) = mird_ct(&SynthCt {
        z_range_mm: [480.0, 660.0],
        supersample: 1,
        nodule: None,
        ..SynthCt::default()
    });
    let p = dir.join("chest.nrrd");
    imaging::io::nrrd::write_nrrd(&v, &p, false).expect("write NRRD");
    (p, v)
}
