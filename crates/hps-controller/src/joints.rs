//! The joints' box of the board's kinematic model, read from motor counts through the
//! mixing inverse (so coupled motors cannot combine into a joint beyond its limit): what
//! the server's setpoint checks and the loop's homing check both measure against.

use crate::N_AXES;
use kinematics::{N_JOINTS, RobotModel, mixing};

/// The joint limits of a model, each widened by a tolerance (m or rad).
#[derive(Clone, Copy, Debug)]
pub struct JointBox {
    model: RobotModel,
    lower: [f64; N_JOINTS],
    upper: [f64; N_JOINTS],
}

impl JointBox {
    /// The limits of `model`, joint `j` widened by `tolerance(j)`.
    pub fn new(model: &RobotModel, tolerance: impl Fn(usize) -> f64) -> Self {
        let lo = model.lower_limits();
        let hi = model.upper_limits();
        JointBox {
            model: *model,
            lower: core::array::from_fn(|j| lo[j] - tolerance(j)),
            upper: core::array::from_fn(|j| hi[j] + tolerance(j)),
        }
    }

    /// How far each joint at motor counts `counts` is beyond its widened limit (0 inside).
    pub fn beyond(&self, counts: &[i64; N_AXES]) -> [f64; N_JOINTS] {
        let mut m: kinematics::CountVector = [0; N_JOINTS];
        m.copy_from_slice(&counts[..N_JOINTS]);
        let q = mixing::joints_from_counts(&self.model, &m);
        core::array::from_fn(|j| (self.lower[j] - q[j]).max(q[j] - self.upper[j]).max(0.0))
    }
}
