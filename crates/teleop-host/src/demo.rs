//! The simulated biopsy approach: planning and the scripted operator of `ctbot demo`.
//!
//! Planning ([`plan_biopsy`]): for a target in the lung, needle directions are tried in
//! order of closeness to the anterior-posterior axis (a near-perpendicular entry). A
//! direction is kept when the straight path to the target crosses no rib, spine, heart
//! or scapula and keeps `min_bone_clearance` from them (so it goes through an
//! intercostal space), when the needle inserted to depth fits q7's range, when the
//! needle task IK (q7 held) finds a configuration for the pre-insertion pose (tip
//! `standoff` before the skin), and when that configuration and every millimetre of the
//! insertion are free of collisions (the needle may enter the skin and lung; the driver,
//! links and endoscope may not).
//!
//! The operator ([`Pilot`]) then does what a radiologist does with the SpaceMouse and the
//! keyboard, through the whole input chain (guard, deadman, gamma buttons):
//! pre-position in joint space near the plan, align frame 6 (the needle line, when the
//! loop leaves the roll about the needle free) with proportional puck
//! deflections (gamma 1, then 0.3 for the last millimetres), insert with 0.1 mm key
//! steps to depth, dwell while the board settles, retract, release.

use crate::input::{InputEvent, InputReading, KeyAction};
use crate::session::{Driver, View};
use collision::phantom::StructureKind;
use collision::scene::Scene;
use kinematics::{
    JointVector, Pose, Real, RobotModel, Vector3, fk_frame6, fk_tip, rotation_vector,
};

/// A planned needle placement.
#[derive(Clone, Debug)]
pub struct BiopsyPlan {
    /// Target (scene frame, m).
    pub target: Vector3,
    /// Skin entry point (scene frame, m).
    pub entry: Vector3,
    /// Needle direction (scene frame, unit).
    pub direction: Vector3,
    /// Depth from the skin to the target (m).
    pub depth: Real,
    /// Tip distance before the skin at the pre-insertion pose (m).
    pub standoff: Real,
    /// Pre-insertion configuration (tip `standoff` before the skin).
    pub q_pre: JointVector,
    /// q7 at the target.
    pub q7_target: Real,
    /// Smallest distance between the path and a bone or the heart (m).
    pub bone_clearance: Real,
    /// Names of the structures the path passes through.
    pub crossed: Vec<String>,
    /// Angle between the needle and the anterior-posterior axis (rad).
    pub tilt: Real,
}

/// Planning settings.
#[derive(Clone, Copy, Debug)]
pub struct PlanOptions {
    /// Tip distance before the skin at the pre-insertion pose (m).
    pub standoff: Real,
    /// q7 at the pre-insertion pose (m).
    pub q7_start: Real,
    /// Smallest distance between the path and a rib, spine, heart or scapula (m).
    pub min_bone_clearance: Real,
    /// Collision margin of the robot (m).
    pub margin: Real,
}

impl Default for PlanOptions {
    fn default() -> Self {
        Self {
            standoff: 0.01,
            q7_start: 0.002,
            min_bone_clearance: 0.002,
            margin: 0.002,
        }
    }
}

/// The demo's target: right upper lobe, between ribs 8 and 9 of the MIRD phantom
/// (intercostal space z 0.563..0.577 m), 4.5 cm behind the anterior lung surface.
pub const RUL_TARGET: [Real; 3] = [-0.085, -0.03, 0.570];

/// Plans a needle path to `target` (scene frame). See the module documentation.
pub fn plan_biopsy(
    scene: &Scene,
    model: &RobotModel,
    target: &Vector3,
    o: &PlanOptions,
) -> Result<BiopsyPlan, String> {
    let mut tried = 0;
    let mut reasons: std::collections::BTreeMap<&'static str, usize> = Default::default();
    // Candidate directions: tilt from +y (posterior, into the chest) toward -z (feet)
    // and sideways, nearest to perpendicular first.
    let mut cands: Vec<(Real, Real)> = Vec::new();
    for th in (-20..=60).step_by(5) {
        for ph in (-30..=30).step_by(5) {
            cands.push(((th as Real).to_radians(), (ph as Real).to_radians()));
        }
    }
    cands.sort_by(|a, b| (a.0.abs() + a.1.abs()).total_cmp(&(b.0.abs() + b.1.abs())));
    for (th, ph) in cands {
        tried += 1;
        let d = Vector3::new(ph.sin(), ph.cos() * th.cos(), -ph.cos() * th.sin()).normalize();
        let reach = 0.25;
        let start = target - d * reach;
        let hits = scene.path_hits(&start, &d, reach);
        let mut entry_s = None;
        let mut bone = Real::INFINITY;
        let mut crossed = Vec::new();
        let mut blocked = false;
        for h in &hits {
            if h.kind == StructureKind::Skin {
                entry_s = h.first_hit;
            }
            if !h.needle_allowed {
                if h.first_hit.is_some() {
                    blocked = true;
                }
                bone = bone.min(h.clearance);
            } else if h.first_hit.is_some() {
                crossed.push(h.name.clone());
            }
        }
        if blocked || bone < o.min_bone_clearance {
            *reasons.entry("crosses or grazes bone/heart").or_default() += 1;
            continue;
        }
        let Some(s_e) = entry_s else {
            *reasons.entry("no skin entry").or_default() += 1;
            continue;
        };
        let entry = start + d * s_e;
        let depth = reach - s_e;
        let j7 = model.joint(6);
        let q7_target = o.q7_start + o.standoff + depth;
        if q7_target > j7.upper {
            *reasons
                .entry("deeper than the insertion range")
                .or_default() += 1;
            continue;
        }
        // IK for the pre-insertion pose and the collision check of every millimetre
        // of the insertion: the imaging planner's reach check.
        let reach = imaging::reach::ReachOptions {
            standoff: o.standoff,
            q7_start: o.q7_start,
            margin: o.margin,
            attempts: 8,
            ..Default::default()
        };
        let found = imaging::reach::needle_configuration(scene, model, &entry, &d, depth, &reach)
            .ok()
            .map(|c| c.q_pre);
        let Some(q_pre) = found else {
            *reasons
                .entry("no collision-free configuration")
                .or_default() += 1;
            continue;
        };
        return Ok(BiopsyPlan {
            target: *target,
            entry,
            direction: d,
            depth,
            standoff: o.standoff,
            q_pre,
            q7_target,
            bone_clearance: bone,
            crossed,
            tilt: d.angle(&Vector3::y()),
        });
    }
    Err(format!(
        "no feasible needle path to the target among {tried} directions ({reasons:?})"
    ))
}

/// The imaging planner's plan as the demo's needle placement (scene frame).
pub fn biopsy_plan(
    p: &imaging::plan::Plan,
    placement: &imaging::patient::Placement,
    standoff: f64,
) -> BiopsyPlan {
    let v = |a: &[f64; 3]| Vector3::from(*a);
    let direction = placement.dir_to_scene(&v(&p.direction));
    let mut crossed = vec!["skin".to_string()];
    if p.lung_mm > 0.0 {
        crossed.push("lungs".into());
    }
    BiopsyPlan {
        target: placement.to_scene(&v(&p.target_lps_mm)),
        entry: placement.to_scene(&v(&p.entry_lps_mm)),
        direction,
        depth: p.depth_mm * 1e-3,
        standoff,
        q_pre: JointVector::from_column_slice(&p.q_pre),
        q7_target: p.q[6],
        bone_clearance: p.bone_clearance_mm * 1e-3,
        crossed,
        tilt: direction.angle(&Vector3::y()),
    }
}

/// Phases of the scripted operator.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Waiting for the board to arm.
    WaitArm,
    /// Joint-space pre-positioning near the plan.
    Preposition,
    /// Aligning frame 6 with the SpaceMouse.
    Align,
    /// Inserting with key steps.
    Insert,
    /// Holding at depth while the board settles.
    Dwell,
    /// Retracting with key steps.
    Retract,
    /// Finished.
    Done,
}

impl std::fmt::Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::WaitArm => "wait-arm",
            Self::Preposition => "preposition",
            Self::Align => "align",
            Self::Insert => "insert",
            Self::Dwell => "dwell",
            Self::Retract => "retract",
            Self::Done => "done",
        })
    }
}

/// What the operator measured.
#[derive(Clone, Debug, Default)]
pub struct PilotReport {
    /// Measured tip error at the target after the dwell (m).
    pub tip_error: Option<Real>,
    /// Commanded tip error at the target (m).
    pub commanded_error: Option<Real>,
    /// Depth reached below the skin (m).
    pub depth: Option<Real>,
    /// Session time of each phase start (s).
    pub phases: Vec<(Phase, Real)>,
}

/// The scripted operator of the demo (a closed-loop "radiologist").
pub struct Pilot {
    model: RobotModel,
    base: Pose,
    plan: BiopsyPlan,
    q_start: JointVector,
    goal6: Pose,
    /// The plan's pre-insertion tip pose (the needle line's goal).
    goal_tip: Pose,
    scale: [Real; 6],
    deadzone: Real,
    phase: Phase,
    phase_t: Real,
    pending: Vec<InputEvent>,
    /// The measurements.
    pub report: PilotReport,
    gamma_target: Real,
    cycle: u64,
    deadman: bool,
    /// The loop's task leaves the roll about the needle free (the QP's needle task): align
    /// the needle line (tip and axis), not the whole frame-6 pose.
    roll_free: bool,
}

impl Pilot {
    /// An operator for `plan`: starts from a configuration offset from the plan (so the
    /// alignment is real), with the guard's `scale` and `deadzone`.
    pub fn new(
        model: RobotModel,
        scene: &Scene,
        plan: BiopsyPlan,
        scale: [Real; 6],
        deadzone: Real,
    ) -> Result<Self, String> {
        let mut q_start = plan.q_pre;
        let offsets = [0.008, -0.006, 0.03, 0.04, -0.03, 0.04, 0.0];
        let mut ok = false;
        for f in [1.0, 0.6, 0.3, 0.1] {
            let q = model.clamp(&(plan.q_pre + JointVector::from_column_slice(&offsets) * f));
            if scene.check(&q, 0.004).is_ok() {
                q_start = q;
                ok = true;
                break;
            }
        }
        if !ok {
            return Err("no collision-free start configuration near the plan".into());
        }
        Ok(Self {
            goal6: fk_frame6(&model, &plan.q_pre),
            goal_tip: fk_tip(&model, &plan.q_pre),
            model,
            base: *scene.base_pose(),
            plan,
            q_start,
            scale,
            deadzone,
            phase: Phase::WaitArm,
            phase_t: 0.0,
            pending: Vec::new(),
            report: PilotReport::default(),
            gamma_target: 1.0,
            cycle: 0,
            deadman: false,
            roll_free: false,
        })
    }

    /// Aligns the needle line (the tip on the plan's, the needle along its axis) instead
    /// of the whole frame-6 pose, for a loop whose task leaves the roll about the needle
    /// free (`motion.solver = "qp"` with `motion.qp.task = "needle"`): the roll it does
    /// not control would never converge.
    pub fn roll_free(mut self, free: bool) -> Self {
        self.roll_free = free;
        self
    }

    /// The alignment's errors at `q`: position to judge, linear velocity to command at
    /// frame 6's origin (per unit gain) and rotation vector, all in the base frame.
    fn align_error(&self, q: &JointVector) -> (Vector3, Vector3, Vector3) {
        let f6 = fk_frame6(&self.model, q);
        if !self.roll_free {
            let ep = self.goal6.translation.vector - f6.translation.vector;
            let er = rotation_vector((self.goal6.rotation * f6.rotation.inverse()).matrix());
            return (ep, ep, er);
        }
        needle_line_error(&self.model, q, &self.goal_tip)
    }

    /// The plan.
    pub fn plan(&self) -> &BiopsyPlan {
        &self.plan
    }

    /// The start configuration of the alignment.
    pub fn q_start(&self) -> &JointVector {
        &self.q_start
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    fn enter(&mut self, p: Phase, t: Real) {
        self.phase = p;
        self.phase_t = t;
        self.report.phases.push((p, t));
    }

    /// Puck deflection that the guard turns into `v` (per axis, m/s or rad/s).
    fn deflect(&self, v: &[Real; 6], t: Real) -> [Real; 6] {
        let mut a = [0.0; 6];
        for i in 0..6 {
            if v[i].abs() < 1e-12 {
                continue;
            }
            let u = (self.deadzone + (1.0 - self.deadzone) * v[i].abs() / self.scale[i]).min(0.95);
            // A hand is never perfectly still: a tremor of 1e-3 of full scale.
            a[i] = v[i].signum() * u + 1e-3 * (t * 31.0 + i as Real).sin();
        }
        a
    }

    fn tip_scene(&self, q: &JointVector) -> Vector3 {
        (self.base * fk_tip(&self.model, q)).translation.vector
    }
}

/// The needle line's alignment errors at `q` toward the tip pose `goal` (base frame): the tip's
/// position error, the linear velocity at frame 6's origin of the twist that moves the
/// tip by that error while turning by the rotation (per unit gain), and the shortest
/// rotation taking the needle's axis onto the goal's (no roll about the needle).
pub fn needle_line_error(
    model: &RobotModel,
    q: &JointVector,
    goal: &Pose,
) -> (Vector3, Vector3, Vector3) {
    let f6 = fk_frame6(model, q);
    let tip = fk_tip(model, q);
    let a: Vector3 = tip.rotation.matrix().column(2).into_owned();
    let b: Vector3 = goal.rotation.matrix().column(2).into_owned();
    let n = a.cross(&b);
    let er = if n.norm() > 1e-15 {
        n.normalize() * n.norm().atan2(a.dot(&b))
    } else {
        Vector3::zeros()
    };
    let ep = goal.translation.vector - tip.translation.vector;
    let v6 = ep - er.cross(&(tip.translation.vector - f6.translation.vector));
    (ep, v6, er)
}

impl Driver for Pilot {
    fn poll(
        &mut self,
        view: &View,
        events: &mut Vec<InputEvent>,
    ) -> Result<InputReading, crate::input::InputError> {
        self.cycle += 1;
        let t = view.t;
        events.append(&mut self.pending);
        let mut axes = [0.0; 6];
        let key = |events: &mut Vec<InputEvent>, a: KeyAction| {
            events.push(InputEvent::KeyDown(a));
            events.push(InputEvent::KeyUp(a));
        };
        match self.phase {
            Phase::WaitArm => {
                if view.armed && view.q_meas.is_some() {
                    self.enter(Phase::Preposition, t);
                }
            }
            Phase::Preposition => {
                let done_cmd = (view.q_cmd - self.q_start).amax() < 1e-9;
                let settled = view.q_meas.is_some_and(|m| {
                    (self.tip_scene(&m) - self.tip_scene(&self.q_start)).norm() < 2e-4
                });
                if done_cmd && settled {
                    events.push(InputEvent::KeyDown(KeyAction::Deadman));
                    self.deadman = true;
                    self.enter(Phase::Align, t);
                }
            }
            Phase::Align => {
                // Gamma: full speed far away, fine near the goal (side buttons).
                let (ep, v6, er) = self.align_error(&view.q_cmd);
                self.gamma_target = if ep.norm() > 0.003 || er.norm() > 0.03 {
                    1.0
                } else {
                    0.3
                };
                if self.cycle.is_multiple_of(8) {
                    if view.gamma < self.gamma_target - 0.05 {
                        events.push(InputEvent::ButtonPress(1));
                        self.pending.push(InputEvent::ButtonRelease(1));
                    } else if view.gamma > self.gamma_target + 0.05 {
                        events.push(InputEvent::ButtonPress(0));
                        self.pending.push(InputEvent::ButtonRelease(0));
                    }
                }
                if ep.norm() < 2e-5 && er.norm() < 2e-4 {
                    self.enter(Phase::Insert, t);
                } else {
                    let k = 3.0 / view.gamma.max(0.1);
                    let v = [v6.x * k, v6.y * k, v6.z * k, er.x * k, er.y * k, er.z * k];
                    axes = self.deflect(&v, t);
                    events.push(InputEvent::Motion {
                        axes,
                        period_ms: Some(3),
                    });
                }
            }
            Phase::Insert => {
                if view.q_cmd[6] >= self.plan.q7_target - 5e-5 {
                    self.enter(Phase::Dwell, t);
                } else if self.cycle.is_multiple_of(4) {
                    key(events, KeyAction::Insert);
                }
            }
            Phase::Dwell => {
                if t - self.phase_t > 1.0 {
                    if let Some(m) = view.q_meas {
                        self.report.tip_error =
                            Some((self.tip_scene(&m) - self.plan.target).norm());
                    }
                    self.report.commanded_error =
                        Some((self.tip_scene(&view.q_cmd) - self.plan.target).norm());
                    self.report.depth = view.depth;
                    self.enter(Phase::Retract, t);
                }
            }
            Phase::Retract => {
                if view.q_cmd[6] <= self.plan.q_pre[6] + 5e-5 {
                    events.push(InputEvent::KeyUp(KeyAction::Deadman));
                    self.deadman = false;
                    self.enter(Phase::Done, t);
                } else if self.cycle.is_multiple_of(4) {
                    key(events, KeyAction::Retract);
                }
            }
            Phase::Done => {}
        }
        if matches!(self.phase, Phase::Align) && axes == [0.0; 6] && self.cycle.is_multiple_of(2) {
            events.push(InputEvent::Motion {
                axes,
                period_ms: Some(3),
            });
        }
        Ok(InputReading {
            axes,
            buttons: 0,
            t,
            connected: true,
        })
    }

    fn finished(&self, view: &View) -> bool {
        self.phase == Phase::Done && view.t - self.phase_t >= 0.3
    }

    fn name(&self) -> String {
        "scripted biopsy operator".into()
    }

    fn joint_goal(&mut self, _view: &View) -> Option<JointVector> {
        (self.phase == Phase::Preposition).then_some(self.q_start)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kinematics::{JacobianPoint, jacobian};

    /// The needle line's errors: zero at the goal; the rotation has no roll about the
    /// needle; the commanded frame-6 twist moves the tip by the position error; and a
    /// motion that only rolls about the needle (tip and axis kept) leaves no error.
    #[test]
    fn needle_line_error_ignores_the_roll_and_moves_the_tip() {
        let model = RobotModel::default();
        let goal = JointVector::from_column_slice(&[-0.11, -0.08, -0.08, -0.13, 0.74, 0.8, 0.0]);
        let goal_tip = fk_tip(&model, &goal);
        let (ep, v6, er) = needle_line_error(&model, &goal, &goal_tip);
        assert!(ep.norm() < 1e-15 && v6.norm() < 1e-15 && er.norm() < 1e-15);
        for k in 0..20 {
            let d = JointVector::from_fn(|i, _| 0.05 * ((k * 7 + i * 3) as Real).sin());
            let q = model.clamp(&(goal + d));
            let (ep, v6, er) = needle_line_error(&model, &q, &goal_tip);
            let tip = fk_tip(&model, &q);
            let f6 = fk_frame6(&model, &q);
            let a: Vector3 = tip.rotation.matrix().column(2).into_owned();
            assert!(er.dot(&a).abs() < 1e-12, "roll {}", er.dot(&a));
            let moved = v6 + er.cross(&(tip.translation.vector - f6.translation.vector));
            assert!((moved - ep).norm() < 1e-12);
        }
        // A small motion along the tip's roll direction (the Jacobian's null space of the
        // tip position and the axis) changes the error only to second order.
        let j = jacobian(&model, &goal, JacobianPoint::Tip);
        let a: Vector3 = fk_tip(&model, &goal)
            .rotation
            .matrix()
            .column(2)
            .into_owned();
        // Rows: tip velocity (3) and the angular velocity off the axis (3, rank 2).
        let p = nalgebra::Matrix3::identity() - a * a.transpose();
        let mut t = nalgebra::SMatrix::<Real, 6, 6>::zeros();
        for c in 0..6 {
            for r in 0..3 {
                t[(r, c)] = j[(r, c)];
            }
            let w = p * j.fixed_view::<3, 1>(3, c);
            for r in 0..3 {
                t[(3 + r, c)] = w[r];
            }
        }
        let svd = t.svd(false, true);
        let v_t = svd.v_t.expect("v_t");
        let (imin, _) =
            svd.singular_values
                .iter()
                .enumerate()
                .fold(
                    (0, Real::MAX),
                    |b, (i, &s)| if s < b.1 { (i, s) } else { b },
                );
        let null = v_t.row(imin).transpose();
        let mut q = goal;
        for i in 0..6 {
            q[i] += 1e-4 * null[i];
        }
        let (ep, _, er) = needle_line_error(&model, &q, &goal_tip);
        assert!(
            ep.norm() < 1e-7 && er.norm() < 1e-7,
            "ep {} er {}",
            ep.norm(),
            er.norm()
        );
    }
}
