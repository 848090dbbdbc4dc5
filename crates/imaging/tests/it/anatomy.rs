//! The automatic thoracic structures against the thorax phantom's ground truth, and the
//! planner's use of them: a path to a target beside the fissure and the vessels keeps
//! the needle's tube out of every hard structure, which the same planner without the
//! structures does not.

use imaging::anatomy::{Anatomy, AnatomyOptions, names, thoracic_structures};
use imaging::patient::{CtPatientConfig, patient_from_volume};
use imaging::plan::{PlanImage, PlanOptions, plan};
use imaging::segment::{SegmentOptions, Segmentation, segment};
use imaging::synth::{SynthCt, mird_ct};
use imaging::thorax_phantom::{Thorax, branch_found};
use imaging::volume::{Mask, Volume};
use nalgebra::Vector3;
use std::sync::{Arc, OnceLock};

/// The thorax phantom at 1.25 mm (400 mm wide, z 440..665 mm: the lungs and the
/// trachea above the carina).
fn thorax() -> &'static (SynthCt, Volume, Segmentation, Anatomy) {
    static T: OnceLock<(SynthCt, Volume, Segmentation, Anatomy)> = OnceLock::new();
    T.get_or_init(|| {
        let o = SynthCt {
            spacing_mm: [1.25, 1.25, 1.25],
            half_width_mm: 200.0,
            z_range_mm: [440.0, 665.0],
            thorax: Some(Arc::new(Thorax::new(7, SynthCt::default().nodule))),
            ..SynthCt::default()
        };
        let (ct, _) = mird_ct(&o);
        let seg = segment(&ct, &SegmentOptions::default()).expect("segment");
        let a = thoracic_structures(&ct, &seg, &AnatomyOptions::default());
        (o, ct, seg, a)
    })
}

fn mask<'a>(a: &'a Anatomy, name: &str) -> &'a Mask {
    a.get(name).expect(name)
}

#[test]
fn vesselness_finds_the_phantoms_vessels_by_diameter() {
    let (o, _, _, a) = thorax();
    let t = o.thorax.as_ref().expect("thorax");
    let (large, small) = (mask(a, names::VESSELS_LARGE), mask(a, names::VESSELS_SMALL));
    let mut any = large.clone();
    for (d, s) in any.data.iter_mut().zip(&small.data) {
        *d |= *s;
    }
    // Branches inside the scan, more than 3 mm from the pleura (where the filter looks).
    let inside = |b: &&imaging::thorax_phantom::Branch| {
        [b.a, b.b].iter().all(|p| p.z > 445.0 && p.z < 660.0) && b.diameter_mm < 10.0
    };
    for (lo, hi, want) in [(3.0, 100.0, 0.9), (1.5, 3.0, 0.7)] {
        let v: Vec<_> = t
            .vessels
            .iter()
            .filter(inside)
            .filter(|b| b.diameter_mm >= lo && b.diameter_mm < hi)
            .collect();
        assert!(v.len() >= 20, "{} branches of {lo}-{hi} mm", v.len());
        let found = v.iter().filter(|b| branch_found(b, &any) >= 0.7).count();
        let rate = found as f64 / v.len() as f64;
        assert!(rate >= want, "{lo}-{hi} mm: {found}/{} found", v.len());
        // The diameter estimate puts most of them in their class.
        let class = if lo >= 3.0 { large } else { small };
        let right = v.iter().filter(|b| branch_found(b, class) >= 0.5).count();
        assert!(
            right as f64 >= 0.75 * found as f64,
            "{lo}-{hi} mm: {right} of {found} in their class"
        );
    }
}

#[test]
fn airways_fissure_bulla_mediastinum_and_chest_wall_are_where_the_phantom_has_them() {
    let (o, _, seg, a) = thorax();
    let t = o.thorax.as_ref().expect("thorax");
    let at = |name: &str, p: [f64; 3]| mask(a, name).contains(&Vector3::from(p));
    // The trachea and both main bronchi, not the lungs.
    assert!(at(names::AIRWAYS, [0.0, 5.0, 650.0]), "trachea");
    assert!(
        at(names::AIRWAYS, [0.0, 5.0, 620.0]),
        "trachea above the carina"
    );
    // Its volume is the phantom's airways' in the scan (no leak into the lungs).
    let airways = mask(a, names::AIRWAYS);
    let g = &airways.grid;
    let truth = (0..g.len())
        .filter(|&i| {
            let [x, y, z] = g.ijk(i);
            let p = g.to_lps(&Vector3::new(x as f64, y as f64, z as f64));
            t.airways
                .iter()
                .any(|b| b.distance(&p) <= b.diameter_mm / 2.0)
        })
        .count();
    let found = airways.count();
    assert!(
        (found as f64 - truth as f64).abs() < 0.3 * truth as f64,
        "airways {found} voxels, the phantom's {truth}"
    );
    // The fissure: most of what is found lies on the phantom's plane.
    let (c, n) = t.fissure.expect("fissure");
    let f = mask(a, names::FISSURES);
    assert!(f.volume_mm3() > 1000.0, "fissure {} mm^3", f.volume_mm3());
    let on_plane = (0..f.data.len())
        .filter(|&i| f.data[i] == 1)
        .filter(|&i| {
            let [x, y, z] = f.grid.ijk(i);
            let p = f.grid.to_lps(&Vector3::new(x as f64, y as f64, z as f64));
            (p - c).dot(&n).abs() < 2.5
        })
        .count();
    assert!(
        on_plane as f64 >= 0.8 * f.count() as f64,
        "{on_plane} of {} fissure voxels on the plane",
        f.count()
    );
    // The bulla is a bulla, and the emphysema around it.
    let (bc, _) = t.bulla.expect("bulla");
    assert!(mask(a, names::BULLAE).contains(&bc));
    // The mediastinum holds the heart and the tissue between the lungs, not lung.
    assert!(at(names::MEDIASTINUM, [0.0, -30.0, 503.0]), "heart");
    assert!(
        at(names::MEDIASTINUM, [-20.0, 22.0, 600.0]),
        "posterior mediastinum"
    );
    assert!(!at(names::MEDIASTINUM, [-85.0, 0.0, 560.0]), "lung");
    // The parasternal corridor in the anterior chest wall, both sides, between two ribs
    // (the phantom has no sternum: the corridor runs 15-35 mm from the midline), not
    // further out.
    assert!(at(names::ITA_CORRIDOR, [-25.0, -92.0, 570.0]));
    assert!(at(names::ITA_CORRIDOR, [25.0, -92.0, 570.0]));
    assert!(!at(names::ITA_CORRIDOR, [-80.0, -92.0, 570.0]));
    // The intercostal bundle just below rib 8 (549..563 mm), not above it.
    assert!(at(names::INTERCOSTAL, [-60.0, -88.5, 546.5]), "below rib 8");
    assert!(
        !at(names::INTERCOSTAL, [-60.0, -88.5, 566.0]),
        "above rib 8"
    );
    // The scapulae are bone behind the rib cage.
    let scap = mask(a, names::SCAPULAE);
    assert!(scap.count() > 0 && scap.data.iter().zip(&seg.bone.data).all(|(s, b)| *s <= *b));
}

#[test]
fn the_plan_keeps_its_tube_out_of_every_hard_structure() {
    let (_, ct, _, a) = thorax();
    let scene_cfg = collision::scene::SceneConfig {
        patient: collision::scene::PatientConfig::None,
        ..Default::default()
    };
    // A target in the right lung 5 mm from the fissure, among the vessel tree.
    let target = Vector3::new(-95.0, -45.0, 600.0);
    let cfg = CtPatientConfig {
        target_lps_mm: Some([target.x, target.y, target.z]),
        ..CtPatientConfig::default()
    };
    let patient = patient_from_volume(ct.clone(), &cfg, &scene_cfg).expect("patient");
    let scene = collision::scene::Scene::from_structures(&scene_cfg, patient.structures.clone())
        .expect("scene");
    let model = kinematics::RobotModel::new(scene_cfg.robot.model).expect("model");
    let o = PlanOptions::default();
    let r = plan(&PlanImage::of(&patient), &scene, &model, &target, &o).expect("plans");
    let half_voxel = 1.25 / 2.0;
    for p in &r.plans {
        let (e, t) = (
            Vector3::from(p.entry_lps_mm),
            Vector3::from(p.target_lps_mm),
        );
        // Away from the lesion, where the automatic structures are checked.
        let d = (t - e).normalize();
        let stop = t - d * 8.0;
        for s in patient.segmentation.organs_at_risk.iter() {
            if s.rule != imaging::risk::Rule::Hard {
                continue;
            }
            let dist = s.mask.distance_to_segment(&e, &stop);
            let need = o.needle_radius_mm + s.clearance_mm + half_voxel;
            // The field is trilinear between voxel centres: a few tenths of a mm.
            assert!(dist >= need - 0.5, "{}: {dist} mm, tube {need} mm", s.name);
        }
        assert!(!p.crosses_fissure);
        assert!(mask(a, names::FISSURES).distance_to_segment(&e, &stop) >= o.needle_radius_mm);
    }
}
