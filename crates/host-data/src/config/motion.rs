//! The loop law's tuning resolved from a validated configuration: what `ctbot`'s loop and
//! the Python module's `TeleopStep` both take, so the two read the file the same way.

use super::{Config, ConfigError};
use kinematics::{RobotModel, Rotation3};
use teleop_core::teleop::TeleopParams;

/// The robot model, the loop law's tuning and the collision gate's margin.
#[derive(Clone, Debug)]
pub struct MotionSettings {
    /// The robot model.
    pub model: RobotModel,
    /// The loop law's tuning.
    pub teleop: TeleopParams,
    /// The collision gate's margin (m).
    pub margin: f64,
}

/// Rotation robot base <- patient axes: the `[registration]`'s (base <- LPS) when one is
/// configured, otherwise base <- scene frame.
fn patient_rotation(cfg: &Config) -> Result<Rotation3, ConfigError> {
    if let Some(reg) = &cfg.registration {
        let r = &reg.rotation;
        let m = nalgebra::Matrix3::from_fn(|i, j| r[i][j]);
        return Ok(Rotation3::from_matrix_unchecked(m));
    }
    let base = cfg.scene.base.pose().map_err(|e| ConfigError::Invalid {
        key: "scene.base".into(),
        message: e.to_string(),
    })?;
    Ok(base.rotation.inverse())
}

/// Resolves `[robot]`, `[limits]`, `[motion]` and the patient frame of a validated
/// configuration.
pub fn motion_settings(cfg: &Config) -> Result<MotionSettings, ConfigError> {
    let model = RobotModel::new(cfg.robot).map_err(|e| ConfigError::Invalid {
        key: "robot".into(),
        message: e.to_string(),
    })?;
    let l = &cfg.limits;
    Ok(MotionSettings {
        model,
        teleop: TeleopParams {
            max_speed: l.cartesian_speed_max_m_s,
            max_angular_speed: l.angular_speed_max_rad_s,
            insertion_step: l.insertion_step_m,
            decelerate_condition: l.singularity.decelerate_condition,
            halt_condition: l.singularity.halt_condition,
            slow_distance: l.collision.slow_distance_m,
            stop_distance: l.collision.stop_distance_m,
            collision_rate: l.collision.rate_per_m,
            solver: cfg.motion.solver,
            qp: cfg.motion.qp,
            frame: cfg.motion.frame,
            patient_rotation: patient_rotation(cfg)?,
            pivot_offset: cfg.motion.pivot.then_some(cfg.motion.pivot_offset_m),
            ..TeleopParams::default()
        },
        margin: l.collision.margin_m,
    })
}
