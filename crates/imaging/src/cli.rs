//! `ctbot plan`: a needle plan from a CT (the binary edge: errors are anyhow here).
//!
//! ```text
//! ctbot plan --ct scan/ --target -85,-30,570 --json plans.json --report out/
//! ctbot plan --ct ct.nrrd --target-label nodule.nii.gz --registration fiducials.json
//! ctbot plan --ct ct.nrrd --target -85,-30,570 --organ-at-risk vessels.nii.gz:2
//! ctbot plan --ct scan/ --target-label seg.dcm:Nodule --organ-at-risk rt.dcm:Aorta --mrk plan.mrk.json
//! ```
//!
//! Structures are `FILE[:NAME]` ([`crate::labels`]): a label map and its label number, a
//! DICOM SEG and a segment label, an RTSTRUCT and an ROI name, a Slicer `.seg.nrrd` and a
//! segment name; every segment when NAME is omitted.
//!
//! The registration file is JSON: `{"robot_m": [[x, y, z], ...], "image_lps_mm": [[x,
//! y, z], ...]}` (needle-tip positions from FK in the robot base frame, and the same
//! fiducials in the image).

use crate::labels::{StructureSpec, target_point};
use crate::patient::{CtPatientConfig, OrganAtRisk, PatientPosition, patient_from_volume};
use crate::plan::{PlanImage, PlanOptions, plan};
use crate::register::register_fiducials;
use anyhow::{Context, bail};
use clap::Parser;
use collision::scene::{Scene, SceneConfig};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Vector3;
use std::path::PathBuf;
use std::time::Duration;

/// Flags of `ctbot plan`.
#[derive(Parser, Debug)]
#[command(
    name = "ctbot plan",
    about = "Plan needle paths to a target in a CT scan"
)]
pub struct Args {
    /// The CT: a DICOM folder, an .nrrd/.nhdr or a .nii/.nii.gz file.
    #[arg(long)]
    pub ct: PathBuf,
    /// The target in LPS mm: X,Y,Z.
    #[arg(long, value_parser = parse_point, conflicts_with = "target_label", required_unless_present = "target_label", allow_hyphen_values = true)]
    pub target: Option<[f64; 3]>,
    /// The target as a structure, `FILE[:NAME]` (a label map and label number, a DICOM SEG
    /// or RTSTRUCT and segment/ROI name, a Slicer .seg.nrrd and segment name): its
    /// centroid by physical extent.
    #[arg(long, value_name = "FILE[:NAME]")]
    pub target_label: Option<StructureSpec>,
    /// The label number of the target in a label map given as --target-label FILE.
    #[arg(long)]
    pub label: Option<u32>,
    /// An organ at risk the needle's tube must not meet, `FILE[:NAME]` as for
    /// --target-label (every segment when NAME is omitted; repeatable).
    #[arg(long = "organ-at-risk", value_name = "FILE[:NAME]", value_parser = parse_organ)]
    pub organs_at_risk: Vec<OrganAtRisk>,
    /// How the patient lies: supine, prone, left-decubitus (left side down) or
    /// right-decubitus.
    #[arg(long, default_value = "supine")]
    pub position: PatientPosition,
    /// No automatic thoracic structures (airways, mediastinum, vessels, fissures, ...).
    #[arg(long)]
    pub no_anatomy: bool,
    /// Write the best plan as a 3D Slicer markups line (.mrk.json).
    #[arg(long, value_name = "FILE")]
    pub mrk: Option<PathBuf>,
    /// DICOM SeriesInstanceUID (default: the series with the most slices).
    #[arg(long)]
    pub series: Option<String>,
    /// Paired fiducials for the robot-to-CT registration (JSON); without it the scan is
    /// at the nominal placement.
    #[arg(long)]
    pub registration: Option<PathBuf>,
    /// Scene configuration (TOML, the collision crate's SceneConfig); the patient is the CT.
    #[arg(long)]
    pub scene: Option<PathBuf>,
    /// Number of plans.
    #[arg(short, long, default_value_t = 5)]
    pub k: usize,
    /// Write the plans as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write PNG slices and a PLY scene of the best plan into this folder.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// Parses `X,Y,Z` (three finite numbers).
pub fn parse_point(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}")))
        .collect::<Result<_, _>>()?;
    if v.len() != 3 || !v.iter().all(|x| x.is_finite()) {
        return Err(format!("{s:?}: expected three numbers X,Y,Z"));
    }
    Ok([v[0], v[1], v[2]])
}

/// Parses `FILE` or `FILE:NAME` into an organ at risk.
fn parse_organ(s: &str) -> Result<OrganAtRisk, String> {
    let spec: StructureSpec = s.parse()?;
    if spec.segment.as_deref() == Some("0") {
        return Err(format!("{s:?}: label 0 is the background"));
    }
    Ok(OrganAtRisk {
        path: spec.path,
        segment: spec.segment,
        label: None,
        name: None,
        clearance_mm: None,
    })
}

#[derive(serde::Deserialize)]
struct Fiducials {
    robot_m: Vec<[f64; 3]>,
    image_lps_mm: Vec<[f64; 3]>,
}

fn spinner(quiet: bool, msg: &'static str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new_spinner().with_message(msg);
    pb.enable_steady_tick(Duration::from_millis(100));
    pb
}

/// The steps of `ctbot plan` after reading: the CT patient of `volume` (segmentation,
/// meshes, placement), its scene (`scene_cfg` with the CT patient) and the plans to
/// `target` (LPS mm).
pub fn plan_volume(
    volume: crate::Volume,
    cfg: &CtPatientConfig,
    scene_cfg: &SceneConfig,
    o: &PlanOptions,
    target: &Vector3<f64>,
) -> anyhow::Result<(crate::CtPatient, Scene, crate::PlanResult)> {
    let patient = patient_from_volume(volume, cfg, scene_cfg)?;
    let scene = Scene::from_structures(scene_cfg, patient.structures.clone())?;
    let model = kinematics::RobotModel::new(scene_cfg.robot.model)
        .map_err(|e| anyhow::anyhow!("robot model: {e:?}"))?;
    let g = &scene_cfg.robot;
    let od_m = if g.needle_outer_diameter > 0.0 {
        g.needle_outer_diameter
    } else {
        collision::robot::gauge_outer_diameter(g.needle_gauge)
    };
    let o = PlanOptions {
        needle_radius_mm: od_m * 1e3 / 2.0,
        ..*o
    };
    let result = plan(&PlanImage::of(&patient), &scene, &model, target, &o)?;
    Ok((patient, scene, result))
}

/// Runs `ctbot plan`.
pub fn run(a: &Args) -> anyhow::Result<()> {
    // The output folders first: a missing one is found before minutes of work, and the
    // error names it.
    let json_dir = a.json.as_deref().and_then(std::path::Path::parent);
    let mrk_dir = a.mrk.as_deref().and_then(std::path::Path::parent);
    for (flag, dir) in [
        ("--json", json_dir),
        ("--mrk", mrk_dir),
        ("--report", a.report.as_deref()),
    ] {
        if let Some(d) = dir.filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(d)
                .with_context(|| format!("{flag}: cannot create the folder {}", d.display()))?;
        }
    }
    let bar = if a.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(0).with_style(
            ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        )
    };
    bar.set_message("reading the CT");
    let (volume, frame) = crate::io::load_ct_frame(&a.ct, a.series.as_deref(), &bar)?;
    bar.finish_and_clear();
    let target = match (&a.target, &a.target_label) {
        (Some(t), _) => Vector3::from(*t),
        (None, Some(spec)) => {
            let mut spec = spec.clone();
            if spec.segment.is_none() {
                spec.segment = a.label.map(|l| l.to_string());
            }
            let t = target_point(&spec, &volume.grid, frame.as_deref())?;
            for n in &t.notes {
                println!("target {spec}: {n}");
            }
            t.centroid
        }
        (None, None) => bail!("give --target X,Y,Z or --target-label FILE[:NAME]"),
    };
    let mut scene_cfg = match &a.scene {
        Some(p) => toml::from_str::<SceneConfig>(
            &std::fs::read_to_string(p).with_context(|| p.display().to_string())?,
        )
        .with_context(|| p.display().to_string())?,
        None => SceneConfig::default(),
    };
    scene_cfg.patient = collision::scene::PatientConfig::None;
    let registration = match &a.registration {
        Some(p) => {
            let f: Fiducials = serde_json::from_str(
                &std::fs::read_to_string(p).with_context(|| p.display().to_string())?,
            )
            .with_context(|| p.display().to_string())?;
            let points = |v: &[[f64; 3]]| v.iter().map(|p| Vector3::from(*p)).collect::<Vec<_>>();
            let r = register_fiducials(&points(&f.robot_m), &points(&f.image_lps_mm))
                .with_context(|| p.display().to_string())?;
            println!(
                "registration: FRE {:.2} mm, leave-one-out TRE {}",
                r.fre_mm,
                r.tre_loo_mm
                    .map(|t| format!("{t:.2} mm"))
                    .unwrap_or("n/a (3 points)".into()),
            );
            Some(r)
        }
        None => None,
    };
    let sp = spinner(a.quiet, "segmenting, meshing and planning");
    let mut cfg = CtPatientConfig {
        target_lps_mm: Some([target.x, target.y, target.z]),
        registration,
        organs_at_risk: a.organs_at_risk.clone(),
        frame_of_reference: frame,
        position: a.position,
        ..CtPatientConfig::default()
    };
    cfg.anatomy.enabled = !a.no_anatomy;
    let o = PlanOptions {
        k: a.k,
        ..PlanOptions::default()
    };
    let (patient, scene, result) = plan_volume(volume, &cfg, &scene_cfg, &o, &target)?;
    sp.finish_and_clear();
    println!("{}", patient.segmentation.fov.summary());
    if !patient.anatomy.structures.is_empty() {
        println!("structures found in the CT: {}", patient.anatomy.summary());
    }
    for n in &patient.notes {
        println!("note: {n}");
    }
    if result.nominal {
        println!(
            "NOMINAL placement (no registration): supine, centred in the bore, target at scene z = {} m",
            crate::patient::NOMINAL_TARGET_Z_M
        );
    }
    println!(
        "{} plan(s) of {} directions; feasible cone {:.1} deg about {:?} ({} directions); rejected: {}",
        result.plans.len(),
        result.candidates,
        result.cone.half_angle_deg,
        result.cone.axis.map(|v| (v * 1000.0).round() / 1000.0),
        result.cone.directions,
        result.rejected
    );
    print!("{}", crate::report::plan_table(&result));
    if let Some(op) = &result.other_position {
        println!(
            "a better path needs the patient {}: entry {:?} mm, depth {:.1} mm, image cost {:.1} (best here {:.1})",
            op.position,
            op.entry_lps_mm.map(|v| (v * 10.0).round() / 10.0),
            op.depth_mm,
            op.cost,
            result.plans[0].cost
        );
    }
    if let Some(m) = &a.mrk {
        std::fs::write(
            m,
            serde_json::to_string_pretty(&crate::report::markups_line(&result.plans[0]))?,
        )
        .with_context(|| format!("writing the markups line to {}", m.display()))?;
        println!("wrote {}", m.display());
    }
    if let Some(j) = &a.json {
        std::fs::write(j, serde_json::to_string_pretty(&result)?)
            .with_context(|| format!("writing the plans to {}", j.display()))?;
    }
    if let Some(d) = &a.report {
        let files = crate::report::write_report(&patient, &scene, &result.plans[0], d)
            .map_err(anyhow::Error::msg)?;
        for f in files {
            println!("wrote {}", f.display());
        }
    }
    Ok(())
}
