//! Actuators <-> joints, and encoder counts <-> actuator angles <-> joint units.
//!
//! - Positions and velocities: `q = M m` and `m = M^-1 q` (M is lower-triangular, so
//!   its inverse is exact and lower-triangular too).
//! - Efforts, by virtual work (`tau_q . dq = tau_m . dm`): `tau_m = M^T tau_q` and
//!   `tau_q = M^-T tau_m`.
//! - Encoders: `m_i = counts_i * 2 pi / (counts_per_motor_rev_i * gear_ratio_i)`, and back
//!   by rounding to the nearest count.
//!
//! Here `m` are gearbox output shaft angles (rad), `q` joint positions (m or rad).

use crate::math::{ActuatorVector, CountVector, Counts, JointVector, N_JOINTS, Real};
use crate::model::RobotModel;
use core::fmt;

/// Joint positions (or velocities) from actuator angles (or rates): `q = M m`.
pub fn joints_from_actuators(model: &RobotModel, m: &ActuatorVector) -> JointVector {
    model.mixing * m
}

/// Actuator angles (or rates) from joint positions (or velocities): `m = M^-1 q`.
pub fn actuators_from_joints(model: &RobotModel, q: &JointVector) -> ActuatorVector {
    model.mixing_inv * q
}

/// Actuator torques from joint efforts (Nm or N): `tau_m = M^T tau_q`.
pub fn actuator_efforts_from_joint_efforts(
    model: &RobotModel,
    tau_q: &JointVector,
) -> ActuatorVector {
    model.mixing.tr_mul(tau_q)
}

/// Joint efforts from actuator torques: `tau_q = M^-T tau_m`.
pub fn joint_efforts_from_actuator_efforts(
    model: &RobotModel,
    tau_m: &ActuatorVector,
) -> JointVector {
    model.mixing_inv.tr_mul(tau_m)
}

/// Actuator angles (rad at the gearbox output) from motor encoder counts.
pub fn actuators_from_counts(model: &RobotModel, counts: &CountVector) -> ActuatorVector {
    ActuatorVector::from_fn(|i, _| counts[i] as Real * model.params().drives[i].rad_per_count())
}

/// A conversion to counts that cannot be represented.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CountsError {
    /// Joint `joint` (0-based) is NaN or infinite.
    NonFiniteJoint {
        /// 0-based joint index.
        joint: usize,
    },
    /// Actuator `actuator` (0-based) is NaN, infinite or beyond +-2^53 counts.
    Unrepresentable {
        /// 0-based actuator index.
        actuator: usize,
    },
}

impl fmt::Display for CountsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CountsError::NonFiniteJoint { joint } => {
                write!(f, "joint q{}: value is not a finite number", joint + 1)
            }
            CountsError::Unrepresentable { actuator } => write!(
                f,
                "actuator m{}: value cannot be expressed in encoder counts (not finite or beyond 2^53 counts)",
                actuator + 1
            ),
        }
    }
}

impl core::error::Error for CountsError {}

/// The largest count magnitude accepted (2^53: every integer below it is exact in f64).
const MAX_COUNTS: Real = 9_007_199_254_740_992.0;

/// Motor encoder counts (nearest) from actuator angles. Fails on NaN, infinity or a
/// value beyond +-2^53 counts instead of producing a wrong count.
pub fn counts_from_actuators(
    model: &RobotModel,
    m: &ActuatorVector,
) -> Result<CountVector, CountsError> {
    let mut out = [0 as Counts; N_JOINTS];
    for i in 0..N_JOINTS {
        let c = libm::round(m[i] / model.params().drives[i].rad_per_count());
        if !c.is_finite() || c.abs() > MAX_COUNTS {
            return Err(CountsError::Unrepresentable { actuator: i });
        }
        out[i] = c as Counts;
    }
    Ok(out)
}

/// Joint positions from motor encoder counts: `q = M (counts * rad_per_count)`.
pub fn joints_from_counts(model: &RobotModel, counts: &CountVector) -> JointVector {
    joints_from_actuators(model, &actuators_from_counts(model, counts))
}

/// Motor encoder counts (nearest) that realise joint positions `q`.
pub fn counts_from_joints(model: &RobotModel, q: &JointVector) -> Result<CountVector, CountsError> {
    // Checked first: the matrix product would spread one NaN over every actuator.
    if let Some(joint) = q.iter().position(|v| !v.is_finite()) {
        return Err(CountsError::NonFiniteJoint { joint });
    }
    counts_from_actuators(model, &actuators_from_joints(model, q))
}

/// Resolution of each actuator at its gearbox output, degrees per count
/// (the paper's robot: 360 / 958 000 = 3.76e-4 deg, which the paper rounds to 3.7e-4).
pub fn actuator_resolution_deg(model: &RobotModel) -> ActuatorVector {
    ActuatorVector::from_fn(|i, _| model.params().drives[i].rad_per_count().to_degrees())
}

/// Change of joint `i` (m or rad) for one count of its own actuator `i` (the diagonal
/// of `M` times the actuator resolution).
pub fn joint_resolution(model: &RobotModel) -> JointVector {
    JointVector::from_fn(|i, _| model.mixing[(i, i)] * model.params().drives[i].rad_per_count())
}
