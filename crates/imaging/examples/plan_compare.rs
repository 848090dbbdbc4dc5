//! Plans on the thorax phantom with and without the automatic structures: where the
//! best path of each goes, and how close the one planned without them comes to each
//! structure (docs/BENCHMARKS.md, "The planner's anatomy").
//!
//! ```text
//! cargo run --release -p imaging --example plan_compare -- [SPACING]
//! ```

use imaging::patient::{CtPatientConfig, PatientPosition, patient_from_volume};
use imaging::plan::{Plan, PlanImage, PlanOptions, plan};
use imaging::synth::{SynthCt, mird_ct};
use imaging::thorax_phantom::Thorax;
use nalgebra::Vector3;
use std::sync::Arc;
use std::time::Instant;

fn main() {
    let sp: f64 = std::env::args()
        .nth(1)
        .map(|a| a.parse().expect("spacing"))
        .unwrap_or(1.25);
    let o = SynthCt {
        spacing_mm: [sp; 3],
        half_width_mm: 200.0,
        z_range_mm: [440.0, 665.0],
        thorax: Some(Arc::new(Thorax::new(7, SynthCt::default().nodule))),
        ..SynthCt::default()
    };
    let (ct, _) = mird_ct(&o);
    let scene_cfg = collision::scene::SceneConfig {
        patient: collision::scene::PatientConfig::None,
        ..Default::default()
    };
    let model = kinematics::RobotModel::new(scene_cfg.robot.model).expect("model");
    for target in [
        Vector3::new(-85.0, -30.0, 570.0),
        Vector3::new(-95.0, -45.0, 600.0),
        Vector3::new(-60.0, -20.0, 590.0),
        Vector3::new(80.0, -40.0, 560.0),
    ] {
        let mut best: Vec<(bool, PatientPosition, Option<Plan>, f64, String)> = Vec::new();
        let mut with = None;
        for (anatomy, position) in [
            (false, PatientPosition::Supine),
            (true, PatientPosition::Supine),
            (true, PatientPosition::Prone),
        ] {
            let mut cfg = CtPatientConfig {
                target_lps_mm: Some([target.x, target.y, target.z]),
                position,
                ..CtPatientConfig::default()
            };
            cfg.anatomy.enabled = anatomy;
            let t0 = Instant::now();
            let patient = patient_from_volume(ct.clone(), &cfg, &scene_cfg).expect("patient");
            let scene =
                collision::scene::Scene::from_structures(&scene_cfg, patient.structures.clone())
                    .expect("scene");
            let r = plan(
                &PlanImage::of(&patient),
                &scene,
                &model,
                &target,
                &PlanOptions::default(),
            );
            let secs = t0.elapsed().as_secs_f64();
            let (p, why) = match r {
                Ok(r) => (Some(r.plans[0].clone()), format!("{}", r.rejected)),
                Err(e) => (None, e.to_string()),
            };
            if anatomy && position == PatientPosition::Supine {
                with = Some(patient);
            }
            best.push((anatomy, position, p, secs, why));
        }
        let patient = with.expect("patient with anatomy");
        println!("target {:?}", target.as_slice());
        for (anatomy, position, p, secs, why) in &best {
            let label = match (anatomy, position) {
                (false, _) => "without structures, supine",
                (true, PatientPosition::Supine) => "with structures, supine   ",
                _ => "with structures, prone    ",
            };
            let Some(p) = p else {
                println!("  {label}: no plan ({secs:.1} s): {why}");
                continue;
            };
            let (e, t) = (
                Vector3::from(p.entry_lps_mm),
                Vector3::from(p.target_lps_mm),
            );
            let stop = t - (t - e).normalize() * 8.0;
            let near: Vec<String> = patient
                .segmentation
                .organs_at_risk
                .iter()
                .map(|s| format!("{} {:.1}", s.name, s.mask.distance_to_segment(&e, &stop)))
                .collect();
            println!(
                "  {label}: entry {:?}, depth {:.1} mm, lung {:.1} mm, PTX {:.2}, bleed {:.2}, cost {:.1} ({secs:.1} s)\n    centre line to each structure (mm, up to 8 mm before the target): {}",
                p.entry_lps_mm.map(|v| v.round()),
                p.depth_mm,
                p.lung_mm,
                p.risk.pneumothorax,
                p.risk.haemorrhage,
                p.cost,
                near.join(", ")
            );
        }
    }
}
