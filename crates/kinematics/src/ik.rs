//! Damped-least-squares inverse kinematics.
//!
//! Tasks ([`Target`]): a full 6-D pose of the tip or of frame 6, or the needle task
//! (tip position + needle axis, roll free: 5-D, leaving two redundant joints).
//!
//! Each iteration is a Levenberg-Marquardt step with adaptive damping (Sugihara 2011,
//! plus manipulability-based damping near singularities, Nakamura 1986):
//!
//! ```text
//! e  = task error (position in m; orientation in rad, scaled by `orientation_scale` m/rad)
//! H  = J^T J + (E + lambda_bar + lambda_w) I,   E = e^T e / 2
//! dq = H^-1 J^T e  +  (I - H^-1 J^T J) z      (z: joint-limit avoidance gradient)
//! lambda_w = lambda_0 (1 - w / w_0)^2 when the manipulability w = sqrt(det(J J^T)) < w_0
//! ```
//!
//! The step is limited per joint and projected onto the joint limits; a step that would
//! increase the error is retried with ten times the damping. Two entry points: [`step`]
//! (a few iterations from the current configuration, what the 400 Hz teleoperation loop
//! calls) and [`solve`] (to a tolerance within an iteration budget, with deterministic
//! random restarts). Nothing here allocates or panics; every failure is an [`IkError`]
//! and no returned configuration contains NaN.

use crate::fk::fk_all;
use crate::jacobian::{JacobianPoint, jacobian_from_frames};
use crate::math::{
    Jacobian, JointVector, Matrix3, N_JOINTS, Pose, Real, Vector3, Vector6, rotation_vector,
};
use crate::model::{JointKind, RobotModel};
use crate::rng::SplitMix64;
use core::f64::consts::PI;
use core::fmt;
use nalgebra::{Cholesky, SMatrix};

/// Which frame a pose target is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TaskFrame {
    /// The needle tip (frame 8).
    Tip,
    /// Frame 6 (what the teleoperation target moves; q7 does not affect it).
    Frame6,
}

/// What the IK should reach.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Target {
    /// A full pose (position + orientation) of `frame`, in the base frame.
    Pose {
        /// The frame that must reach `pose`.
        frame: TaskFrame,
        /// Desired pose in the base frame.
        pose: Pose,
    },
    /// The needle task: tip position and needle axis direction (roll about the needle is
    /// free). `axis` need not be unit length, but must not be zero.
    Needle {
        /// Desired tip position (m, base frame).
        tip: Vector3,
        /// Desired needle direction (the tip frame's z axis), base frame.
        axis: Vector3,
    },
}

/// Tuning of one IK iteration. [`IkOptions::default`] suits the paper's robot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IkOptions {
    /// Metres per radian used to weigh orientation error against position error.
    pub orientation_scale: Real,
    /// Constant damping `lambda_bar` (keeps H positive definite).
    pub damping: Real,
    /// Weight of the error-dependent damping `E = e^T e / 2` (Sugihara's term).
    pub error_damping: Real,
    /// Manipulability below which singularity damping starts (`w_0`).
    pub manipulability_threshold: Real,
    /// Maximum extra damping at a singularity (`lambda_0`).
    pub singular_damping: Real,
    /// Largest change of a revolute joint per iteration (rad).
    pub max_step_revolute: Real,
    /// Largest change of a prismatic joint per iteration (m).
    pub max_step_prismatic: Real,
    /// Gain of the null-space motion away from joint limits (0 disables it).
    pub null_space_gain: Real,
    /// Bit mask of joints (bit i = joint i+1) that the IK must not move.
    pub locked: u8,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            orientation_scale: 0.1,
            damping: 1e-9,
            error_damping: 0.03,
            manipulability_threshold: 1e-5,
            singular_damping: 1e-4,
            max_step_revolute: 0.3,
            max_step_prismatic: 0.03,
            null_space_gain: 1e-3,
            locked: 0,
        }
    }
}

/// Tolerances and budget of a full [`solve`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SolveOptions {
    /// Iteration tuning.
    pub ik: IkOptions,
    /// Accepted tip position error (m).
    pub tol_position: Real,
    /// Accepted orientation (or needle axis) error (rad).
    pub tol_orientation: Real,
    /// Iterations per attempt.
    pub max_iterations: u32,
    /// Random restarts after the first attempt from the seed.
    pub max_restarts: u32,
    /// Seed of the deterministic restart generator.
    pub seed: u64,
}

impl Default for SolveOptions {
    fn default() -> Self {
        Self {
            ik: IkOptions::default(),
            tol_position: 1e-7,
            tol_orientation: 1e-6,
            max_iterations: 60,
            max_restarts: 40,
            seed: 0x5EED_C7B0,
        }
    }
}

/// Result of [`step`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IkStep {
    /// The new configuration (within limits).
    pub q: JointVector,
    /// Remaining position error (m).
    pub position_error: Real,
    /// Remaining orientation / axis error (rad).
    pub orientation_error: Real,
    /// Manipulability `sqrt(det(J J^T))` of the (scaled) task Jacobian at the start.
    pub manipulability: Real,
    /// Joints (bit i = joint i+1) held at a limit that the step wanted to pass.
    pub at_limit: u8,
}

/// Result of a successful [`solve`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IkSolution {
    /// A configuration within limits that meets the tolerances.
    pub q: JointVector,
    /// Position error (m).
    pub position_error: Real,
    /// Orientation / axis error (rad).
    pub orientation_error: Real,
    /// Iterations used, all attempts together.
    pub iterations: u32,
    /// Restarts used (0: converged from the seed).
    pub restarts: u32,
}

/// How an IK call failed. The best configuration found is reported where there is one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum IkError {
    /// A target, configuration or option is NaN, infinite or out of range (e.g. a zero
    /// needle axis).
    InvalidInput(&'static str),
    /// The budget ran out; residuals of the best configuration found.
    NotConverged {
        /// Best position error (m).
        position_error: Real,
        /// Best orientation error (rad).
        orientation_error: Real,
        /// Iterations used.
        iterations: u32,
        /// Best configuration found.
        best: JointVector,
    },
    /// The best attempt ended against a joint limit (0-based joint index).
    JointLimit {
        /// 0-based joint index.
        joint: usize,
        /// Best position error (m).
        position_error: Real,
        /// Best orientation error (rad).
        orientation_error: Real,
        /// Best configuration found.
        best: JointVector,
    },
    /// The best attempt ended at a singular configuration.
    Singular {
        /// Manipulability there.
        manipulability: Real,
        /// Best configuration found.
        best: JointVector,
    },
}

impl fmt::Display for IkError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IkError::InvalidInput(what) => write!(f, "inverse kinematics: invalid input: {what}"),
            IkError::NotConverged {
                position_error,
                orientation_error,
                iterations,
                ..
            } => write!(
                f,
                "inverse kinematics did not converge in {iterations} iterations (residual {:.3} mm, {:.4} deg)",
                position_error * 1e3,
                orientation_error.to_degrees()
            ),
            IkError::JointLimit {
                joint,
                position_error,
                orientation_error,
                ..
            } => write!(
                f,
                "inverse kinematics stopped at the limit of joint q{} (residual {:.3} mm, {:.4} deg)",
                joint + 1,
                position_error * 1e3,
                orientation_error.to_degrees()
            ),
            IkError::Singular { manipulability, .. } => {
                write!(
                    f,
                    "inverse kinematics stopped at a singular configuration (manipulability {manipulability:.3e})"
                )
            }
        }
    }
}

impl core::error::Error for IkError {}

/// A validated target: needle axis normalised.
#[derive(Clone, Copy)]
enum Goal {
    Pose(JacobianPoint, Pose),
    Needle(Vector3, Vector3),
}

fn validate(target: &Target) -> Result<Goal, IkError> {
    match *target {
        Target::Pose { frame, pose } => {
            let ok = pose.translation.vector.iter().all(|v| v.is_finite())
                && pose.rotation.matrix().iter().all(|v| v.is_finite());
            if !ok {
                return Err(IkError::InvalidInput("target pose is not finite"));
            }
            let r = pose.rotation.matrix();
            if (r.transpose() * r - Matrix3::identity()).norm() > 1e-6 {
                return Err(IkError::InvalidInput("target rotation is not orthonormal"));
            }
            let point = match frame {
                TaskFrame::Tip => JacobianPoint::Tip,
                TaskFrame::Frame6 => JacobianPoint::Frame6,
            };
            Ok(Goal::Pose(point, pose))
        }
        Target::Needle { tip, axis } => {
            if !(tip.iter().all(|v| v.is_finite()) && axis.iter().all(|v| v.is_finite())) {
                return Err(IkError::InvalidInput("needle target is not finite"));
            }
            let n = axis.norm();
            if n < 1e-9 {
                return Err(IkError::InvalidInput("needle axis has zero length"));
            }
            Ok(Goal::Needle(tip, axis / n))
        }
    }
}

fn validate_options(o: &IkOptions) -> Result<(), IkError> {
    let positive = [
        o.orientation_scale,
        o.damping,
        o.max_step_revolute,
        o.max_step_prismatic,
    ];
    if positive.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
        return Err(IkError::InvalidInput(
            "options: scale, damping and step limits must be positive",
        ));
    }
    let non_negative = [
        o.manipulability_threshold,
        o.singular_damping,
        o.null_space_gain,
        o.error_damping,
    ];
    if non_negative.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
        return Err(IkError::InvalidInput(
            "options: thresholds and gains must be non-negative",
        ));
    }
    Ok(())
}

/// Task error and Jacobian, orientation rows scaled to metres. For the needle task the
/// angular rows are expressed in the tip's x and y axes and row 6 is zero.
struct Linearised {
    e: Vector6,
    j: Jacobian,
    position_error: Real,
    orientation_error: Real,
    needle: bool,
}

fn linearise(model: &RobotModel, q: &JointVector, goal: &Goal, o: &IkOptions) -> Linearised {
    let frames = fk_all(model, q);
    let s = o.orientation_scale;
    match *goal {
        Goal::Pose(point, pose) => {
            let f = match point {
                JacobianPoint::Tip => frames[7],
                JacobianPoint::Frame6 => frames[5],
            };
            let mut j = jacobian_from_frames(model, &frames, point);
            let ep = pose.translation.vector - f.translation.vector;
            let ew = rotation_vector(&(pose.rotation * f.rotation.inverse()).into_inner());
            let mut e = Vector6::zeros();
            e.fixed_rows_mut::<3>(0).copy_from(&ep);
            e.fixed_rows_mut::<3>(3).copy_from(&(ew * s));
            j.fixed_rows_mut::<3>(3).scale_mut(s);
            Linearised {
                e,
                j,
                position_error: ep.norm(),
                orientation_error: ew.norm(),
                needle: false,
            }
        }
        Goal::Needle(tip, axis) => {
            let f = frames[7];
            let jg = jacobian_from_frames(model, &frames, JacobianPoint::Tip);
            let r = f.rotation.matrix();
            let x: Vector3 = r.column(0).into_owned();
            let y: Vector3 = r.column(1).into_owned();
            let z: Vector3 = r.column(2).into_owned();
            let c = z.cross(&axis);
            let sn = c.norm();
            let angle = libm::atan2(sn, z.dot(&axis));
            let ew = if sn > 1e-12 {
                c * (angle / sn)
            } else if angle > 1.0 {
                x * PI
            } else {
                Vector3::zeros()
            };
            let ep = tip - f.translation.vector;
            let mut e = Vector6::zeros();
            e.fixed_rows_mut::<3>(0).copy_from(&ep);
            e[3] = x.dot(&ew) * s;
            e[4] = y.dot(&ew) * s;
            let mut j = Jacobian::zeros();
            j.fixed_rows_mut::<3>(0).copy_from(&jg.fixed_rows::<3>(0));
            let jw = jg.fixed_rows::<3>(3);
            j.row_mut(3).copy_from(&(x.transpose() * jw * s));
            j.row_mut(4).copy_from(&(y.transpose() * jw * s));
            Linearised {
                e,
                j,
                position_error: ep.norm(),
                orientation_error: angle,
                needle: true,
            }
        }
    }
}

fn manipulability(lin: &Linearised) -> Real {
    let mut jjt = lin.j * lin.j.transpose();
    if lin.needle {
        jjt[(5, 5)] = 1.0;
    }
    let det = jjt.determinant();
    if det > 0.0 { libm::sqrt(det) } else { 0.0 }
}

fn locked_columns(j: &mut Jacobian, locked: u8) {
    for i in 0..N_JOINTS {
        if locked & (1 << i) != 0 {
            j.column_mut(i).fill(0.0);
        }
    }
}

/// Gradient pushing each free joint toward the middle of its range, weighted by the
/// inverse square of its half range (so it grows near a limit).
fn limit_gradient(model: &RobotModel, q: &JointVector, gain: Real, locked: u8) -> JointVector {
    JointVector::from_fn(|i, _| {
        let j = model.joint(i);
        let half = 0.5 * (j.upper - j.lower);
        if locked & (1 << i) != 0 || half <= 0.0 {
            return 0.0;
        }
        let mid = 0.5 * (j.upper + j.lower);
        gain * (mid - q[i]) / (half * half) * half.min(1.0)
    })
}

/// Task error increase (m, or scaled m for orientation) an iteration may cause and still
/// be accepted.
const ACCEPT_SLACK: Real = 1e-7;

/// One accepted iteration: new configuration, its linearisation, and limit flags.
struct Iterate {
    q: JointVector,
    lin: Linearised,
    at_limit: u8,
    improved: bool,
}

fn iterate(
    model: &RobotModel,
    q: &JointVector,
    lin: &Linearised,
    goal: &Goal,
    o: &IkOptions,
    w: Real,
) -> Result<Iterate, IkError> {
    let energy = 0.5 * lin.e.norm_squared();
    let lambda_w = if w < o.manipulability_threshold && o.manipulability_threshold > 0.0 {
        let r = 1.0 - w / o.manipulability_threshold;
        o.singular_damping * r * r
    } else {
        0.0
    };
    let z_all = limit_gradient(model, q, o.null_space_gain, o.locked);
    // Active set: joints resting on a bound whose gradient pushes outward are held, so the
    // free joints take over instead of the step being clipped away.
    let g_all = lin.j.transpose() * lin.e;
    let mut active = o.locked;
    for i in 0..N_JOINTS {
        let jt = model.joint(i);
        if (q[i] >= jt.upper && g_all[i] > 0.0) || (q[i] <= jt.lower && g_all[i] < 0.0) {
            active |= 1 << i;
        }
    }
    let mut extra = 1.0;
    let mut last = None;
    for _ in 0..4 {
        let mut j = lin.j;
        locked_columns(&mut j, active);
        let jtj = j.transpose() * j;
        let g = j.transpose() * lin.e;
        // A retry shrinks the null-space motion faster than the damping grows, since its
        // second-order drift of the task is what got the step refused.
        let z = JointVector::from_fn(|i, _| {
            if active & (1 << i) != 0 {
                0.0
            } else {
                z_all[i] / (extra * extra)
            }
        });
        let h = jtj
            + SMatrix::<Real, N_JOINTS, N_JOINTS>::identity()
                * ((energy * o.error_damping + o.damping + lambda_w) * extra);
        let Some(chol) = Cholesky::new(h) else {
            return Err(IkError::Singular {
                manipulability: w,
                best: *q,
            });
        };
        let dq_task = chol.solve(&g);
        let dq_null = z - chol.solve(&(jtj * z));
        let mut dq = dq_task + dq_null;
        // Per-joint step limit, by scaling the whole step (keeps its direction).
        let mut scale: Real = 1.0;
        for i in 0..N_JOINTS {
            let lim = match model.joint(i).kind {
                JointKind::Revolute => o.max_step_revolute,
                JointKind::Prismatic => o.max_step_prismatic,
            };
            if dq[i].abs() > lim {
                scale = scale.min(lim / dq[i].abs());
            }
        }
        dq *= scale;
        if !dq.iter().all(|v| v.is_finite()) {
            return Err(IkError::Singular {
                manipulability: w,
                best: *q,
            });
        }
        let raw = q + dq;
        let q_new = model.clamp(&raw);
        let mut at_limit = active & !o.locked;
        for i in 0..N_JOINTS {
            if raw[i] != q_new[i] {
                at_limit |= 1 << i;
            }
        }
        let lin_new = linearise(model, &q_new, goal, o);
        // Accept no increase beyond `ACCEPT_SLACK`: null-space motion at an exact solution
        // drifts the task to second order, and the next iteration removes that drift.
        let improved = lin_new.e.norm_squared()
            <= lin.e.norm_squared() * (1.0 + 1e-9) + ACCEPT_SLACK * ACCEPT_SLACK;
        let it = Iterate {
            q: q_new,
            lin: lin_new,
            at_limit,
            improved,
        };
        if improved {
            return Ok(it);
        }
        last = Some(it);
        extra *= 10.0;
    }
    // The loop above runs at least once, so `last` is set.
    last.ok_or(IkError::Singular {
        manipulability: w,
        best: *q,
    })
}

fn check_q(q: &JointVector) -> Result<(), IkError> {
    if q.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(IkError::InvalidInput("joint configuration is not finite"))
    }
}

/// One teleoperation step: up to `iterations` IK iterations from `q` toward `target`,
/// each of which never increases the task error. The result is within limits; joints
/// that were stopped by a limit are flagged in [`IkStep::at_limit`].
pub fn step(
    model: &RobotModel,
    q: &JointVector,
    target: &Target,
    opts: &IkOptions,
    iterations: u32,
) -> Result<IkStep, IkError> {
    check_q(q)?;
    validate_options(opts)?;
    let goal = validate(target)?;
    let mut qc = model.clamp(q);
    let mut lin = linearise(model, &qc, &goal, opts);
    let w0 = manipulability(&lin);
    let mut at_limit = 0;
    for _ in 0..iterations.max(1) {
        let w = manipulability(&lin);
        let it = iterate(model, &qc, &lin, &goal, opts, w)?;
        if !it.improved {
            break;
        }
        qc = it.q;
        lin = it.lin;
        at_limit = it.at_limit;
        if lin.position_error < 1e-9 && lin.orientation_error < 1e-8 {
            break;
        }
    }
    Ok(IkStep {
        q: qc,
        position_error: lin.position_error,
        orientation_error: lin.orientation_error,
        manipulability: w0,
        at_limit,
    })
}

/// Full solve from `seed` to the tolerances of `opts`, restarting from deterministic
/// random configurations within the limits when an attempt stalls.
pub fn solve(
    model: &RobotModel,
    seed: &JointVector,
    target: &Target,
    opts: &SolveOptions,
) -> Result<IkSolution, IkError> {
    check_q(seed)?;
    validate_options(&opts.ik)?;
    if !(opts.tol_position > 0.0 && opts.tol_orientation > 0.0) {
        return Err(IkError::InvalidInput("tolerances must be positive"));
    }
    let goal = validate(target)?;
    let mut rng = SplitMix64::new(opts.seed);
    let mut total = 0u32;
    let mut best_q = model.clamp(seed);
    let mut best_cost = Real::INFINITY;
    let mut best = (Real::INFINITY, Real::INFINITY, 0u8, 0.0);
    for attempt in 0..=opts.max_restarts {
        let mut q = if attempt == 0 {
            model.clamp(seed)
        } else {
            let r = model.random_config(&mut rng);
            JointVector::from_fn(|i, _| {
                if opts.ik.locked & (1 << i) != 0 {
                    best_q[i]
                } else {
                    r[i]
                }
            })
        };
        let mut lin = linearise(model, &q, &goal, &opts.ik);
        let mut at_limit = 0;
        let mut stall = 0;
        for _ in 0..opts.max_iterations {
            if lin.position_error <= opts.tol_position
                && lin.orientation_error <= opts.tol_orientation
            {
                break;
            }
            let w = manipulability(&lin);
            let prev = lin.e.norm_squared();
            let it = iterate(model, &q, &lin, &goal, &opts.ik, w)?;
            total += 1;
            if !it.improved {
                break;
            }
            q = it.q;
            lin = it.lin;
            at_limit = it.at_limit;
            let now = lin.e.norm_squared();
            if now > 0.999 * prev {
                stall += 1;
                if stall >= 5 {
                    break;
                }
            } else {
                stall = 0;
            }
        }
        if lin.position_error <= opts.tol_position && lin.orientation_error <= opts.tol_orientation
        {
            return Ok(IkSolution {
                q,
                position_error: lin.position_error,
                orientation_error: lin.orientation_error,
                iterations: total,
                restarts: attempt,
            });
        }
        let cost = lin.e.norm_squared();
        if cost < best_cost {
            best_cost = cost;
            best_q = q;
            best = (
                lin.position_error,
                lin.orientation_error,
                at_limit,
                manipulability(&lin),
            );
        }
    }
    let (position_error, orientation_error, at_limit, w) = best;
    if at_limit != 0 {
        return Err(IkError::JointLimit {
            joint: at_limit.trailing_zeros() as usize,
            position_error,
            orientation_error,
            best: best_q,
        });
    }
    if w < 1e-3 * opts.ik.manipulability_threshold {
        return Err(IkError::Singular {
            manipulability: w,
            best: best_q,
        });
    }
    Err(IkError::NotConverged {
        position_error,
        orientation_error,
        iterations: total,
        best: best_q,
    })
}
