//! The robot as data: modified-DH rows, joint types and limits, the actuator-to-joint
//! mixing matrix and the drive train of every axis.
//!
//! Convention (Craig, modified DH), as the paper writes it:
//! `T[n+1] = T[n] * Rx(alpha) * Tx(a) * Rz(theta) * Tz(d)`, where for a revolute joint
//! `theta = theta_offset + q` and for a prismatic joint `d = d_offset + q`.

use crate::math::{Matrix7, N_JOINTS, Real};
use core::f64::consts::{FRAC_PI_2, PI};
use core::fmt;

/// Whether a joint turns (rad) or slides (m).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(rename_all = "lowercase")
)]
pub enum JointKind {
    /// Rotation about the frame's z axis; q adds to `theta`.
    Revolute,
    /// Translation along the frame's z axis; q adds to `d`.
    Prismatic,
}

/// One modified-DH row. For a joint row, `theta` or `d` is the offset to which q adds.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct DhRow {
    /// Link length along the previous x axis (m).
    pub a: Real,
    /// Link twist about the previous x axis (rad).
    pub alpha: Real,
    /// Offset along the new z axis (m).
    pub d: Real,
    /// Rotation about the new z axis (rad).
    pub theta: Real,
}

/// One joint: its type, its DH row and its position limits (m or rad).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct Joint {
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// The DH row; the joint variable adds to `theta` (revolute) or `d` (prismatic).
    pub dh: DhRow,
    /// Lower position limit (m or rad).
    pub lower: Real,
    /// Upper position limit (m or rad).
    pub upper: Real,
}

/// The drive train of one actuator: encoder on the motor shaft, then a gearbox.
///
/// `actuator angle (rad) = counts * 2 pi / (counts_per_motor_rev * gear_ratio)`.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct Drive {
    /// Encoder counts per motor revolution after x4 quadrature decoding (E4T: 500 lines
    /// -> 2000).
    pub counts_per_motor_rev: Real,
    /// Gearbox reduction, motor turns per output turn (Maxon 370805: 479).
    pub gear_ratio: Real,
}

impl Drive {
    /// The drive of every axis of the paper's robot: E4T 500-line encoder (x4) and a
    /// 479:1 planetary gearbox.
    pub const PAPER: Drive = Drive {
        counts_per_motor_rev: 2000.0,
        gear_ratio: 479.0,
    };

    /// Counts per revolution of the gearbox output shaft.
    pub fn counts_per_output_rev(&self) -> Real {
        self.counts_per_motor_rev * self.gear_ratio
    }

    /// Radians of the output shaft per encoder count.
    pub fn rad_per_count(&self) -> Real {
        2.0 * PI / self.counts_per_output_rev()
    }
}

/// Everything that defines a robot model, as plain data (what the host loads from TOML).
/// Validate it into a [`RobotModel`] with [`RobotModel::new`].
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub struct ModelParams {
    /// Joints 1..7, base to tip.
    pub joints: [Joint; N_JOINTS],
    /// The fixed tool row from frame 7 to the needle tip (frame 8).
    pub tool: DhRow,
    /// Mixing matrix, row-major: `q = M m`, rows are joints, columns actuators. Must be
    /// lower-triangular with a non-zero diagonal.
    pub mixing: [[Real; N_JOINTS]; N_JOINTS],
    /// Drive train of each actuator m1..m7.
    pub drives: [Drive; N_JOINTS],
}

const fn joint(
    kind: JointKind,
    a: Real,
    alpha: Real,
    d: Real,
    theta: Real,
    lo: Real,
    hi: Real,
) -> Joint {
    Joint {
        kind,
        dh: DhRow { a, alpha, d, theta },
        lower: lo,
        upper: hi,
    }
}

/// Limit of the cable-driven joints q4..q6 (rad), +-50 deg.
const ARM_LIMIT: Real = 0.872;

impl ModelParams {
    /// The paper's robot: Table I (DH), Table II (mixing), Maxon RE + 479:1 + E4T drives
    /// on every axis, and our default joint limits (q1, q2 +-0.15 m, q3 +-pi,
    /// q4..q6 +-0.872 rad, q7 0..0.10 m).
    pub const PAPER: ModelParams = ModelParams {
        joints: [
            joint(JointKind::Prismatic, 0.0, FRAC_PI_2, 0.0, 0.0, -0.15, 0.15),
            joint(JointKind::Prismatic, 0.0, -FRAC_PI_2, 0.0, 0.0, -0.15, 0.15),
            joint(JointKind::Revolute, 0.0, 0.0, 0.0, 0.0, -PI, PI),
            joint(
                JointKind::Revolute,
                0.0,
                FRAC_PI_2,
                0.0,
                FRAC_PI_2,
                -ARM_LIMIT,
                ARM_LIMIT,
            ),
            joint(
                JointKind::Revolute,
                0.08,
                FRAC_PI_2,
                0.0,
                0.0,
                -ARM_LIMIT,
                ARM_LIMIT,
            ),
            joint(
                JointKind::Revolute,
                0.08,
                FRAC_PI_2,
                0.0,
                -FRAC_PI_2,
                -ARM_LIMIT,
                ARM_LIMIT,
            ),
            joint(
                JointKind::Prismatic,
                0.0557,
                -FRAC_PI_2,
                0.0274,
                0.0,
                0.0,
                0.10,
            ),
        ],
        tool: DhRow {
            a: 0.0,
            alpha: 0.0,
            d: 0.115,
            theta: FRAC_PI_2,
        },
        mixing: [
            [5.73e-3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 5.73e-3, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.24, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.45, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, -0.35, 0.45, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.94, -0.62, 0.79, 0.0],
            [0.0, 0.0, 0.0, -5.26e-3, 3.23e-3, -8.73e-3, 6.35e-3],
        ],
        drives: [Drive::PAPER; N_JOINTS],
    };
}

impl Default for ModelParams {
    fn default() -> Self {
        Self::PAPER
    }
}

/// Why a [`ModelParams`] was refused.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ModelError {
    /// A value is NaN or infinite; names the field.
    NotFinite(&'static str),
    /// Joint `joint` (0-based) has `lower > upper`.
    LimitsReversed {
        /// 0-based joint index.
        joint: usize,
    },
    /// The mixing matrix has a non-zero entry above the diagonal at (row, col), 0-based.
    MixingNotLowerTriangular {
        /// Row (joint), 0-based.
        row: usize,
        /// Column (actuator), 0-based.
        col: usize,
    },
    /// The mixing matrix has a zero (or near-zero) diagonal entry: it is not invertible.
    MixingSingular {
        /// Row, 0-based.
        row: usize,
    },
    /// A drive has a non-positive count or gear ratio.
    BadDrive {
        /// Actuator, 0-based.
        actuator: usize,
    },
}

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelError::NotFinite(field) => {
                write!(f, "robot model: {field} is not a finite number")
            }
            ModelError::LimitsReversed { joint } => {
                write!(
                    f,
                    "robot model: joint q{} has lower limit above upper limit",
                    joint + 1
                )
            }
            ModelError::MixingNotLowerTriangular { row, col } => write!(
                f,
                "robot model: mixing matrix entry (q{}, m{}) is above the diagonal and must be 0 (the matrix is lower-triangular)",
                row + 1,
                col + 1
            ),
            ModelError::MixingSingular { row } => write!(
                f,
                "robot model: mixing matrix diagonal entry (q{0}, m{0}) is zero: the matrix cannot be inverted",
                row + 1
            ),
            ModelError::BadDrive { actuator } => write!(
                f,
                "robot model: drive of m{} needs positive counts_per_motor_rev and gear_ratio",
                actuator + 1
            ),
        }
    }
}

impl core::error::Error for ModelError {}

/// A validated robot model with the quantities derived from it (the exact inverse of the
/// mixing matrix, sines and cosines of the constant twists).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobotModel {
    params: ModelParams,
    pub(crate) mixing: Matrix7,
    pub(crate) mixing_inv: Matrix7,
    /// cos/sin of alpha for rows 1..7 and the tool row (index 7).
    pub(crate) cos_alpha: [Real; 8],
    pub(crate) sin_alpha: [Real; 8],
    /// cos/sin of the tool row's theta.
    pub(crate) tool_cs: (Real, Real),
    /// cos/sin of the constant theta of each joint row (used for prismatic joints).
    pub(crate) cos_theta: [Real; N_JOINTS],
    pub(crate) sin_theta: [Real; N_JOINTS],
}

impl Default for RobotModel {
    fn default() -> Self {
        Self::paper()
    }
}

impl RobotModel {
    /// The paper's robot ([`ModelParams::PAPER`]).
    pub fn paper() -> Self {
        match Self::new(ModelParams::PAPER) {
            Ok(m) => m,
            // PAPER is checked by the unit tests; this arm is never taken.
            Err(_) => unreachable_paper(),
        }
    }

    /// Validates `params` and derives the model.
    pub fn new(params: ModelParams) -> Result<Self, ModelError> {
        for (i, j) in params.joints.iter().enumerate() {
            let vals = [j.dh.a, j.dh.alpha, j.dh.d, j.dh.theta, j.lower, j.upper];
            if vals.iter().any(|v| !v.is_finite()) {
                return Err(ModelError::NotFinite(JOINT_FIELDS[i]));
            }
            if j.lower > j.upper {
                return Err(ModelError::LimitsReversed { joint: i });
            }
        }
        let t = params.tool;
        if ![t.a, t.alpha, t.d, t.theta].iter().all(|v| v.is_finite()) {
            return Err(ModelError::NotFinite("tool"));
        }
        for (i, d) in params.drives.iter().enumerate() {
            if !(d.counts_per_motor_rev.is_finite() && d.gear_ratio.is_finite()) {
                return Err(ModelError::NotFinite("drives"));
            }
            if d.counts_per_motor_rev <= 0.0 || d.gear_ratio <= 0.0 {
                return Err(ModelError::BadDrive { actuator: i });
            }
        }
        let mut mixing = Matrix7::zeros();
        for r in 0..N_JOINTS {
            for c in 0..N_JOINTS {
                let v = params.mixing[r][c];
                if !v.is_finite() {
                    return Err(ModelError::NotFinite("mixing"));
                }
                if c > r && v != 0.0 {
                    return Err(ModelError::MixingNotLowerTriangular { row: r, col: c });
                }
                mixing[(r, c)] = v;
            }
            if params.mixing[r][r].abs() < 1e-12 {
                return Err(ModelError::MixingSingular { row: r });
            }
        }
        let mixing_inv = lower_triangular_inverse(&mixing);
        let mut cos_alpha = [0.0; 8];
        let mut sin_alpha = [0.0; 8];
        for i in 0..8 {
            let alpha = if i < N_JOINTS {
                params.joints[i].dh.alpha
            } else {
                t.alpha
            };
            let (s, c) = libm::sincos(alpha);
            cos_alpha[i] = snap(c);
            sin_alpha[i] = snap(s);
        }
        let mut cos_theta = [0.0; N_JOINTS];
        let mut sin_theta = [0.0; N_JOINTS];
        for i in 0..N_JOINTS {
            let (s, c) = libm::sincos(params.joints[i].dh.theta);
            cos_theta[i] = snap(c);
            sin_theta[i] = snap(s);
        }
        let (s, c) = libm::sincos(t.theta);
        Ok(Self {
            cos_theta,
            sin_theta,
            params,
            mixing,
            mixing_inv,
            cos_alpha,
            sin_alpha,
            tool_cs: (snap(c), snap(s)),
        })
    }

    /// The parameters this model was built from.
    pub fn params(&self) -> &ModelParams {
        &self.params
    }

    /// Joint `i` (0-based).
    pub fn joint(&self, i: usize) -> &Joint {
        &self.params.joints[i]
    }

    /// Lower limits of all joints.
    pub fn lower_limits(&self) -> crate::JointVector {
        crate::JointVector::from_fn(|i, _| self.params.joints[i].lower)
    }

    /// Upper limits of all joints.
    pub fn upper_limits(&self) -> crate::JointVector {
        crate::JointVector::from_fn(|i, _| self.params.joints[i].upper)
    }

    /// Whether every joint of `q` is finite and within its limits (inclusive).
    pub fn within_limits(&self, q: &crate::JointVector) -> bool {
        self.first_limit_violation(q).is_none()
    }

    /// The first joint (0-based) of `q` that is non-finite or outside its limits.
    pub fn first_limit_violation(&self, q: &crate::JointVector) -> Option<usize> {
        (0..N_JOINTS).find(|&i| {
            let j = &self.params.joints[i];
            !(q[i].is_finite() && q[i] >= j.lower && q[i] <= j.upper)
        })
    }

    /// `q` with every joint clamped into its limits.
    pub fn clamp(&self, q: &crate::JointVector) -> crate::JointVector {
        crate::JointVector::from_fn(|i, _| {
            let j = &self.params.joints[i];
            q[i].clamp(j.lower, j.upper)
        })
    }

    /// The mixing matrix `M` (`q = M m`).
    pub fn mixing(&self) -> &Matrix7 {
        &self.mixing
    }

    /// The exact inverse of the mixing matrix (`m = M^-1 q`).
    pub fn mixing_inverse(&self) -> &Matrix7 {
        &self.mixing_inv
    }
}

const JOINT_FIELDS: [&str; N_JOINTS] = [
    "joint q1", "joint q2", "joint q3", "joint q4", "joint q5", "joint q6", "joint q7",
];

#[cold]
fn unreachable_paper() -> ! {
    panic!("the built-in paper model failed validation")
}

/// Rounds values within 1e-15 of 0, 1 or -1 to those values, so cos(pi/2) is exactly 0.
fn snap(v: Real) -> Real {
    for target in [0.0, 1.0, -1.0] {
        if (v - target).abs() < 1e-15 {
            return target;
        }
    }
    v
}

/// Inverse of a lower-triangular matrix by forward substitution, column by column.
/// Exact up to rounding; the result is lower-triangular too.
fn lower_triangular_inverse(l: &Matrix7) -> Matrix7 {
    let mut inv = Matrix7::zeros();
    for c in 0..N_JOINTS {
        for r in c..N_JOINTS {
            let mut sum = if r == c { 1.0 } else { 0.0 };
            for k in c..r {
                sum -= l[(r, k)] * inv[(k, c)];
            }
            inv[(r, c)] = sum / l[(r, r)];
        }
    }
    inv
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_model_is_valid() {
        assert!(RobotModel::new(ModelParams::PAPER).is_ok());
    }

    #[test]
    fn bad_models_are_refused_with_the_reason() {
        let mut p = ModelParams::PAPER;
        p.mixing[2][5] = 0.1;
        assert_eq!(
            RobotModel::new(p),
            Err(ModelError::MixingNotLowerTriangular { row: 2, col: 5 })
        );
        let mut p = ModelParams::PAPER;
        p.mixing[4][4] = 0.0;
        assert_eq!(
            RobotModel::new(p),
            Err(ModelError::MixingSingular { row: 4 })
        );
        let mut p = ModelParams::PAPER;
        p.joints[3].lower = 1.0;
        assert_eq!(
            RobotModel::new(p),
            Err(ModelError::LimitsReversed { joint: 3 })
        );
        let mut p = ModelParams::PAPER;
        p.joints[6].dh.d = f64::NAN;
        assert_eq!(RobotModel::new(p), Err(ModelError::NotFinite("joint q7")));
        let mut p = ModelParams::PAPER;
        p.drives[2].gear_ratio = 0.0;
        assert_eq!(
            RobotModel::new(p),
            Err(ModelError::BadDrive { actuator: 2 })
        );
    }
}
