//! What a session is built from, in one place: the configuration resolved into settings,
//! the robot model, the collision scene (the MIRD phantom, a mesh, or a CT scan placed by
//! its registration), the planner that goes with it, and the board (the simulated daemon
//! with a random key, or the real board's key). Used by `demo`, `teleop`, `replay`, the
//! Slicer workflow and the system tests.

use crate::config::Config;
use crate::error::AppError;
use crate::settings::Settings;
use crate::slicer::Planner;
use collision::scene::Scene;
use hps_controller::daemon::{DaemonHandle, SimBoard, start_sim};
use kinematics::RobotModel;
use std::path::Path;
use std::sync::Arc;

/// The robot model of a configuration.
pub fn model(cfg: &Config) -> Result<RobotModel, AppError> {
    RobotModel::new(cfg.robot).map_err(AppError::Model)
}

/// Builds the collision scene of a configuration (1-2 s for the MIRD phantom; a CT
/// patient is loaded, segmented and placed by [`crate::ct::build`]).
pub fn build_scene(cfg: &Config) -> Result<Arc<Scene>, AppError> {
    Ok(build_session_scene(cfg)?.0)
}

/// [`build_scene`] with, for a CT patient, its placement for `/ct/registration`
/// (`SessionOptions::ct_registration`).
pub fn build_session_scene(
    cfg: &Config,
) -> Result<(Arc<Scene>, Option<crate::recording::CtRegistration>), AppError> {
    let s = build_session(cfg)?;
    Ok((s.scene, s.ct_registration))
}

/// A session's scene and what comes with it.
pub struct SessionScene {
    /// The collision scene.
    pub scene: Arc<Scene>,
    /// For a CT patient, its placement for `/ct/registration`.
    pub ct_registration: Option<crate::recording::CtRegistration>,
    /// The planner of Slicer's TARGETING: the imaging planner on a scan, else the
    /// phantom planner on the scene.
    pub planner: Planner,
}

/// Builds the scene of a configuration ([`build_scene`]) with its placement record and
/// its planner.
pub fn build_session(cfg: &Config) -> Result<SessionScene, AppError> {
    if cfg.scene.ct.is_some() {
        let ct = crate::ct::build(cfg, &indicatif::ProgressBar::hidden())?;
        return Ok(SessionScene {
            planner: ct.planner(),
            scene: ct.scene,
            ct_registration: Some(ct.registration),
        });
    }
    let mut sc = cfg.scene.scene.clone();
    sc.robot.model = cfg.robot;
    let scene = Arc::new(Scene::new(&sc)?);
    Ok(SessionScene {
        planner: Planner::phantom(scene.clone()),
        scene,
        ct_registration: None,
    })
}

/// The resolved settings of a configuration.
pub fn settings(cfg: &Config) -> Result<Settings, AppError> {
    Ok(Settings::resolve(cfg)?)
}

/// A random pre-shared key for a simulated board (the OS CSPRNG; an error, never a
/// predictable key, when it fails).
pub fn random_key() -> Result<Vec<u8>, AppError> {
    protocol::random::bytes::<32>()
        .map(|k| k.to_vec())
        .map_err(|e| AppError::Key(e.to_string()))
}

/// Starts the real board daemon with its mock FPGA plant on a loopback port.
pub fn start_sim_board(key: &[u8]) -> Result<DaemonHandle<SimBoard>, AppError> {
    start_sim(
        &hps_controller::config::Config::simulation(),
        key,
        "127.0.0.1:0",
    )
    .map_err(|e| AppError::Board(e.to_string()))
}

/// The pre-shared key of the link: `link.key` (hex) or the hex file `link.key_file`.
pub fn link_key(cfg: &Config) -> Result<Vec<u8>, AppError> {
    use protocol::auth::{key_from_hex, load_key_file};
    let key = if !cfg.link.key.is_empty() {
        key_from_hex(&cfg.link.key, "link.key")
    } else if !cfg.link.key_file.is_empty() {
        load_key_file(Path::new(&cfg.link.key_file))
    } else {
        return Err(AppError::Key(
            "set link.key or link.key_file (hex) to talk to a board".into(),
        ));
    };
    key.map_err(|e| AppError::Key(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn the_link_key_file_must_be_private_and_the_key_long_enough() {
        let dir = std::env::temp_dir().join(format!("ctbot-linkkey-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let p = dir.join("link.hex");
        std::fs::write(&p, "5a".repeat(32)).expect("write");
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        let mut cfg = Config::default();
        cfg.link.key_file = p.display().to_string();
        let e = link_key(&cfg).expect_err("a 0644 key file is refused");
        assert!(e.to_string().contains("chmod 600"), "{e}");
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).expect("chmod");
        assert_eq!(link_key(&cfg).expect("a private key file"), vec![0x5a; 32]);
        cfg.link.key_file.clear();
        cfg.link.key = "5a".repeat(16);
        let e = link_key(&cfg).expect_err("16 bytes are too short");
        assert!(e.to_string().contains("too short"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
