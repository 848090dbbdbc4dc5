//! The constrained differential-IK step (the `qp` solver of the loop, the default): one
//! convex QP per cycle over the seven joint velocities, least-squares tracking of the
//! commanded twist under hard constraints.
//!
//! ```text
//! minimize    |W (T qdot - u)|^2  +  lambda |qdot - qdot_sec|^2
//! subject to  lo <= qdot <= hi            (joint position, speed and acceleration limits)
//!             n_k' J_k qdot >= -xi (d_k - d_s) / (d_i - d_s)   for every pair with d_k < d_i
//!             lateral tip velocity = 0, angular velocity = 0    while the tip is inside
//!             qdot_1 .. qdot_6 = 0                              in a pure insertion
//! ```
//!
//! - `T` is the task Jacobian: frame 6 (6-D, the paper's task) or the needle (tip position
//!   and axis, 5-D: the angular rows are projected off the needle axis, so the roll is
//!   free), plus a row `qdot_7 = u_7` for the insertion; `u` the commanded task velocity
//!   (m/s, rad/s). There is no integrated target to pull back to: what a cycle could not
//!   execute is dropped, not owed (a drift correction toward an integrated target would
//!   keep pulling toward the part of the command a constraint refused).
//!   `W` is diagonal, per axis: 1 on the linear rows, `angular_length_m` (m/rad) on the
//!   angular ones, `sqrt(insertion_weight)` on the insertion row.
//! - There is no scale of the whole twist: the component of the command the constraints
//!   allow is executed and the rest is dropped, so a push into a wall slides along it.
//!   Which constraint bound the step is reported ([`Constraint`]).
//! - `qdot_sec` is the secondary motion, projected into the null space of the task: away
//!   from near obstacles (clearance), toward the middle of the joint ranges, toward more
//!   manipulability (`ln |det J6|`).
//! - The dampers (Faverjon and Tournassoud) use the witness points of every near pair
//!   ([`collision::scene::NearPairs`]) with the Jacobian of the point on the part (minus
//!   the other part's for a self pair).
//!
//! Solvers ([`QpBackend`]): the dense dual active-set method of [`dense`] (the default:
//! exact on its active set, warm-started from the last cycle's active set, everything on
//! the stack) and clarabel (the interior-point reference of the tests). Infeasibility is
//! handled explicitly in levels (`QpLevel`): the full problem; then the acceleration limits
//! dropped and no damper demanding an escape (a stop is always feasible); then a hold. The
//! gate still checks the result.

pub mod dense;
pub mod problem;

use crate::motion::{Constraint, MotionStatus};
use collision::scene::{NearPairs, Other, PartDistance, Scene};
use dense::{DenseProblem, DenseQp};
use kinematics::jacobian::jacobian_from_frames;
use kinematics::{
    JacobianPoint, JointVector, Pose, Real, RobotModel, Vector3, fk_all, jacobian_at_point,
};
use nalgebra::{Matrix3, SMatrix, SVector};
use problem::{BoundKind, N_VARS, Problem, ProblemData};
use serde::{Deserialize, Serialize};

/// Which loop step the session uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Solver {
    /// Damped least squares toward the frame-6 target, then singularity and collision
    /// scaling of the whole step (the paper's loop).
    Dls,
    /// The constrained QP of this module (the default).
    #[default]
    Qp,
}

/// What the QP tracks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QpTask {
    /// The needle line: tip position and axis (5-D), roll about the needle free.
    #[default]
    Needle,
    /// The full frame-6 pose (6-D), as the paper's law.
    Frame6,
}

/// Which solver solves the QP.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QpBackend {
    /// The dense dual active-set solver of [`dense`] (the default).
    #[default]
    ActiveSet,
    /// clarabel's interior-point method (the reference).
    Clarabel,
}

/// Weights, distances and limits of the QP (config `motion.qp`; this `Default` is the
/// configuration's default).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QpParams {
    /// What the QP tracks.
    pub task: QpTask,
    /// Which solver solves it.
    pub backend: QpBackend,
    /// Length (m/rad) weighing the angular task rows against the linear ones.
    pub angular_length_m: Real,
    /// Weight of the insertion row against the linear rows.
    pub insertion_weight: Real,
    /// Damping `lambda` of the joint velocities ((m/s)^2 per (rad/s)^2).
    pub damping: Real,
    /// Safety distance `d_s` of the dampers (m): no approach below it.
    pub safety_distance_m: Real,
    /// Influence distance `d_i` (m): pairs nearer than this get a damper.
    pub influence_distance_m: Real,
    /// Approach speed `xi` allowed at the influence distance (m/s).
    pub damper_speed_m_s: Real,
    /// Secondary: escape speed from a pair at the safety distance (m/s).
    pub clearance_gain_m_s: Real,
    /// Secondary: speed toward mid-range at a joint limit, as a fraction of the joint's
    /// speed limit.
    pub joint_limit_gain: Real,
    /// Secondary: rate of increase of `ln |det J6|` asked for (1/s).
    pub manipulability_gain: Real,
    /// Joint speed limits (m/s, rad/s).
    pub joint_speed_max: [Real; 7],
    /// Acceleration limits of q1..q6 (m/s^2, rad/s^2); q7 moves by the insertion key
    /// steps and has none.
    pub joint_acceleration_max: [Real; 6],
    /// Speed limits of the seven motors (counts/s), through the mixing. Motors 1..6: the
    /// board's velocity limits (its default configuration), which its trajectory shaper
    /// enforces; a faster command runs ahead of the motors and, at the step margin (4x),
    /// is refused. Motor 7 (the needle): the board's step limit (4x its velocity limit),
    /// so an insertion key step of 0.1 mm is taken in one cycle and the board's shaper
    /// spreads it over a few.
    pub motor_speed_max_counts_s: [Real; 7],
}

impl Default for QpParams {
    fn default() -> Self {
        Self {
            task: QpTask::Needle,
            backend: QpBackend::ActiveSet,
            angular_length_m: 0.1,
            insertion_weight: 1.0,
            damping: 1e-7,
            safety_distance_m: 0.0025,
            influence_distance_m: 0.02,
            damper_speed_m_s: 0.02,
            clearance_gain_m_s: 0.005,
            joint_limit_gain: 0.2,
            manipulability_gain: 0.05,
            joint_speed_max: [0.05, 0.05, 0.5, 0.5, 0.5, 0.5, 0.05],
            joint_acceleration_max: [0.5, 0.5, 5.0, 5.0, 5.0, 5.0],
            motor_speed_max_counts_s: [
                250_000.0,
                250_000.0,
                250_000.0,
                250_000.0,
                250_000.0,
                250_000.0,
                1_000_000.0,
            ],
        }
    }
}

/// How the cycle's problem was solved.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum QpLevel {
    /// No motion was requested; no problem was solved.
    #[default]
    Idle,
    /// The full problem.
    Full,
    /// The full problem had no solution: acceleration limits dropped, no damper demands
    /// an escape.
    Relaxed,
    /// No solution at all: the command holds.
    Held,
}

/// The motion one cycle asks of the QP (base frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QpRequest {
    /// Linear velocity of frame 6's origin (m/s).
    pub v: Vector3,
    /// Angular velocity (rad/s).
    pub w: Vector3,
    /// Insertion speed (m/s) of q7.
    pub u7: Real,
    /// The needle tip is inside the patient: the insertion lock holds.
    pub inside: bool,
}

/// What one QP step found (before the gate).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QpOutcome {
    /// The next configuration (within the joint limits).
    pub q: JointVector,
    /// The fraction of the commanded task motion executed (0..1): its weighted projection
    /// on the command over the command's weighted norm.
    pub scale: Real,
    /// The status a person reads.
    pub status: MotionStatus,
    /// The constraint that bound the step (what dropped part of the command).
    pub constraint: Constraint,
    /// How it was solved.
    pub level: QpLevel,
    /// Near pairs that got a damper.
    pub dampers: usize,
}

/// The QP state of a loop: the solvers built once (the active-set one, and clarabel's
/// with and without the insertion lock), the value buffers, the near pairs, the previous
/// joint velocity and the task target.
pub struct QpStep {
    params: QpParams,
    dense: DenseQp,
    dense_problem: DenseProblem,
    free: Option<Problem>,
    locked: Option<Problem>,
    data: ProblemData,
    near: NearPairs,
    prev_qd: JointVector,
    /// The motor speed rows depend on the model alone: loaded on the first step.
    motors_loaded: bool,
    /// Cycles per level (Full, Relaxed, Held), for the benchmarks and the comparison.
    pub levels: [u64; 3],
    /// What the last step's solves took, for the benchmarks.
    pub last: QpSolves,
}

/// The solves of one step: how many (1, or 2 when the full problem found no solution),
/// the iterations they took in all (interior-point iterations, or active-set additions and
/// drops), the level reached and the dampers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct QpSolves {
    /// Solves run (0 without a task, 1 or 2).
    pub solves: u32,
    /// Iterations over those solves.
    pub iterations: u32,
    /// How the step was solved.
    pub level: QpLevel,
    /// Near pairs that got a damper.
    pub dampers: u32,
}

impl Clone for QpStep {
    fn clone(&self) -> Self {
        let mut c = QpStep::new(self.params);
        c.prev_qd = self.prev_qd;
        c.levels = self.levels;
        c
    }
}

impl std::fmt::Debug for QpStep {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("QpStep")
            .field("params", &self.params)
            .field("prev_qd", &self.prev_qd)
            .field("levels", &self.levels)
            .finish_non_exhaustive()
    }
}

/// A constraint row with less slack than this (m/s or rad/s) binds, for the report.
const TIGHT: Real = 1e-7;

type Mat7 = SMatrix<Real, 7, 7>;
type Vec7 = SVector<Real, 7>;

/// `ln |det J6|` of the frame-6 Jacobian (joints 1..6, angular rows times 0.1 m/rad),
/// the manipulability measure.
fn log_manipulability(model: &RobotModel, q: &JointVector) -> Real {
    let j = kinematics::jacobian(model, q, JacobianPoint::Frame6);
    let mut m = j.fixed_columns::<6>(0).into_owned();
    for r in 3..6 {
        for c in 0..6 {
            m[(r, c)] *= 0.1;
        }
    }
    m.determinant().abs().max(1e-300).ln()
}

impl QpStep {
    /// A QP step with `params` (the solvers are built here, once).
    pub fn new(params: QpParams) -> Self {
        let clarabel = params.backend == QpBackend::Clarabel;
        Self {
            params,
            dense: DenseQp::new(),
            dense_problem: DenseProblem::default(),
            free: clarabel.then(|| Problem::new(false)),
            locked: clarabel.then(|| Problem::new(true)),
            data: ProblemData::default(),
            near: NearPairs::default(),
            prev_qd: JointVector::zeros(),
            motors_loaded: false,
            levels: [0; 3],
            last: QpSolves::default(),
        }
    }

    /// The parameters.
    pub fn params(&self) -> &QpParams {
        &self.params
    }

    /// Forgets the previous velocity and the warm start (after a hold or a re-seed): the
    /// next step starts from rest at the commanded configuration.
    pub fn forget(&mut self) {
        self.prev_qd = JointVector::zeros();
        self.dense.forget();
    }

    /// Sets the previous cycle's joint velocity, which the acceleration limits start from.
    pub fn set_previous_velocity(&mut self, qdot: &JointVector) {
        self.prev_qd = *qdot;
    }

    /// The near pairs of the last step (scene frame).
    pub fn near(&self) -> &NearPairs {
        &self.near
    }

    /// One step from the commanded configuration `q`. `scene` gives the near pairs
    /// (none without a scene).
    pub fn step(
        &mut self,
        model: &RobotModel,
        dt: Real,
        q: &JointVector,
        req: &QpRequest,
        scene: Option<&Scene>,
    ) -> QpOutcome {
        let frames = fk_all(model, q);
        let task = self.task_rows(model, &frames, req);
        let mut sec = self.secondary_motion(model, q);
        let (dampers, escape) = self.load_dampers(model, scene, &frames, q, &mut sec);
        // Only in the null space of the task (and of the insertion row).
        let sec = match task.m.pseudo_inverse(1e-9) {
            Ok(pinv) => (Mat7::identity() - pinv * task.m) * sec,
            Err(_) => Vec7::zeros(),
        };
        self.load_cost(&task, &sec);
        if !self.motors_loaded {
            self.load_motors(model);
            self.motors_loaded = true;
        }
        if req.inside {
            self.load_lock(model, &frames, &task.axis);
        }
        self.last = QpSolves {
            dampers: dampers as u32,
            ..QpSolves::default()
        };
        let Some((z, level)) = self.solve_levels(model, q, req, dt, task.arm_held, &escape) else {
            self.levels[2] += 1;
            self.last.level = QpLevel::Held;
            self.forget();
            return QpOutcome {
                q: *q,
                scale: 0.0,
                status: if dampers > 0 {
                    MotionStatus::HaltForCollision
                } else {
                    MotionStatus::JointBound
                },
                constraint: Constraint::Infeasible,
                level: QpLevel::Held,
                dampers,
            };
        };
        self.levels[if level == QpLevel::Full { 0 } else { 1 }] += 1;
        self.last.level = level;
        let d = &self.data;
        let mut qd = JointVector::from_fn(|i, _| {
            if task.arm_held && i < 6 {
                0.0
            } else {
                z[i].clamp(d.lo[i], d.hi[i])
            }
        });
        qd[6] = qd[6].clamp(req.u7.min(0.0), req.u7.max(0.0));
        let constraint = self.binding(&qd, req.inside);
        let q_new = model.clamp(&(q + qd * dt));
        let qd = (q_new - q) / dt;
        self.prev_qd = qd;
        // The executed part of the command (weighted), against the command.
        let done = task.m * qd;
        let s = if task.u_norm2 > 0.0 {
            (done.dot(&task.u) / task.u_norm2).clamp(0.0, 1.0)
        } else {
            1.0
        };
        QpOutcome {
            q: q_new,
            scale: s,
            status: step_status(model, &q_new, s, constraint, req.inside),
            constraint,
            level,
            dampers,
        }
    }

    /// The weighted task rows `M qdot - u` of the request at `frames`.
    fn task_rows(&self, model: &RobotModel, frames: &[Pose; 8], req: &QpRequest) -> TaskRows {
        let p = &self.params;
        let axis: Vector3 = frames[7].rotation.matrix().column(2).into_owned();
        let p6 = frames[5].translation.vector;
        let (task_pose, jt) = match p.task {
            QpTask::Frame6 => (
                frames[5],
                jacobian_from_frames(model, frames, JacobianPoint::Frame6),
            ),
            QpTask::Needle => (
                frames[7],
                jacobian_from_frames(model, frames, JacobianPoint::Tip),
            ),
        };
        let pt = task_pose.translation.vector;
        let mut u_lin = req.v + req.w.cross(&(pt - p6));
        // The insertion moves the needle task's tip along the needle.
        if p.task == QpTask::Needle {
            u_lin += axis * req.u7;
        }
        // A pure insertion (insertion keys, no twist) moves q7 alone, as the paper's
        // keyboard does: the arm holds, so the needle line stays where the operator
        // aligned it (a damper that blocks the insertion near a rib must not turn it
        // into a motion of the arm off the line).
        let arm_held = req.u7 != 0.0 && req.v == Vector3::zeros() && req.w == Vector3::zeros();
        let proj = match p.task {
            QpTask::Needle => Matrix3::identity() - axis * axis.transpose(),
            QpTask::Frame6 => Matrix3::identity(),
        };
        let l = p.angular_length_m;
        let mut m = Mat7::zeros();
        let mut u = Vec7::zeros();
        let ja = proj * jt.fixed_rows::<3>(3) * l;
        let ua = proj * req.w * l;
        for r in 0..3 {
            for j in 0..7 {
                m[(r, j)] = jt[(r, j)];
                m[(3 + r, j)] = ja[(r, j)];
            }
            u[r] = u_lin[r];
            u[3 + r] = ua[r];
        }
        let wi = p.insertion_weight.sqrt();
        m[(6, 6)] = wi;
        u[6] = wi * req.u7;
        TaskRows {
            m,
            u,
            u_norm2: u.norm_squared(),
            axis,
            arm_held,
        }
    }

    /// The secondary motion before the null-space projection: toward the middle of the
    /// joint ranges and toward more manipulability.
    fn secondary_motion(&self, model: &RobotModel, q: &JointVector) -> Vec7 {
        let p = &self.params;
        let mut sec = Vec7::zeros();
        for i in 0..6 {
            let jl = model.joint(i);
            let half = 0.5 * (jl.upper - jl.lower);
            if half > 0.0 {
                let x = (q[i] - 0.5 * (jl.upper + jl.lower)) / half;
                sec[i] -= p.joint_limit_gain * x * x * x * p.joint_speed_max[i];
            }
        }
        if p.manipulability_gain > 0.0 {
            let f0 = log_manipulability(model, q);
            let mut g = Vec7::zeros();
            for i in 0..6 {
                let mut qh = *q;
                qh[i] += 1e-6;
                g[i] = (log_manipulability(model, &qh) - f0) / 1e-6;
            }
            sec += g * (p.manipulability_gain / (g.norm_squared() + 1.0));
        }
        sec
    }

    /// Loads a damper row for every near pair of `scene` at `q` and adds the clearance
    /// term to `sec`. Returns the dampers loaded and which of them demand an escape
    /// (a pair inside the safety distance).
    fn load_dampers(
        &mut self,
        model: &RobotModel,
        scene: Option<&Scene>,
        frames: &[Pose; 8],
        q: &JointVector,
        sec: &mut Vec7,
    ) -> (usize, [bool; problem::DAMPER_ROWS]) {
        let p = &self.params;
        let d = &mut self.data;
        d.damper_a = [[0.0; 7]; problem::DAMPER_ROWS];
        d.damper_b = [1.0; problem::DAMPER_ROWS];
        let mut dampers = 0;
        let mut escape = [false; problem::DAMPER_ROWS];
        let Some(scene) = scene else {
            self.near.clear();
            return (dampers, escape);
        };
        let (di, ds) = (p.influence_distance_m, p.safety_distance_m);
        scene.near_pairs(q, di, &mut self.near);
        let inv = scene.base_pose().inverse();
        for (k, pd) in self.near.as_slice().iter().enumerate() {
            let Some(row) = damper_row(model, scene, frames, &inv, pd) else {
                continue;
            };
            let b = p.damper_speed_m_s * (pd.distance - ds) / (di - ds);
            d.damper_a[k] = core::array::from_fn(|j| -row[j]);
            d.damper_b[k] = b;
            escape[k] = b > 0.0;
            dampers += 1;
            let f = ((di - pd.distance) / (di - ds)).clamp(0.0, 1.0);
            let g2 = row.norm_squared();
            if g2 > 1e-12 {
                *sec += row * (p.clearance_gain_m_s * f * f / g2);
            }
        }
        (dampers, escape)
    }

    /// Loads the cost `P = 2 (M'M + lambda I)`, `c = -2 M' u - 2 lambda sec`, scaled to
    /// order one (the interior-point solver's tolerances are absolute).
    fn load_cost(&mut self, task: &TaskRows, sec: &Vec7) {
        let p = &self.params;
        let d = &mut self.data;
        let mtm = task.m.transpose() * task.m;
        let mtm0 = task.m.transpose() * task.u;
        let k = 1.0 / (task.u_norm2 + 1e-10);
        for i in 0..N_VARS {
            for j in 0..N_VARS {
                d.p[i][j] = 2.0 * k * mtm[(i, j)];
            }
            d.p[i][i] += 2.0 * k * p.damping;
            d.c[i] = -2.0 * k * (mtm0[i] + p.damping * sec[i]);
        }
    }

    /// Loads the motor speed rows: motor `i`'s speed in counts/s per joint velocity
    /// (`M^-1` of the mixing over the drive's radians per count), over its limit.
    fn load_motors(&mut self, model: &RobotModel) {
        let p = &self.params;
        let columns: [kinematics::ActuatorVector; N_VARS] = core::array::from_fn(|j| {
            kinematics::mixing::actuators_from_joints(
                model,
                &JointVector::from_fn(|r, _| if r == j { 1.0 } else { 0.0 }),
            )
        });
        for (i, row) in self.data.motor_a.iter_mut().enumerate() {
            let scale =
                1.0 / (model.params().drives[i].rad_per_count() * p.motor_speed_max_counts_s[i]);
            *row = core::array::from_fn(|j| columns[j][i] * scale);
        }
    }

    /// Loads the insertion lock: no lateral tip velocity, no rotation.
    fn load_lock(&mut self, model: &RobotModel, frames: &[Pose; 8], axis: &Vector3) {
        let d = &mut self.data;
        let jtip = jacobian_from_frames(model, frames, JacobianPoint::Tip);
        let e1 = axis
            .cross(&Vector3::x())
            .try_normalize(1e-6)
            .unwrap_or_else(|| axis.cross(&Vector3::y()).normalize());
        let e2 = axis.cross(&e1);
        for j in 0..7 {
            let lin: Vector3 = jtip.fixed_view::<3, 1>(0, j).into_owned();
            d.lock_a[0][j] = e1.dot(&lin);
            d.lock_a[1][j] = e2.dot(&lin);
            for r in 0..3 {
                d.lock_a[2 + r][j] = jtip[(3 + r, j)];
            }
        }
        d.lock_b = [0.0; problem::LOCK_ROWS];
    }

    /// Solves in levels: the full problem, then relaxed (no acceleration limits, no
    /// damper demanding an escape). `None` when neither has a solution.
    fn solve_levels(
        &mut self,
        model: &RobotModel,
        q: &JointVector,
        req: &QpRequest,
        dt: Real,
        arm_held: bool,
        escape: &[bool; problem::DAMPER_ROWS],
    ) -> Option<([Real; N_VARS], QpLevel)> {
        for (relaxed, level) in [(false, QpLevel::Full), (true, QpLevel::Relaxed)] {
            self.data.bounds(
                model,
                &self.params,
                q,
                &self.prev_qd,
                req.u7,
                dt,
                !relaxed,
                arm_held,
            );
            if relaxed {
                for (b, e) in self.data.damper_b.iter_mut().zip(escape) {
                    if *e {
                        *b = 0.0;
                    }
                }
            }
            let res = match self.params.backend {
                QpBackend::ActiveSet => {
                    self.data.to_dense(req.inside, &mut self.dense_problem);
                    let r = self.dense.solve(&self.dense_problem);
                    self.last.iterations += self.dense.iterations;
                    r.ok().map(|x| core::array::from_fn(|i| x[i]))
                }
                QpBackend::Clarabel => {
                    let pr = if req.inside {
                        self.locked.as_mut()
                    } else {
                        self.free.as_mut()
                    }
                    .expect("clarabel's problems are built with the clarabel backend");
                    let r = pr.solve(&self.data);
                    self.last.iterations += pr.iterations();
                    r.ok()
                }
            };
            self.last.solves += 1;
            if let Some(z) = res {
                return Some((z, level));
            }
        }
        None
    }

    /// The constraint that bound the step at `qd`: the nearest damper at its bound, else
    /// a joint at its position, acceleration or speed bound, else the insertion lock in
    /// tissue.
    fn binding(&self, qd: &JointVector, inside: bool) -> Constraint {
        let d = &self.data;
        let mut nearest: Option<(Real, usize)> = None;
        for k in 0..problem::DAMPER_ROWS {
            let a = &d.damper_a[k];
            if a.iter().all(|v| *v == 0.0) {
                continue;
            }
            let lhs: Real = (0..7).map(|j| a[j] * qd[j]).sum();
            if lhs >= d.damper_b[k] - TIGHT {
                let dist = self.near.as_slice()[k].distance;
                if nearest.is_none_or(|(n, _)| dist < n) {
                    nearest = Some((dist, k));
                }
            }
        }
        if let Some((_, k)) = nearest
            && let Some(pair) = self.near.as_slice()[k].pair()
        {
            return Constraint::Obstacle(pair);
        }
        let mut best = Constraint::None;
        for (i, a) in d.motor_a.iter().enumerate() {
            let speed: Real = (0..7).map(|j| a[j] * qd[j]).sum();
            if speed.abs() >= 1.0 - 1e-6 {
                best = Constraint::MotorSpeed(i as u8);
            }
        }
        for i in 0..6 {
            for (upper, bound, kind) in [
                (false, d.lo[i], d.lo_kind[i]),
                (true, d.hi[i], d.hi_kind[i]),
            ] {
                let tight = if upper {
                    qd[i] >= bound - TIGHT
                } else {
                    qd[i] <= bound + TIGHT
                };
                if !tight {
                    continue;
                }
                let c = match kind {
                    BoundKind::Position => Constraint::JointLimit(i as u8),
                    BoundKind::Acceleration => Constraint::JointAcceleration(i as u8),
                    BoundKind::Speed => Constraint::JointSpeed(i as u8),
                    BoundKind::Request => continue,
                };
                if c.rank() > best.rank() {
                    best = c;
                }
            }
        }
        if best == Constraint::None && inside {
            Constraint::InsertionLock
        } else {
            best
        }
    }
}

/// The task of one step: the weighted rows `M`, the weighted command `u`, its squared
/// norm, the needle axis and whether the arm holds (a pure insertion).
struct TaskRows {
    m: Mat7,
    u: Vec7,
    u_norm2: Real,
    axis: Vector3,
    arm_held: bool,
}

/// The status a person reads after a step reached `q_new` having executed the fraction
/// `s` of the command, bound by `constraint`.
fn step_status(
    model: &RobotModel,
    q_new: &JointVector,
    s: Real,
    constraint: Constraint,
    inside: bool,
) -> MotionStatus {
    let tracking = if inside {
        MotionStatus::InsertionLocked
    } else {
        MotionStatus::Following
    };
    match constraint {
        Constraint::Obstacle(_) if s <= 1e-3 => MotionStatus::HaltForCollision,
        Constraint::Obstacle(_) => MotionStatus::SlideAlongObstacle,
        _ if s >= 0.999 => tracking,
        _ if crate::motion::joint_at_limit(model, q_new).is_some() => MotionStatus::JointBound,
        _ => tracking,
    }
}

/// The damper row `n' (J_part - J_other)` (rate of the pair's distance per joint
/// velocity, base frame) of a near pair, or `None` when its normal is undefined.
fn damper_row(
    model: &RobotModel,
    scene: &Scene,
    frames: &[Pose; 8],
    inv_base: &Pose,
    pd: &PartDistance,
) -> Option<Vec7> {
    let diff = Vector3::from(pd.on_part) - Vector3::from(pd.on_other);
    let len = diff.norm();
    if len < 1e-9 {
        return None;
    }
    let n_scene = diff * (pd.distance.signum() / len);
    let n = inv_base.rotation * n_scene;
    let point = |w: &[f64; 3]| (inv_base * nalgebra::Point3::from(Vector3::from(*w))).coords;
    let (fa, _) = scene.robot().local(pd.part);
    let ja = jacobian_at_point(model, frames, fa, &point(&pd.on_part));
    let mut row = ja.fixed_rows::<3>(0).transpose() * n;
    if let Other::Part(b) = pd.other {
        let (fb, _) = scene.robot().local(b);
        let jb = jacobian_at_point(model, frames, fb, &point(&pd.on_other));
        row -= jb.fixed_rows::<3>(0).transpose() * n;
    }
    Some(row)
}
