//! Scripted sessions on the MIRD scene, the same inputs for the damped-least-squares step
//! and the QP step side by side: progress along the commanded motion, smallest clearance,
//! gate refusals and tracking error (docs/TELEOP.md, "DLS and QP side by side").

use collision::scene::Scene;
use kinematics::{JointVector, RobotModel, Vector3, fk_tip};
use proptest::prelude::*;
use std::sync::{Arc, OnceLock};
use teleop_core::command::CommandFrame;
use teleop_core::gate::SceneGate;
use teleop_core::qp::Solver;
use teleop_core::teleop::{CycleInput, Gate, Teleop, TeleopParams};
use teleop_host::app;
use teleop_host::config::Config;
use teleop_host::demo::{PlanOptions, RUL_TARGET, plan_biopsy};

fn scene() -> Arc<Scene> {
    static S: OnceLock<Arc<Scene>> = OnceLock::new();
    S.get_or_init(|| app::build_scene(&Config::default()).expect("scene"))
        .clone()
}

fn params(solver: Solver) -> TeleopParams {
    TeleopParams {
        solver,
        ..TeleopParams::default()
    }
}

/// One scripted session: its start, the command frame, the twist and the insertion
/// steps per cycle, held for `cycles` cycles.
struct Script {
    name: &'static str,
    q0: JointVector,
    frame: CommandFrame,
    pivot: Option<f64>,
    twist: [f64; 6],
    insert_steps: i32,
    cycles: usize,
}

/// What a session measured.
#[derive(Clone, Copy, Debug)]
struct Metrics {
    /// Motion along the commanded direction over the commanded amount (0..1).
    progress: f64,
    /// Smallest clearance of a commanded configuration (m).
    min_clearance: f64,
    /// Candidates the gate refused.
    refusals: u64,
    /// Largest deviation from the commanded line or axis (m, or rad for a rotation).
    tracking_error: f64,
}

/// Runs a script with one step. Translations (without rotation) are measured on the
/// needle tip, rotations on the needle axis, insertion on q7.
fn session(solver: Solver, s: &Script) -> Metrics {
    let (q0, twist, insert_steps, cycles) = (&s.q0, s.twist, s.insert_steps, s.cycles);
    let model = RobotModel::paper();
    let mut gate = SceneGate::new(scene(), 0.002);
    let p = TeleopParams {
        frame: s.frame,
        pivot_offset: s.pivot,
        ..params(solver)
    };
    let mut t = Teleop::new(model, p, *q0);
    let tip0 = fk_tip(&model, q0);
    let r = match s.frame {
        CommandFrame::Tool => tip0.rotation,
        _ => kinematics::Rotation3::identity(),
    };
    let v = r * Vector3::new(twist[0], twist[1], twist[2]);
    let w = r * Vector3::new(twist[3], twist[4], twist[5]);
    let p60 = tip0.translation.vector;
    let a0: Vector3 = tip0.rotation.matrix().column(2).into_owned();
    let dt = t_dt();
    let mut min_clearance = f64::INFINITY;
    let mut tracking_error: f64 = 0.0;
    for _ in 0..cycles {
        let o = t.cycle(
            &CycleInput {
                twist,
                gamma: 1.0,
                insert_steps,
                enabled: true,
            },
            &mut gate,
        );
        assert!(model.within_limits(&o.q));
        assert!(
            gate.scene().check(&o.q, 0.002).is_ok(),
            "{solver:?} commanded a colliding configuration in {}",
            s.name
        );
        min_clearance = min_clearance.min(gate.clearance(&o.q).distance);
        if w.norm() == 0.0 && v.norm() == 0.0 {
            // Insertion: off the needle's starting line.
            let d = fk_tip(&model, &o.q).translation.vector - p60;
            tracking_error = tracking_error.max((d - a0 * d.dot(&a0)).norm());
        } else if w.norm() == 0.0 {
            let d = fk_tip(&model, &o.q).translation.vector - p60;
            let dir = v.normalize();
            tracking_error = tracking_error.max((d - dir * d.dot(&dir)).norm());
        } else if w.norm() > 0.0 {
            let a: Vector3 = fk_tip(&model, &o.q)
                .rotation
                .matrix()
                .column(2)
                .into_owned();
            let k = w.normalize();
            // Off the plane the commanded rotation sweeps the axis through.
            let off = a.dot(&k) - a0.dot(&k);
            tracking_error = tracking_error.max(off.abs());
        }
    }
    let q = *t.q();
    let total = cycles as f64 * dt;
    let progress = if w.norm() > 0.0 {
        let a: Vector3 = fk_tip(&model, &q).rotation.matrix().column(2).into_owned();
        a.angle(&a0) / (w.norm() * total)
    } else if v.norm() > 0.0 {
        let d = fk_tip(&model, &q).translation.vector - p60;
        d.dot(&v.normalize()) / (v.norm() * total)
    } else {
        // Insertion: how far the tip advanced along the needle.
        let d = fk_tip(&model, &q).translation.vector - p60;
        d.dot(&a0) / (insert_steps as f64 * 1e-4 * cycles as f64)
    };
    Metrics {
        progress,
        min_clearance,
        refusals: t.gate_refusals(),
        tracking_error,
    }
}

fn t_dt() -> f64 {
    TeleopParams::default().dt
}

fn pre_insertion() -> JointVector {
    let plan = plan_biopsy(
        &scene(),
        &RobotModel::paper(),
        &Vector3::from(RUL_TARGET),
        &PlanOptions::default(),
    )
    .expect("plan");
    plan.q_pre
}

/// The pre-insertion pose moved 15 mm toward the feet: the needle line crosses a rib.
fn before_a_rib() -> JointVector {
    let model = RobotModel::paper();
    let mut gate = SceneGate::new(scene(), 0.002);
    let mut t = Teleop::new(model, params(Solver::Dls), pre_insertion());
    for _ in 0..600 {
        t.cycle(
            &CycleInput {
                twist: [0.0, 0.0, -0.01, 0.0, 0.0, 0.0],
                gamma: 1.0,
                insert_steps: 0,
                enabled: true,
            },
            &mut gate,
        );
    }
    *t.q()
}

const ALIGN: [f64; 6] = [0.0, 0.0, 0.0, 0.0, -0.2, 0.0];

/// The three sessions.
fn scripts() -> Vec<Script> {
    let pre = pre_insertion();
    vec![
        // The needle inserted (one 0.1 mm step per cycle) along a line through a rib.
        Script {
            name: "needle into a rib",
            q0: before_a_rib(),
            frame: CommandFrame::Base,
            pivot: None,
            twist: [0.0; 6],
            insert_steps: 1,
            cycles: 1000,
        },
        // Frame 6 pushed toward the bore wall at full speed (the needle driver meets it).
        Script {
            name: "arm into the bore wall",
            q0: JointVector::zeros(),
            frame: CommandFrame::Base,
            pivot: None,
            twist: [-0.01, 0.0, 0.0, 0.0, 0.0, 0.0],
            insert_steps: 0,
            cycles: 4000,
        },
        // A needle re-orientation about its tip (the pivot at the tip) near the skin,
        // which the roll about the needle (the redundancy) can make without bringing
        // the arm to the skin.
        Script {
            name: "alignment needing redundancy",
            q0: pre,
            frame: CommandFrame::Base,
            pivot: Some(0.0),
            twist: ALIGN,
            insert_steps: 0,
            cycles: 1200,
        },
    ]
}

#[test]
fn the_qp_is_no_worse_on_safety_and_better_on_progress_than_dls() {
    let mut dls_progress = 0.0;
    let mut qp_progress = 0.0;
    for s in scripts() {
        let d = session(Solver::Dls, &s);
        let q = session(Solver::Qp, &s);
        eprintln!(
            "{}: progress {:.3} / {:.3}, min clearance {:.2} / {:.2} mm, gate refusals {} / {}, tracking error {:.2e} / {:.2e} (dls / qp)",
            s.name,
            d.progress,
            q.progress,
            d.min_clearance * 1e3,
            q.min_clearance * 1e3,
            d.refusals,
            q.refusals,
            d.tracking_error,
            q.tracking_error
        );
        assert!(q.refusals <= d.refusals, "{}: {q:?} vs {d:?}", s.name);
        assert!(q.min_clearance >= 0.002, "{}: {q:?}", s.name);
        if s.twist == [0.0; 6] {
            // A pure insertion moves q7 alone: the tip stays on the needle's line even
            // where a damper slows it.
            assert!(q.tracking_error < 1e-9, "{}: {q:?}", s.name);
        }
        dls_progress += d.progress;
        qp_progress += q.progress;
    }
    assert!(
        qp_progress > dls_progress,
        "{qp_progress} vs {dls_progress}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 6, .. ProptestConfig::default() })]
    /// Random input streams near the bore, for both steps: no commanded configuration
    /// collides or leaves the joint limits.
    #[test]
    fn random_streams_never_command_a_collision_with_either_step(
        pushes in proptest::collection::vec((proptest::array::uniform6(-1.0f64..1.0), 20usize..200, -1i32..=1), 3..6),
        qp in proptest::bool::ANY,
    ) {
        let model = RobotModel::paper();
        let mut gate = SceneGate::new(scene(), 0.002);
        let solver = if qp { Solver::Qp } else { Solver::Dls };
        let p = TeleopParams { max_speed: 0.05, max_angular_speed: 0.5, ..params(solver) };
        let mut t = Teleop::new(model, p, JointVector::zeros());
        for (dir, cycles, ins) in pushes {
            let twist = [dir[0] * 0.05, dir[1] * 0.05, dir[2] * 0.05, dir[3] * 0.5, dir[4] * 0.5, dir[5] * 0.5];
            for _ in 0..cycles {
                let out = t.cycle(&CycleInput { twist, gamma: 1.0, insert_steps: ins * 5, enabled: true }, &mut gate);
                prop_assert!(model.within_limits(&out.q));
                prop_assert!(gate.scene().check(&out.q, 0.002).is_ok(), "{solver:?} commanded a colliding configuration: {out:?}");
            }
        }
    }
}
