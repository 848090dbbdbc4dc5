//! Segmentation, the CT scene and the planner on the synthetic MIRD CT, checked against
//! the phantom's analytic geometry.

use crate::common::{ct, synth_options};
use collision::phantom::{inside_lung, inside_trunk};
use collision::scene::{Scene, SceneConfig};
use imaging::patient::{CtPatient, CtPatientConfig, patient_from_volume};
use imaging::plan::{PlanError, PlanOptions, plan};
use imaging::segment::SegmentOptions;
use imaging::synth::inside_bone_mm;
use kinematics::RobotModel;
use nalgebra::Vector3;
use std::sync::OnceLock;

const TARGET: [f64; 3] = [-85.0, -30.0, 570.0];

struct World {
    patient: CtPatient,
    scene: Scene,
    model: RobotModel,
}

fn world() -> &'static World {
    static W: OnceLock<World> = OnceLock::new();
    W.get_or_init(|| {
        let cfg = SceneConfig::default();
        let v = ct().0.clone();
        let patient = patient_from_volume(
            v,
            &CtPatientConfig {
                target_lps_mm: Some(TARGET),
                ..CtPatientConfig::default()
            },
            &cfg,
        )
        .expect("CT patient");
        let scene = Scene::from_structures(&cfg, patient.structures.clone()).expect("scene");
        let model = RobotModel::new(cfg.robot.model).expect("model");
        World {
            patient,
            scene,
            model,
        }
    })
}

#[test]
fn segmentation_matches_the_phantom() {
    let w = world();
    let s = &w.patient.segmentation;
    let g = &s.body.grid;
    let o = synth_options();
    // Analytic volumes inside the image and the field of view, voxel by voxel.
    let (mut trunk, mut lung) = (0usize, 0usize);
    let (mut body_agree, mut lung_agree, mut n) = (0usize, 0usize, 0usize);
    for idx in 0..g.len() {
        let [i, j, k] = g.ijk(idx);
        let p = g.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
        if p.x.hypot(p.y) > o.fov_diameter_mm / 2.0 {
            continue;
        }
        n += 1;
        let m = p * 1e-3;
        let t = inside_trunk(&m);
        let l = inside_lung(&m, true) || inside_lung(&m, false);
        trunk += t as usize;
        lung += l as usize;
        body_agree += (t == (s.body.data[idx] == 1)) as usize;
        lung_agree += (l == (s.lungs.data[idx] == 1)) as usize;
    }
    let body_err = (s.body.count() as f64 - trunk as f64).abs() / trunk as f64;
    let lung_err = (s.lungs.count() as f64 - lung as f64).abs() / lung as f64;
    assert!(body_err < 0.02, "body volume off by {body_err}");
    assert!(lung_err < 0.05, "lung volume off by {lung_err}");
    assert!(
        n - body_agree < trunk / 20,
        "{} voxels disagree",
        n - body_agree
    );
    assert!(
        n - lung_agree < lung / 10,
        "{} voxels disagree",
        n - lung_agree
    );
    // The couch is not body; ribs, spine and scapulae are bone.
    assert!(!s.body.contains(&Vector3::new(0.0, 135.0, 450.0)));
    assert!(!s.body.contains(&Vector3::new(-210.0, 130.0, 450.0)));
    for p in [[0.0, 55.0, 400.0], [0.0, -95.0, 612.0], [0.0, 95.0, 500.0]] {
        let p = Vector3::from(p);
        assert!(inside_bone_mm(&p), "{p:?} analytic");
        assert!(s.bone.contains(&p), "{p:?} segmented");
    }
    // The 38 cm field of view cuts the 40 cm trunk; the scan cuts it at both ends.
    assert!(s.fov.cut_laterally(), "{}", s.fov.summary());
    assert!(s.fov.cut_at_first_slice && s.fov.cut_at_last_slice);
    assert!(s.fov.visible_skin_voxels > 10 * s.fov.cut_skin_voxels / 10);
    assert!(!s.visible_skin.contains(&Vector3::new(-190.0, 0.0, 500.0)));
    assert!(w.patient.placement.nominal);
}

#[test]
fn ct_structures_are_closed_and_in_the_scene_frame() {
    let w = world();
    let names: Vec<&str> = w
        .patient
        .structures
        .iter()
        .map(|s| s.name.as_str())
        .collect();
    assert_eq!(names, ["skin", "lungs"]);
    let skin = &w.patient.structures[0].mesh;
    // Closed and outward: positive volume near the analytic trunk volume in the image.
    let vol = skin.signed_volume();
    let g = &w.patient.segmentation.body.grid;
    let expected = w.patient.segmentation.body.volume_mm3() * 1e-9;
    assert!(
        (vol - expected).abs() / expected < 0.05,
        "{vol} vs {expected} m^3 ({:?})",
        g.dims
    );
    // The target maps to the nominal level; the back lies on the table.
    let p = &w.patient.placement;
    let ts = p.to_scene(&Vector3::from(TARGET));
    assert!((ts.z - imaging::patient::NOMINAL_TARGET_Z_M).abs() < 1e-12);
    let (lo, hi) = skin.bbox();
    assert!(
        (hi.y - SceneConfig::default().table.y_top).abs() < 0.004,
        "{lo:?} {hi:?}"
    );
    assert!(w.scene.contains(0, &ts), "target inside the skin");
}

fn assert_path_misses_bone(entry: &[f64; 3], target: &[f64; 3]) {
    let (e, t) = (Vector3::from(*entry), Vector3::from(*target));
    let n = ((t - e).norm() / 0.2).ceil() as usize;
    for i in 0..=n {
        let p = e + (t - e) * (i as f64 / n as f64);
        assert!(
            !inside_bone_mm(&p),
            "path {entry:?} -> {target:?} crosses bone at {p:?}"
        );
    }
}

#[test]
fn planned_paths_pass_between_the_ribs_and_are_reachable() {
    let w = world();
    let o = PlanOptions::default();
    let r = plan(
        &w.patient.volume,
        &w.patient.segmentation,
        &w.patient.placement,
        &w.scene,
        &w.model,
        &Vector3::from(TARGET),
        SegmentOptions::default().padding_below_hu,
        &o,
    )
    .expect("plans");
    assert!(r.nominal && !r.plans.is_empty() && r.plans.len() <= o.k);
    assert!(r.cone.directions >= r.plans.len());
    let travel = imaging::reach::max_depth(&w.model, &o.reach) * 1e3;
    for p in &r.plans {
        assert!(p.nominal);
        assert_path_misses_bone(&p.entry_lps_mm, &p.target_lps_mm);
        let e = Vector3::from(p.entry_lps_mm);
        let t = Vector3::from(p.target_lps_mm);
        let d = Vector3::from(p.direction);
        assert!((d.norm() - 1.0).abs() < 1e-9);
        assert!(((t - e).normalize() - d).norm() < 1e-6);
        assert!(p.depth_mm <= travel && (p.depth_mm - (t - e).norm()).abs() < 1e-6);
        assert!(p.bone_clearance_mm >= o.min_bone_clearance_mm);
        // The entry lies on the phantom's skin (within the planning step).
        let inside = inside_trunk(&((e + d * 2.0) * 1e-3));
        let outside = !inside_trunk(&((e - d * 2.0) * 1e-3));
        assert!(inside && outside, "entry {e:?} not on the skin");
        // The configuration puts the tip on the target in the scene.
        let q = kinematics::JointVector::from_column_slice(&p.q);
        let tip = (w.scene.base_pose() * kinematics::fk_tip(&w.model, &q))
            .translation
            .vector;
        let ts = w.patient.placement.to_scene(&t);
        assert!((tip - ts).norm() < 1e-4, "tip {tip:?} vs target {ts:?}");
        assert!(w.scene.check(&q, o.reach.margin).is_ok());
        assert!(p.robot_clearance_mm >= o.reach.margin * 1e3);
    }
    // Sorted by cost.
    assert!(r.plans.windows(2).all(|w| w[0].cost <= w[1].cost));
}

#[test]
fn infeasible_targets_say_why() {
    let w = world();
    let run = |t: [f64; 3]| {
        plan(
            &w.patient.volume,
            &w.patient.segmentation,
            &w.patient.placement,
            &w.scene,
            &w.model,
            &Vector3::from(t),
            SegmentOptions::default().padding_below_hu,
            &PlanOptions::default(),
        )
    };
    // In front of the spine, 13 cm below the anterior skin: beyond the needle's travel.
    match run([0.0, 25.0, 450.0]) {
        Err(PlanError::NoFeasiblePath {
            rejected,
            candidates,
        }) => {
            assert!(rejected.too_deep > 0, "{rejected}");
            assert_eq!(
                rejected.angle
                    + rejected.too_deep
                    + rejected.entry_not_visible
                    + rejected.bone_in_the_way
                    + rejected.bone_too_close
                    + rejected.out_of_reach
                    + rejected.robot_collides
                    + rejected.not_checked,
                candidates
            );
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        run([0.0, 55.0, 400.0]),
        Err(PlanError::TargetInBone(_))
    ));
    assert!(matches!(
        run([0.0, -150.0, 400.0]),
        Err(PlanError::TargetOutsideBody(_))
    ));
    assert!(matches!(
        run([0.0, 0.0, 100.0]),
        Err(PlanError::TargetOutsideImage(_))
    ));
}
