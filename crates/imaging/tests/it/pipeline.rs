//! Segmentation, the CT scene and the planner on the synthetic MIRD CT, checked against
//! the phantom's analytic geometry.

use crate::common::{ct, synth_options};
use collision::phantom::{inside_lung, inside_trunk};
use collision::scene::{Scene, SceneConfig};
use imaging::patient::{CtPatient, CtPatientConfig, patient_from_volume};
use imaging::plan::{PlanError, PlanImage, PlanOptions, plan};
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
        &PlanImage::of(&w.patient),
        &w.scene,
        &w.model,
        &Vector3::from(TARGET),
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
            &PlanImage::of(&w.patient),
            &w.scene,
            &w.model,
            &Vector3::from(t),
            &PlanOptions::default(),
        )
    };
    // In front of the spine, 13 cm below the anterior skin: beyond the needle's travel.
    match run([0.0, 25.0, 450.0]) {
        Err(PlanError::NoFeasiblePath {
            rejected,
            candidates,
            ..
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

/// An organ-at-risk label map across the best path: the planner goes around it and
/// counts the paths it ruled out; in the scene it is a structure the needle may not
/// enter, so the gate refuses the old plan's configuration.
#[test]
fn organs_at_risk_are_avoided_by_the_planner_and_refused_by_the_gate() {
    use imaging::patient::{OrganAtRisk, SurfaceOptions, ct_structures, organ_masks};
    use imaging::risk::StructureRules;
    let rules = StructureRules::default();
    let w = world();
    let run = |seg: &imaging::Segmentation, scene: &Scene| {
        plan(
            &PlanImage {
                seg,
                ..PlanImage::of(&w.patient)
            },
            scene,
            &w.model,
            &Vector3::from(TARGET),
            &PlanOptions {
                k: 1,
                ..PlanOptions::default()
            },
        )
        .expect("plans")
    };
    let before = run(&w.patient.segmentation, &w.scene);
    let p0 = &before.plans[0];
    let (entry, target) = (Vector3::from(p0.entry_lps_mm), Vector3::from(TARGET));
    // A 16 mm sphere (label 3) half-way along the path, on a 2 mm label grid (the
    // scene's meshes are at least 5 cm across).
    let centre = (entry + target) / 2.0;
    let radius = 16.0;
    let n = 19;
    let step = 2.0;
    let o = centre - Vector3::repeat(step * (n - 1) as f64 / 2.0);
    let grid = imaging::Grid::axis_aligned([n; 3], [step; 3], [o.x, o.y, o.z]);
    let (label_grid, grid_len) = (grid.clone(), grid.len());
    let data = (0..grid.len())
        .map(|idx| {
            let [i, j, k] = grid.ijk(idx);
            let p = grid.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
            if (p - centre).norm() <= radius {
                3.0
            } else {
                0.0
            }
        })
        .collect();
    let dir = crate::common::temp_dir("oar");
    let path = dir.join("vessel.nrrd");
    imaging::io::nrrd::write_nrrd(&imaging::Volume { grid, data }, &path, true).expect("label map");
    let organs = [OrganAtRisk {
        path: path.clone(),
        label: Some(3),
        segment: None,
        name: Some("vessel".into()),
        clearance_mm: None,
    }];
    let mut seg = w.patient.segmentation.clone();
    seg.organs_at_risk = organ_masks(&organs, &w.patient.volume.grid, None, &rules)
        .expect("organ mask")
        .0;
    let (structures, _) =
        ct_structures(&seg, &w.patient.placement, &SurfaceOptions::default()).expect("structures");
    let scene = Scene::from_structures(&SceneConfig::default(), structures).expect("scene");
    let after = run(&seg, &scene);
    assert!(after.rejected.organ_at_risk > 0, "{}", after.rejected);
    let p1 = &after.plans[0];
    let (e1, d1) = (Vector3::from(p1.entry_lps_mm), Vector3::from(p1.direction));
    let s = (centre - e1).dot(&d1).clamp(0.0, p1.depth_mm);
    let miss = (e1 + d1 * s - centre).norm();
    assert!(
        miss > radius,
        "the new path passes {miss} mm from the organ's centre"
    );
    // The gate: the needle may not enter the organ's structure.
    let pl = &w.patient.placement;
    let d0 = pl.dir_to_scene(&Vector3::from(p0.direction));
    let start = pl.to_scene(&entry) - d0 * 0.01;
    let hits = scene.path_hits(&start, &d0, p0.depth_mm * 1e-3 + 0.01);
    let vessel = hits
        .iter()
        .find(|h| h.name == "vessel")
        .expect("organ in the scene");
    assert!(!vessel.needle_allowed && vessel.first_hit.is_some());
    let q0 = kinematics::JointVector::from_column_slice(&p0.q);
    assert!(w.scene.check(&q0, 0.0).is_ok(), "the old plan was free");
    assert!(
        scene.check(&q0, 0.0).is_err(),
        "the old plan now crosses the organ"
    );
    // A label that is not in the map is an error naming the file.
    let e = organ_masks(
        &[OrganAtRisk {
            label: Some(4),
            ..organs[0].clone()
        }],
        &w.patient.volume.grid,
        None,
        &rules,
    )
    .expect_err("no label 4");
    assert!(
        e.to_string().contains("vessel.nrrd")
            && e.to_string().contains("\"4\"")
            && e.to_string().contains("the file has: 3"),
        "{e}"
    );
    // An organ smaller than the scene's meshes can be (one 2 mm voxel on the old
    // path) is the planner's only: not in the scene, but avoided by the needle's tube.
    let small: Vec<f32> = (0..grid_len)
        .map(|idx| if idx == grid_len / 2 { 3.0 } else { 0.0 })
        .collect();
    let dot = label_grid.to_lps(&Vector3::from(
        label_grid.ijk(grid_len / 2).map(|v| v as f64),
    ));
    let small_path = dir.join("dot.nrrd");
    imaging::io::nrrd::write_nrrd(
        &imaging::Volume {
            grid: label_grid,
            data: small,
        },
        &small_path,
        false,
    )
    .expect("small label map");
    let (small_organs, _) = organ_masks(
        &[OrganAtRisk {
            path: small_path,
            label: Some(3),
            segment: None,
            name: Some("dot".into()),
            clearance_mm: None,
        }],
        &w.patient.volume.grid,
        None,
        &rules,
    )
    .expect("a small organ loads");
    let mut seg = w.patient.segmentation.clone();
    seg.organs_at_risk = small_organs;
    let (structures, _) =
        ct_structures(&seg, &w.patient.placement, &SurfaceOptions::default()).expect("structures");
    assert!(structures.iter().all(|s| s.name != "dot"));
    let around = run(&seg, &w.scene);
    let tube = around.needle_radius_mm + rules.organ_at_risk_mm;
    for p in &around.plans {
        let (e, d) = (Vector3::from(p.entry_lps_mm), Vector3::from(p.direction));
        let s = (dot - e).dot(&d).clamp(0.0, p.depth_mm);
        let miss = (e + d * s - dot).norm();
        // The tube keeps from the CT voxels the 2 mm organ touches (2.5 mm grid), whose
        // centres are within half a CT voxel diagonal of the organ's.
        let half_diag = 0.5 * 2.5 * 3f64.sqrt();
        assert!(
            miss >= tube - half_diag,
            "{miss} mm from the 2 mm organ, tube {tube} mm"
        );
        // Listed when within 12 mm of the path.
        assert!(
            p.clearances_mm.get("dot").is_none_or(|&d| d >= tube - 1e-6),
            "{:?}",
            p.clearances_mm
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
