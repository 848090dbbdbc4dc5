//! The 400 Hz teleoperation law, independent of devices, network and clocks.
//!
//! Each cycle ([`Teleop::cycle`]) takes the guarded input (a twist in m/s and rad/s, gamma,
//! and the momentary actions) and the commanded configuration, and returns the next
//! commanded configuration and a status a person can read:
//!
//! 1. The frame-6 target moves as in the paper: `p += gamma v dt`,
//!    `R = euler2mat(gamma r dt) R` (base frame), after a Cartesian speed limit.
//!    Insertion (q7) moves by `insertion_step_m` per insert/retract action.
//! 2. When the needle tip is inside the patient, only motion along the needle axis is
//!    allowed: the twist is projected onto the axis and rotation is dropped.
//! 3. One IK step (kinematics, damped least squares, q7 locked) toward the target.
//! 4. Singularity scaling: the step is scaled down linearly as the condition number of the
//!    frame-6 Jacobian grows from `decelerate_condition` to `halt_condition`, unless the
//!    step lowers the condition number (moving away is always allowed).
//! 5. Collision scaling: as the clearance `d` to the bore, table or patient falls below
//!    `slow_distance`, the step is scaled by `1 - exp(-k (d - stop_distance))` (zero at
//!    `stop_distance`), unless the step increases the clearance.
//! 6. The final candidate is checked by the [`Gate`]; a configuration that collides is
//!    never commanded: the previous command is held.
//!
//! The target is re-seeded from the commanded configuration whenever motion is held, so
//! the arm never jumps to catch up with a target that moved while it could not follow.
//!
//! The twist is first turned from its command frame (and the pivot) into the frame-6
//! twist ([`crate::command`]). With [`Solver::Qp`] steps 3 to 5 are one constrained QP
//! instead ([`crate::qp`]); the gate stays the last check.

use crate::command::{CommandFrame, euler2mat, frame6_twist};
use crate::qp::{QpParams, QpRequest, QpStep, Solver};
use kinematics::ik::{self, IkOptions, Target, TaskFrame};
use kinematics::{
    JacobianPoint, JointVector, Pose, Real, RobotModel, Rotation3, Vector3, fk_all, fk_frame6,
    fk_tip, jacobian,
};

/// The robot part and what it is closest to (or collides with): two small ids, named
/// only when shown, so the loop never formats or allocates for it.
pub use crate::motion::{Clearance, Constraint, ContactPair, Gate, MotionStatus};

/// Tuning of the loop (from the host configuration's `limits`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TeleopParams {
    /// Loop period (s): 1/400.
    pub dt: Real,
    /// Largest tip linear speed commanded (m/s).
    pub max_speed: Real,
    /// Largest angular speed commanded (rad/s).
    pub max_angular_speed: Real,
    /// Needle insertion per key action (m).
    pub insertion_step: Real,
    /// Condition number at which motion starts to slow.
    pub decelerate_condition: Real,
    /// Condition number at which motion toward the singularity stops.
    pub halt_condition: Real,
    /// Clearance below which motion slows (m).
    pub slow_distance: Real,
    /// Clearance at which motion toward the obstacle stops (m).
    pub stop_distance: Real,
    /// Exponential rate of the collision scaling (1/m).
    pub collision_rate: Real,
    /// The step: damped least squares or the QP.
    pub solver: Solver,
    /// The QP's weights, distances and limits.
    pub qp: QpParams,
    /// The frame the device's twist is expressed in.
    pub frame: CommandFrame,
    /// Rotation base <- patient axes (the registration's, or the scene frame's).
    pub patient_rotation: Rotation3,
    /// Pivot mode: the pivot is the point this far (m) ahead of the needle tip along its
    /// axis, fixed when the loop is re-seeded (armed); `None`: no pivot.
    pub pivot_offset: Option<Real>,
}

impl Default for TeleopParams {
    fn default() -> Self {
        Self {
            dt: 1.0 / 400.0,
            max_speed: 0.01,
            max_angular_speed: 0.2,
            insertion_step: 1e-4,
            decelerate_condition: 17.0,
            halt_condition: 30.0,
            slow_distance: 0.02,
            stop_distance: 0.002,
            collision_rate: 300.0,
            solver: Solver::default(),
            qp: QpParams::default(),
            frame: CommandFrame::Base,
            patient_rotation: Rotation3::identity(),
            pivot_offset: None,
        }
    }
}

/// The request of one cycle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CycleInput {
    /// `[vx vy vz wx wy wz]` in m/s and rad/s (base frame), before gamma.
    pub twist: [Real; 6],
    /// Gamma in (0, 1].
    pub gamma: Real,
    /// Net insertion steps this cycle (+ insert, - retract).
    pub insert_steps: i32,
    /// False when the input guard inhibits motion (no deadman, clutch, stop...).
    pub enabled: bool,
}

/// What one cycle produced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CycleOutput {
    /// The configuration to command (equal to the previous one when held).
    pub q: JointVector,
    /// Status of this cycle.
    pub status: MotionStatus,
    /// The fraction of the command executed (0..1): the product of the collision and
    /// singularity scalings (DLS), the executed part of the commanded task motion (QP).
    pub scale: Real,
    /// The constraint that bound the motion (what dropped part of the command).
    pub constraint: Constraint,
    /// Clearance of the commanded configuration.
    pub clearance: Clearance,
    /// Condition number of the frame-6 Jacobian at the commanded configuration.
    pub condition: Real,
    /// The frame-6 target after this cycle.
    pub target: Pose,
}

/// The teleoperation state: the commanded configuration and the frame-6 target.
#[derive(Clone, Debug)]
pub struct Teleop {
    model: RobotModel,
    params: TeleopParams,
    ik: IkOptions,
    q: JointVector,
    target: Pose,
    qp: Option<Box<QpStep>>,
    pivot: Option<Vector3>,
    gate_refusals: u64,
}

/// IK iterations of a DLS step while the needle is in the tissue.
const LOCKED_IK_ITERATIONS: u32 = 8;

/// In the tissue, the largest motion of the tip off the needle's axis (m) and the largest
/// turn of the axis (rad) a DLS candidate may make in one cycle.
pub const LOCK_TOLERANCE: Real = 1e-6;

/// Whether the step from `q` to `q_new` keeps the needle's line: its axis turns by at
/// most [`LOCK_TOLERANCE`] and its tip moves off the axis by at most as much.
fn keeps_axis(model: &RobotModel, q: &JointVector, q_new: &JointVector) -> bool {
    let (a, b) = (fk_tip(model, q), fk_tip(model, q_new));
    let axis: Vector3 = a.rotation.matrix().column(2).into_owned();
    let d = b.translation.vector - a.translation.vector;
    let lateral = (d - axis * d.dot(&axis)).norm();
    let turn = b.rotation.matrix().column(2).into_owned().angle(&axis);
    lateral <= LOCK_TOLERANCE && turn <= LOCK_TOLERANCE
}

/// Condition number of the 6x6 frame-6 Jacobian (joints 1..6), orientation rows scaled by
/// 0.1 m/rad, from its singular values.
pub fn condition_number(model: &RobotModel, q: &JointVector) -> Real {
    let j = jacobian(model, q, JacobianPoint::Frame6);
    let mut m = j.fixed_columns::<6>(0).into_owned();
    for r in 3..6 {
        for c in 0..6 {
            m[(r, c)] *= 0.1;
        }
    }
    let sv = m.singular_values();
    let (mut lo, mut hi): (Real, Real) = (Real::INFINITY, 0.0);
    for s in sv.iter() {
        lo = lo.min(*s);
        hi = hi.max(*s);
    }
    if lo <= 0.0 { Real::INFINITY } else { hi / lo }
}

impl Teleop {
    /// Starts at the commanded configuration `q` (within limits).
    pub fn new(model: RobotModel, params: TeleopParams, q: JointVector) -> Self {
        let q = model.clamp(&q);
        let target = fk_frame6(&model, &q);
        let mut t = Self {
            model,
            params,
            ik: IkOptions {
                locked: 1 << 6,
                ..IkOptions::default()
            },
            q,
            target,
            qp: (params.solver == Solver::Qp).then(|| Box::new(QpStep::new(params.qp))),
            pivot: None,
            gate_refusals: 0,
        };
        t.reseed(&q);
        t
    }

    /// The pivot point (base frame), in pivot mode.
    pub fn pivot(&self) -> Option<Vector3> {
        self.pivot
    }

    /// Candidates the gate refused so far (the QP should make this rare).
    pub fn gate_refusals(&self) -> u64 {
        self.gate_refusals
    }

    /// The QP state, with [`Solver::Qp`].
    pub fn qp(&self) -> Option<&QpStep> {
        self.qp.as_deref()
    }

    /// The commanded configuration.
    pub fn q(&self) -> &JointVector {
        &self.q
    }

    /// The frame-6 target.
    pub fn target(&self) -> &Pose {
        &self.target
    }

    /// Re-seeds the loop from a configuration (after arming, a fault, a clutch release):
    /// the target becomes the frame-6 pose of `q`, so nothing jumps.
    pub fn reseed(&mut self, q: &JointVector) {
        self.q = self.model.clamp(q);
        self.target = fk_frame6(&self.model, &self.q);
        if let Some(qp) = &mut self.qp {
            qp.forget();
        }
        self.pivot = self.params.pivot_offset.map(|off| {
            let tip = fk_tip(&self.model, &self.q);
            tip.translation.vector + tip.rotation.matrix().column(2) * off
        });
    }

    /// [`reseed`](Self::reseed) at `q` moving at `qdot` (the QP's acceleration limits start
    /// from it): a replay re-starting in the middle of a motion.
    pub fn reseed_moving(&mut self, q: &JointVector, qdot: &JointVector) {
        self.reseed(q);
        if let Some(qp) = &mut self.qp {
            qp.set_previous_velocity(qdot);
        }
    }

    /// The needle axis (tip z) at the commanded configuration.
    pub fn needle_axis(&self) -> Vector3 {
        fk_tip(&self.model, &self.q)
            .rotation
            .matrix()
            .column(2)
            .into_owned()
    }

    fn step_to(&self, target: &Pose, q7: Real, inside: bool) -> Option<(JointVector, u8)> {
        let mut q = self.q;
        q[6] = q7;
        let t = Target::Pose {
            frame: TaskFrame::Frame6,
            pose: *target,
        };
        // In the tissue the step must keep the needle's axis: iterate until the damped
        // step's residual is negligible (a turn of about 1e-5 rad per cycle after two).
        let iterations = if inside { LOCKED_IK_ITERATIONS } else { 2 };
        ik::step(&self.model, &q, &t, &self.ik, iterations)
            .ok()
            .map(|s| (s.q, s.at_limit))
    }

    /// One cycle of a joint-space move toward `goal` (pre-positioning, like dVRK's
    /// `move_jp`): every joint steps toward its goal by at most `speed[i] dt` (m/s or
    /// rad/s), within the joint limits; a step the [`Gate`] refuses is not taken (the
    /// command holds, `HaltForCollision`). The target is re-seeded from the command.
    pub fn joint_move(
        &mut self,
        goal: &JointVector,
        speed: &JointVector,
        gate: &mut dyn Gate,
    ) -> CycleOutput {
        let dt = self.params.dt;
        let here = self.q;
        let step =
            JointVector::from_fn(|i, _| (goal[i] - here[i]).clamp(-speed[i] * dt, speed[i] * dt));
        let next = self.model.clamp(&(here + step));
        let clearance = gate.clearance(&next);
        let q = if clearance.collides { here } else { next };
        self.reseed(&q);
        CycleOutput {
            q,
            status: if clearance.collides {
                MotionStatus::HaltForCollision
            } else {
                MotionStatus::Following
            },
            scale: 1.0,
            constraint: if clearance.collides {
                clearance
                    .pair
                    .map_or(Constraint::None, Constraint::Obstacle)
            } else {
                Constraint::None
            },
            clearance,
            condition: condition_number(&self.model, &q),
            target: self.target,
        }
    }

    /// One cycle of the loop. See the module documentation for the law.
    pub fn cycle(&mut self, input: &CycleInput, gate: &mut dyn Gate) -> CycleOutput {
        let p = self.params;
        let here = gate.clearance(&self.q);
        let cond_here = condition_number(&self.model, &self.q);
        let hold = |s: &mut Self, status, clearance: Clearance, cond| {
            s.target = fk_frame6(&s.model, &s.q);
            if let Some(qp) = &mut s.qp {
                qp.forget();
            }
            CycleOutput {
                q: s.q,
                status,
                scale: 0.0,
                constraint: dls_constraint(&s.model, &s.q, status, &clearance),
                clearance,
                condition: cond,
                target: s.target,
            }
        };
        let valid = input.twist.iter().all(|v| v.is_finite())
            && input.gamma.is_finite()
            && input.gamma > 0.0
            && input.gamma <= 1.0;
        if !input.enabled || !valid {
            return hold(self, MotionStatus::Idle, here, cond_here);
        }
        let gamma = input.gamma;
        let mut v = Vector3::new(input.twist[0], input.twist[1], input.twist[2]) * gamma;
        let mut w = Vector3::new(input.twist[3], input.twist[4], input.twist[5]) * gamma;
        if v.norm() > p.max_speed {
            v *= p.max_speed / v.norm();
        }
        if w.norm() > p.max_angular_speed {
            w *= p.max_angular_speed / w.norm();
        }
        if p.frame != CommandFrame::Base || self.pivot.is_some() {
            let frames = fk_all(&self.model, &self.q);
            (v, w) = frame6_twist(
                p.frame,
                &p.patient_rotation,
                self.pivot.as_ref(),
                &frames,
                &v,
                &w,
                p.dt,
            );
        }
        let mut status = MotionStatus::Following;
        let inside = here.needle_depth.is_some();
        if inside {
            // The needle is in tissue: no sideways motion, no rotation.
            let a = self.needle_axis();
            v = a * v.dot(&a);
            w = Vector3::zeros();
            status = MotionStatus::InsertionLocked;
        }
        let j = self.model.joint(6);
        let q7 =
            (self.q[6] + input.insert_steps as Real * p.insertion_step).clamp(j.lower, j.upper);
        if v.norm() == 0.0 && w.norm() == 0.0 && q7 == self.q[6] {
            return hold(
                self,
                if inside { status } else { MotionStatus::Idle },
                here,
                cond_here,
            );
        }
        if let Some(mut qp) = self.qp.take() {
            let req = QpRequest {
                v,
                w,
                u7: (q7 - self.q[6]) / p.dt,
                inside,
            };
            let out = self.qp_cycle(&mut qp, &req, here, gate);
            self.qp = Some(qp);
            return out;
        }
        let candidate_target = |scale: Real, base: &Pose| -> Pose {
            let dp = v * (p.dt * scale);
            let dr = euler2mat(&(w * (p.dt * scale)));
            Pose::from_parts((base.translation.vector + dp).into(), dr * base.rotation)
        };
        let base = self.target;
        let Some((q_full, limit_full)) = self.step_to(&candidate_target(1.0, &base), q7, inside)
        else {
            return hold(self, MotionStatus::HaltForSingularity, here, cond_here);
        };
        // Singularity scaling (always allow moving away).
        let mut scale: Real = 1.0;
        let cond_full = condition_number(&self.model, &q_full);
        if cond_full > cond_here && cond_here > p.decelerate_condition {
            let s = ((p.halt_condition - cond_here) / (p.halt_condition - p.decelerate_condition))
                .clamp(0.0, 1.0);
            scale = scale.min(s);
            status = if s == 0.0 {
                MotionStatus::HaltForSingularity
            } else {
                MotionStatus::DecelerateForSingularity
            };
        }
        // Collision scaling (always allow moving away). The full step's clearance is
        // needed only near an obstacle or when the full step is taken.
        let near = here.distance < p.slow_distance;
        let full = (near || scale >= 1.0).then(|| gate.clearance(&q_full));
        if let Some(full) = full
            && near
            && full.distance < here.distance
        {
            let s = if here.distance <= p.stop_distance {
                0.0
            } else {
                (1.0 - (-p.collision_rate * (here.distance - p.stop_distance)).exp())
                    .clamp(0.0, 1.0)
            };
            if s < scale {
                scale = s;
                status = if s == 0.0 {
                    MotionStatus::HaltForCollision
                } else {
                    MotionStatus::DecelerateForCollision
                };
            }
        }
        let (q_new, at_limit, clearance) = if let (true, Some(full)) = (scale >= 1.0, full) {
            (q_full, limit_full, full)
        } else if scale > 0.0 {
            let q7s = self.q[6] + (q7 - self.q[6]) * scale;
            match self.step_to(&candidate_target(scale, &base), q7s, inside) {
                Some((qn, lim)) => {
                    let c = gate.clearance(&qn);
                    (qn, lim, c)
                }
                None => return hold(self, MotionStatus::HaltForSingularity, here, cond_here),
            }
        } else {
            return hold(self, status, here, cond_here);
        };
        // In the tissue the IK's residual must not turn the needle or move its tip off
        // the axis: such a candidate is replaced by the insertion alone (the arm holds, q7
        // moves), which keeps the axis exactly.
        let lock_fallback = inside && !keeps_axis(&self.model, &self.q, &q_new);
        let (q_new, clearance) = if lock_fallback {
            let mut qn = self.q;
            qn[6] = q_new[6];
            let c = gate.clearance(&qn);
            (qn, c)
        } else {
            (q_new, clearance)
        };
        if clearance.collides {
            self.gate_refusals += 1;
            return hold(self, MotionStatus::HaltForCollision, here, cond_here);
        }
        if at_limit != 0 && status == MotionStatus::Following {
            status = MotionStatus::JointBound;
        }
        self.q = q_new;
        self.target = candidate_target(scale, &base);
        if at_limit != 0 || lock_fallback {
            // The arm could not follow: re-seed so the target does not run away.
            self.target = fk_frame6(&self.model, &self.q);
        }
        CycleOutput {
            q: self.q,
            status,
            scale,
            constraint: dls_constraint(&self.model, &self.q, status, &clearance),
            clearance,
            condition: condition_number(&self.model, &self.q),
            target: self.target,
        }
    }
}

impl Teleop {
    /// The QP step of one cycle, then the gate.
    fn qp_cycle(
        &mut self,
        qp: &mut QpStep,
        req: &QpRequest,
        here: Clearance,
        gate: &mut dyn Gate,
    ) -> CycleOutput {
        let o = qp.step(
            &self.model,
            self.params.dt,
            &self.q,
            req,
            gate.collision_scene(),
        );
        let clearance = if o.q == self.q {
            here
        } else {
            gate.clearance(&o.q)
        };
        let (q, status, scale, constraint, clearance) = if clearance.collides {
            self.gate_refusals += 1;
            qp.forget();
            (
                self.q,
                MotionStatus::HaltForCollision,
                0.0,
                clearance
                    .pair
                    .map_or(Constraint::None, Constraint::Obstacle),
                here,
            )
        } else {
            (o.q, o.status, o.scale, o.constraint, clearance)
        };
        self.q = q;
        self.target = fk_frame6(&self.model, &self.q);
        CycleOutput {
            q,
            status,
            scale,
            constraint,
            clearance,
            condition: condition_number(&self.model, &q),
            target: self.target,
        }
    }
}

/// The constraint a DLS cycle (or a hold) reports from its status: the nearest pair when
/// it slowed or held for a collision, the first joint at a limit, the insertion lock.
fn dls_constraint(
    model: &RobotModel,
    q: &JointVector,
    status: MotionStatus,
    clearance: &Clearance,
) -> Constraint {
    match status {
        MotionStatus::DecelerateForCollision
        | MotionStatus::HaltForCollision
        | MotionStatus::SlideAlongObstacle => clearance
            .pair
            .map_or(Constraint::None, Constraint::Obstacle),
        MotionStatus::DecelerateForSingularity | MotionStatus::HaltForSingularity => {
            Constraint::Singularity
        }
        MotionStatus::JointBound => crate::motion::joint_at_limit(model, q)
            .map_or(Constraint::None, |i| Constraint::JointLimit(i as u8)),
        MotionStatus::InsertionLocked => Constraint::InsertionLock,
        MotionStatus::Following | MotionStatus::Idle => Constraint::None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wall `x = wall_x` that no robot frame origin may pass, and a "skin" plane
    /// `z = skin_z` beyond which the needle tip counts as inside the patient.
    struct Wall {
        wall_x: Real,
        skin_z: Real,
        model: RobotModel,
    }

    impl Wall {
        /// A wall and a skin too far away to matter.
        fn far(model: RobotModel) -> Self {
            Wall {
                wall_x: 10.0,
                skin_z: 10.0,
                model,
            }
        }
    }

    impl Gate for Wall {
        fn clearance(&mut self, q: &JointVector) -> Clearance {
            let frames = fk_all(&self.model, q);
            let d = frames
                .iter()
                .map(|f| self.wall_x - f.translation.vector.x)
                .fold(Real::INFINITY, Real::min);
            let tip_z = frames[7].translation.vector.z;
            Clearance {
                distance: d,
                collides: d < 0.001,
                pair: None,
                needle_depth: (tip_z > self.skin_z).then_some(tip_z - self.skin_z),
            }
        }
    }

    /// The paper's law (damped least squares with the whole step scaled).
    fn dls_params() -> TeleopParams {
        TeleopParams {
            solver: Solver::Dls,
            ..TeleopParams::default()
        }
    }

    fn start() -> (RobotModel, JointVector) {
        (
            RobotModel::paper(),
            JointVector::from_column_slice(&[0.0, 0.0, 0.2, 0.1, -0.2, 0.15, 0.01]),
        )
    }

    fn input(twist: [Real; 6], gamma: Real) -> CycleInput {
        CycleInput {
            twist,
            gamma,
            insert_steps: 0,
            enabled: true,
        }
    }

    #[test]
    fn follows_the_papers_law_and_the_speed_limit() {
        let (m, q) = start();
        let mut t = Teleop::new(m, dls_params(), q);
        let mut gate = Wall::far(m);
        let p0 = fk_frame6(&m, &q).translation.vector;
        // 0.008 m/s at gamma 0.5 for one second: 4 mm along y.
        for _ in 0..400 {
            let o = t.cycle(&input([0.0, 0.008, 0.0, 0.0, 0.0, 0.0], 0.5), &mut gate);
            assert_eq!(o.status, MotionStatus::Following);
        }
        let moved = fk_frame6(&m, t.q()).translation.vector - p0;
        assert!(
            (moved - Vector3::new(0.0, 0.004, 0.0)).norm() < 2e-5,
            "{moved}"
        );
        // A full-scale 1 m/s request is limited to max_speed.
        let before = fk_frame6(&m, t.q()).translation.vector;
        t.cycle(&input([1.0, 0.0, 0.0, 0.0, 0.0, 0.0], 1.0), &mut gate);
        let step = (fk_frame6(&m, t.q()).translation.vector - before).norm();
        assert!((step - 0.01 / 400.0).abs() < 1e-7, "{step}");
    }

    #[test]
    fn disabled_input_holds_and_reseeds_the_target() {
        let (m, q) = start();
        let mut t = Teleop::new(m, TeleopParams::default(), q);
        let mut gate = Wall::far(m);
        let o = t.cycle(
            &CycleInput {
                enabled: false,
                ..input([0.01, 0.0, 0.0, 0.0, 0.0, 0.0], 1.0)
            },
            &mut gate,
        );
        assert_eq!(o.status, MotionStatus::Idle);
        assert_eq!(o.q, q);
        assert_eq!(o.target, fk_frame6(&m, &q));
    }

    #[test]
    fn approaching_a_wall_slows_and_never_commands_contact() {
        let (m, q) = start();
        let mut t = Teleop::new(m, dls_params(), q);
        let x0 = fk_all(&m, &q)
            .iter()
            .map(|f| f.translation.vector.x)
            .fold(Real::NEG_INFINITY, Real::max);
        let mut gate = Wall {
            wall_x: x0 + 0.01,
            skin_z: 10.0,
            model: m,
        };
        let mut statuses = Vec::new();
        for _ in 0..4000 {
            let o = t.cycle(&input([0.01, 0.0, 0.0, 0.0, 0.0, 0.0], 1.0), &mut gate);
            assert!(
                !gate.clearance(&o.q).collides,
                "a colliding configuration was commanded"
            );
            statuses.push(o.status);
        }
        assert!(statuses.contains(&MotionStatus::DecelerateForCollision));
        let d = gate.clearance(t.q()).distance;
        assert!(d > 0.001 && d < 0.004, "stops near the stop distance: {d}");
        // Moving away is always allowed.
        let o = t.cycle(&input([-0.01, 0.0, 0.0, 0.0, 0.0, 0.0], 1.0), &mut gate);
        assert_eq!(o.status, MotionStatus::Following);
        assert!(gate.clearance(&o.q).distance > d);
    }

    #[test]
    fn joint_move_steps_at_the_joint_speed_and_holds_before_a_collision() {
        let (m, q) = start();
        let mut t = Teleop::new(m, TeleopParams::default(), q);
        let mut gate = Wall::far(m);
        let speed = JointVector::from_element(0.1);
        let mut goal = q;
        goal[3] += 0.0001;
        goal[4] -= 0.5;
        let o = t.joint_move(&goal, &speed, &mut gate);
        assert_eq!(o.status, MotionStatus::Following);
        // Joint 4 reaches its goal in one step, joint 5 moves by speed * dt.
        assert!((o.q[3] - goal[3]).abs() < 1e-12);
        assert!((o.q[4] - (q[4] - 0.1 / 400.0)).abs() < 1e-12);
        assert_eq!(o.target, fk_frame6(&m, &o.q));
        // A gate that refuses every configuration: the move holds.
        struct Refuse;
        impl Gate for Refuse {
            fn clearance(&mut self, _q: &JointVector) -> Clearance {
                Clearance {
                    distance: -0.001,
                    collides: true,
                    pair: None,
                    needle_depth: None,
                }
            }
        }
        let before = *t.q();
        let o = t.joint_move(&goal, &speed, &mut Refuse);
        assert_eq!(o.status, MotionStatus::HaltForCollision);
        assert_eq!(o.q, before);
    }

    /// Drives 200 cycles of lateral and rotational input with insertion steps while the
    /// tip is below the skin; returns the insertion done.
    fn drive_locked(params: TeleopParams) -> f64 {
        let (m, q) = start();
        let tip0 = fk_tip(&m, &q);
        let mut t = Teleop::new(m, params, q);
        let mut gate = Wall {
            wall_x: 10.0,
            skin_z: tip0.translation.vector.z - 0.005,
            model: m,
        };
        let axis = tip0.rotation.matrix().column(2).into_owned();
        for k in 0..200u32 {
            let mut inp = input([0.01, -0.01, 0.005, 0.2, 0.1, -0.1], 1.0);
            inp.insert_steps = if k.is_multiple_of(2) { 1 } else { 0 };
            let o = t.cycle(&inp, &mut gate);
            assert_eq!(
                o.status,
                MotionStatus::InsertionLocked,
                "cycle {k} {:?} {}",
                o.q,
                o.scale
            );
            let tip = fk_tip(&m, &o.q);
            let d = tip.translation.vector - tip0.translation.vector;
            let lateral = (d - axis * d.dot(&axis)).norm();
            assert!(lateral < 2e-6, "sideways motion {lateral} at cycle {k}");
            assert!(tip.rotation.matrix().column(2).into_owned().angle(&axis) < 1e-5);
        }
        t.q()[6] - q[6]
    }

    #[test]
    fn insertion_lock_allows_only_motion_along_the_needle() {
        // 100 insertion steps of 0.1 mm.
        let inserted = drive_locked(dls_params());
        assert!((inserted - 100.0 * 1e-4).abs() < 1e-12, "{inserted}");
    }

    fn qp_params() -> TeleopParams {
        TeleopParams {
            solver: Solver::Qp,
            ..TeleopParams::default()
        }
    }

    #[test]
    fn the_qp_step_follows_the_needle_and_keeps_its_axis() {
        let (m, q) = start();
        let mut t = Teleop::new(m, qp_params(), q);
        let mut gate = Wall::far(m);
        let tip0 = fk_tip(&m, &q);
        for _ in 0..400 {
            let o = t.cycle(&input([0.0, 0.008, 0.0, 0.0, 0.0, 0.0], 0.5), &mut gate);
            assert_eq!(o.status, MotionStatus::Following);
        }
        let tip = fk_tip(&m, t.q());
        let moved = tip.translation.vector - tip0.translation.vector;
        // 4 mm along y, less the acceleration ramp of the first cycles.
        assert!(
            (moved - Vector3::new(0.0, 0.004, 0.0)).norm() < 5e-5,
            "{moved}"
        );
        let axis = |p: &Pose| p.rotation.matrix().column(2).into_owned();
        assert!(axis(&tip).angle(&axis(&tip0)) < 1e-4);
        assert_eq!(t.gate_refusals(), 0);
        // A rotation command turns the needle axis at the commanded rate (roll free).
        let a0 = axis(&fk_tip(&m, t.q()));
        for _ in 0..400 {
            t.cycle(&input([0.0, 0.0, 0.0, 0.1, 0.0, 0.0], 1.0), &mut gate);
        }
        let a1 = axis(&fk_tip(&m, t.q()));
        let expected = euler2mat(&Vector3::new(0.1, 0.0, 0.0)) * a0;
        assert!(a1.angle(&expected) < 3e-3, "{}", a1.angle(&expected));
    }

    #[test]
    fn the_qp_step_keeps_the_insertion_lock() {
        // 100 insertion steps of 0.1 mm, scaled with the task only while the arm's
        // acceleration ramps up.
        let inserted = drive_locked(qp_params());
        assert!(
            inserted <= 100.0 * 1e-4 + 1e-12 && inserted > 99.0 * 1e-4,
            "{inserted}"
        );
    }

    #[test]
    fn the_qp_step_stays_inside_the_joint_limits() {
        let (m, mut q) = start();
        q[3] = 0.8;
        let mut t = Teleop::new(m, qp_params(), q);
        let mut gate = Wall::far(m);
        for _ in 0..2000 {
            let o = t.cycle(&input([0.01, 0.01, -0.01, 0.2, -0.2, 0.2], 1.0), &mut gate);
            assert!(m.within_limits(&o.q), "{:?}", o.q);
        }
    }
}
