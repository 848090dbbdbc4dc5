//! Pushes into obstacles with a free direction beside them: the bore wall, the table, the
//! patient's skin near the entry (MIRD scene) and a rib (a scene built from a synthetic CT,
//! segmented as a scan is). Each push is diagonal, into the obstacle and along it. The
//! default step (the QP) must keep moving along the free direction after first contact
//! and never come closer than the gate's margin; the DLS step is run beside it for the
//! comparison (it scales the whole twist, so it stops).

use collision::scene::{NearPairs, Obstacle, Other, Scene, SceneConfig};
use imaging::patient::{CtPatientConfig, patient_from_volume};
use imaging::synth::{SynthCt, mird_ct};
use kinematics::{JointVector, RobotModel, Vector3, fk_tip};
use std::sync::{Arc, OnceLock};
use teleop_core::gate::SceneGate;
use teleop_core::qp::Solver;
use teleop_core::teleop::{Constraint, CycleInput, Gate, Teleop, TeleopParams};
use teleop_host::app;
use teleop_host::config::Config;
use teleop_host::demo::{PlanOptions, RUL_TARGET, plan_biopsy};

/// The gate's margin (m), as the host's default configuration.
const MARGIN: f64 = 0.002;

fn mird() -> Arc<Scene> {
    static S: OnceLock<Arc<Scene>> = OnceLock::new();
    S.get_or_init(|| app::build_scene(&Config::default()).expect("scene"))
        .clone()
}

/// The scene of a synthetic chest CT (5 mm voxels), segmented and placed nominally.
fn ct_scene() -> Arc<Scene> {
    static S: OnceLock<Arc<Scene>> = OnceLock::new();
    S.get_or_init(|| {
        let (volume, _) = mird_ct(&SynthCt {
            spacing_mm: [5.0, 5.0, 5.0],
            z_range_mm: [450.0, 650.0],
            supersample: 1,
            ..SynthCt::default()
        });
        let cfg = Config::default();
        let mut sc: SceneConfig = cfg.scene.scene.clone();
        sc.robot.model = cfg.robot;
        let patient = patient_from_volume(volume, &CtPatientConfig::default(), &sc)
            .expect("the synthetic CT segments");
        Arc::new(Scene::from_structures(&sc, patient.structures).expect("scene"))
    })
    .clone()
}

/// One push: the start, the obstacle, the command's direction into it and along it (base
/// frame, unit), the speed, the length and the slide it must reach.
struct Push {
    name: &'static str,
    scene: Arc<Scene>,
    q0: JointVector,
    into: Vector3,
    along: Vector3,
    speed: f64,
    cycles: usize,
    /// Slide along the obstacle asked for after first contact (m).
    min_slide: f64,
}

/// What a push measured.
#[derive(Debug)]
struct Outcome {
    /// Cycle of first contact (the first whose motion a damper or the gate bound).
    contact: Option<usize>,
    /// Tip travel along the free direction after first contact (m).
    slide: f64,
    /// Smallest clearance of a commanded configuration (m).
    min_clearance: f64,
    /// Cycles the gate refused.
    refusals: u64,
}

fn run(solver: Solver, p: &Push) -> Outcome {
    let model = RobotModel::paper();
    let mut gate = SceneGate::new(p.scene.clone(), MARGIN);
    let params = TeleopParams {
        solver,
        ..TeleopParams::default()
    };
    let mut t = Teleop::new(model, params, p.q0);
    let v = (p.into + p.along).normalize() * p.speed;
    let mut contact = None;
    let mut at_contact = Vector3::zeros();
    let mut min_clearance = f64::INFINITY;
    for k in 0..p.cycles {
        let o = t.cycle(
            &CycleInput {
                twist: [v.x, v.y, v.z, 0.0, 0.0, 0.0],
                gamma: 1.0,
                insert_steps: 0,
                enabled: true,
            },
            &mut gate,
        );
        assert!(
            model.within_limits(&o.q),
            "{}: {solver:?} left the limits",
            p.name
        );
        let c = gate.clearance(&o.q);
        assert!(
            !c.collides,
            "{}: {solver:?} commanded a collision at cycle {k}",
            p.name
        );
        min_clearance = min_clearance.min(c.distance);
        if contact.is_none() && matches!(o.constraint, Constraint::Obstacle(_)) {
            contact = Some(k);
            at_contact = fk_tip(&model, &o.q).translation.vector;
        }
    }
    let slide = contact.map_or(0.0, |_| {
        (fk_tip(&model, t.q()).translation.vector - at_contact).dot(&p.along)
    });
    Outcome {
        contact,
        slide,
        min_clearance,
        refusals: t.gate_refusals(),
    }
}

/// The nearest pair of `q` whose other (an obstacle) `which` names: the direction from
/// the part to it and a free direction beside it (`hint` made orthogonal), both in the
/// base frame.
fn toward(
    scene: &Scene,
    q: &JointVector,
    which: &dyn Fn(&str) -> bool,
    hint: Vector3,
) -> (Vector3, Vector3) {
    let mut near = NearPairs::default();
    scene.near_pairs(q, 0.5, &mut near);
    let pd = near
        .as_slice()
        .iter()
        .filter(|p| matches!(p.other, Other::Obstacle(_)) && which(scene.name_of(p.other)))
        .min_by(|a, b| a.distance.total_cmp(&b.distance))
        .expect("the obstacle is within 0.5 m");
    let inv = scene.base_pose().inverse();
    let n = inv.rotation * (Vector3::from(pd.on_other) - Vector3::from(pd.on_part)).normalize();
    let along = (hint - n * hint.dot(&n)).normalize();
    (n, along)
}

fn pre_insertion() -> JointVector {
    plan_biopsy(
        &mird(),
        &RobotModel::paper(),
        &Vector3::from(RUL_TARGET),
        &PlanOptions::default(),
    )
    .expect("plan")
    .q_pre
}

/// A pose with a part within 30 mm of the table (and 5 mm clear of everything), with
/// the direction into the table there and one along it (`hint` made orthogonal), base
/// frame. The direction is the table's distance gradient at the robot frame origin
/// nearest to it.
fn near_the_table(scene: &Scene, hint: Vector3) -> (JointVector, Vector3, Vector3) {
    // Found by sampling the joint ranges (83 of 100 000 samples are such poses): the arm
    // reaches down beside the patient.
    let q = JointVector::from_column_slice(&[
        0.0092, -0.1043, -2.7218, 0.8520, -0.0637, -0.4519, 0.0443,
    ]);
    assert!(scene.check(&q, 0.005).is_ok());
    assert!(
        scene
            .collisions(&q, 0.03)
            .iter()
            .any(|c| c.other == Other::Obstacle(Obstacle::Table))
    );
    let model = RobotModel::paper();
    let p = kinematics::fk_all(&model, &q)
        .iter()
        .map(|f| scene.base_pose() * f.translation.vector)
        .min_by(|a, b| scene.table_sdf(a).total_cmp(&scene.table_sdf(b)))
        .expect("eight frames");
    let h = 1e-4;
    let g = Vector3::from_fn(|i, _| {
        let mut e = Vector3::zeros();
        e[i] = h;
        (scene.table_sdf(&(p + e)) - scene.table_sdf(&(p - e))) / (2.0 * h)
    });
    let n = scene.base_pose().inverse().rotation * (-g.normalize());
    (q, n, (hint - n * hint.dot(&n)).normalize())
}

fn pushes() -> Vec<Push> {
    let mird = mird();
    let ct = ct_scene();
    // The bore axis (scene z) in the base frame.
    let bore_axis = mird.base_pose().inverse().rotation * Vector3::z();
    let zero = JointVector::zeros();
    let (into_bore, along_bore) = toward(&mird, &zero, &|n| n == "bore", bore_axis);
    let (q_table, into_table, along_table) = near_the_table(&mird, bore_axis);
    // The needle turned sideways (q5, q6 at their limits) beside the entry, the needle
    // retracted: the endoscope and the links meet the skin before the tip does (found by
    // sampling around the pre-insertion pose).
    let q_skin =
        JointVector::from_column_slice(&[-0.0908, -0.1017, -0.2008, -0.6178, 0.872, 0.872, 0.0]);
    let (into_skin, along_skin) = toward(&ct, &q_skin, &|n| n == "skin", bore_axis);
    let pre = pre_insertion();
    let (into_rib, along_rib) = toward(&mird, &pre, &|n| n == "ribs", bore_axis);
    vec![
        Push {
            name: "bore wall",
            scene: mird.clone(),
            q0: zero,
            into: into_bore,
            along: along_bore,
            speed: 0.01,
            cycles: 6000,
            min_slide: 0.03,
        },
        Push {
            name: "table",
            scene: mird.clone(),
            q0: q_table,
            into: into_table,
            along: along_table,
            speed: 0.01,
            cycles: 6000,
            min_slide: 0.03,
        },
        Push {
            name: "skin beside the entry (CT scene)",
            scene: ct,
            q0: q_skin,
            into: into_skin,
            along: along_skin,
            speed: 0.005,
            cycles: 4000,
            min_slide: 0.015,
        },
        Push {
            name: "needle into a rib",
            scene: mird,
            q0: pre,
            into: into_rib,
            along: along_rib,
            speed: 0.005,
            cycles: 4000,
            min_slide: 0.008,
        },
    ]
}

#[test]
fn pushes_into_obstacles_slide_along_them_and_keep_the_margin() {
    let dt = TeleopParams::default().dt;
    for p in pushes() {
        let qp = run(Solver::default(), &p);
        let dls = run(Solver::Dls, &p);
        eprintln!("{}: qp {qp:?}; dls {dls:?}", p.name);
        let contact = qp
            .contact
            .unwrap_or_else(|| panic!("{}: no contact", p.name));
        // The free part of the command, over the cycles after first contact.
        let free = p.speed / 2f64.sqrt() * dt * (p.cycles - contact) as f64;
        assert!(
            qp.slide >= p.min_slide && qp.slide >= 0.3 * free,
            "{}: slid {:.1} mm of {:.1} mm",
            p.name,
            qp.slide * 1e3,
            free * 1e3
        );
        assert!(qp.slide > dls.slide, "{}: {qp:?} vs {dls:?}", p.name);
        // The dampers hold the safety distance (2.5 mm): the gate's margin is never
        // reached and never needed.
        assert!(qp.min_clearance >= MARGIN, "{}: {qp:?}", p.name);
        assert_eq!(qp.refusals, 0, "{}: {qp:?}", p.name);
    }
}
