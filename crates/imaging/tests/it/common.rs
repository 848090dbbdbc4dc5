//! Shared test data: a small synthetic CT, generated once per test binary.

use imaging::synth::{SynthCt, mird_ct};
use imaging::volume::Volume;
use std::sync::OnceLock;

/// Settings of the shared synthetic CT: 2.5 mm voxels over z 300..690 mm.
pub fn synth_options() -> SynthCt {
    SynthCt::default()
}

/// The shared synthetic CT and its nodule label map.
pub fn ct() -> &'static (Volume, Volume) {
    static CT: OnceLock<(Volume, Volume)> = OnceLock::new();
    CT.get_or_init(|| mird_ct(&synth_options()))
}

/// A fresh temporary directory under the system temp dir.
pub fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("ctbot-imaging-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// A small CT (5 mm voxels, 20 slices) for the DICOM error tests.
pub fn small_ct() -> Volume {
    mird_ct(&SynthCt {
        spacing_mm: [5.0, 5.0, 5.0],
        z_range_mm: [500.0, 595.0],
        supersample: 1,
        ..SynthCt::default()
    })
    .0
}
