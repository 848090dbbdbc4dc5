//! A shared coarse MIRD scene (built once; debug builds are slow).

use collision::{PatientConfig, PhantomConfig, Scene, SceneConfig, SdfConfig};
use std::sync::OnceLock;

/// Coarse settings: organs at 6 mm, skin at 15 mm, distance field at 10 mm.
pub fn test_config() -> SceneConfig {
    SceneConfig {
        patient: PatientConfig::Mird(PhantomConfig {
            organ_resolution: 0.006,
            skin_resolution: 0.015,
        }),
        sdf: SdfConfig {
            step: 0.01,
            pad: 0.04,
            exact_band: 0.045,
        },
        ..Default::default()
    }
}

/// The shared scene.
pub fn scene() -> &'static Scene {
    static S: OnceLock<Scene> = OnceLock::new();
    S.get_or_init(|| Scene::new(&test_config()).expect("test scene"))
}

/// Index of the structure with this name.
pub fn structure(scene: &Scene, name: &str) -> usize {
    scene
        .structures()
        .iter()
        .position(|s| s.name == name)
        .expect("structure exists")
}

/// A fresh temporary directory for one test.
pub fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("collision-it-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}
