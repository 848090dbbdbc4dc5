//! A CT scan as the session's patient: the scene from `[scene.patient] kind = "ct"`,
//! its placement (the `[registration]` or the nominal placement) as recorded on
//! `/ct/registration`, the demo to the imaging planner's best plan, and the
//! registration from a CSV of paired fiducials (`ctbot register`).

use crate::app::{AppError, DemoOutcome, DemoRun, fly, settings};
use crate::config::{Config, RegistrationSection};
use crate::demo::BiopsyPlan;
use crate::recording::{CtRegistration, FoxPose, Time};
use crate::slicer::Planner;
use crate::slicer::planner::{CtPlanning, ct_plan_options};
use collision::scene::Scene;
use imaging::patient::{CtPatient, Placement, scene_patient_from_ct};
use imaging::plan::{Plan, PlanResult, plan};
use imaging::register::{RegisterOptions, Registration, register_points};
use imaging::segment::label_mask;
use indicatif::ProgressBar;
use kinematics::{JointVector, Pose, Vector3};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The scene built from a scan.
pub struct CtScene {
    /// The collision scene with the CT patient.
    pub scene: Arc<Scene>,
    /// The scan, its segmentation, placement and structures.
    pub patient: Arc<CtPatient>,
    /// The placement as recorded on `/ct/registration` (timestamp 0).
    pub registration: CtRegistration,
    /// HU below which a voxel is padding (`[scene.patient.segment]`).
    pub padding_below_hu: f32,
}

impl CtScene {
    /// The imaging planner on this scan ([`ct_plan_options`]), as Slicer's TARGETING
    /// uses it.
    pub fn planner(&self) -> Planner {
        Planner::ct(
            self.scene.clone(),
            CtPlanning {
                patient: self.patient.clone(),
                padding_below_hu: self.padding_below_hu,
                options: ct_plan_options(),
            },
        )
    }
}

fn ct_error(path: &Path, e: impl std::fmt::Display) -> AppError {
    AppError::Ct {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Loads, segments and places the scan of `[scene.patient] kind = "ct"` (by the
/// `[registration]` when there is one, else nominally) and builds the scene. Errors
/// name the scan or label map.
pub fn build(cfg: &Config, progress: &ProgressBar) -> Result<CtScene, AppError> {
    let ct = cfg.scene.ct.as_ref().ok_or_else(|| AppError::Ct {
        path: String::new(),
        message: "the configuration's patient is not a scan ([scene.patient] kind = \"ct\")".into(),
    })?;
    let mut sc = cfg.scene.scene.clone();
    sc.robot.model = cfg.robot;
    let pcfg = ct.patient_config(cfg.registration.as_ref());
    let patient = scene_patient_from_ct(&pcfg, &sc, progress).map_err(|e| ct_error(&ct.path, e))?;
    let scene = Arc::new(Scene::from_structures(&sc, patient.structures.clone())?);
    let registration = registration_message(
        &ct.path,
        &patient.placement,
        scene.base_pose(),
        cfg.registration.as_ref(),
    );
    Ok(CtScene {
        scene,
        patient: Arc::new(patient),
        registration,
        padding_below_hu: ct.segment.padding_below_hu,
    })
}

fn pose(rotation: &[[f64; 3]; 3], translation: &[f64; 3]) -> Pose {
    let r = nalgebra::Matrix3::from_fn(|i, j| rotation[i][j]);
    Pose::from_parts(
        nalgebra::Translation3::from(Vector3::from(*translation)),
        nalgebra::Rotation3::from_matrix_unchecked(r),
    )
}

/// The `/ct/registration` message of a placement in a scene whose robot base is at
/// `base` (scene <- base).
pub fn registration_message(
    scan: &Path,
    placement: &Placement,
    base: &Pose,
    registration: Option<&RegistrationSection>,
) -> CtRegistration {
    let scene_from_lps = pose(&placement.rotation, &placement.translation);
    CtRegistration {
        timestamp: Time::default(),
        scan: scan.display().to_string(),
        nominal: placement.nominal,
        scene_from_lps: FoxPose::from_pose(&scene_from_lps),
        base_from_lps: FoxPose::from_pose(&(base.inverse() * scene_from_lps)),
        fre_mm: registration.map(|r| r.fre_mm),
        tre_loo_mm: registration.and_then(|r| r.tre_loo_mm),
        points: registration.map(|r| r.points).unwrap_or(0),
    }
}

/// The target of a CT demo.
#[derive(Clone, Debug, PartialEq)]
pub enum CtTarget {
    /// A point (LPS mm).
    Point([f64; 3]),
    /// The centroid of a label in a label map.
    Label {
        /// The label map (.nrrd/.nhdr or .nii/.nii.gz).
        path: PathBuf,
        /// The label id.
        label: u32,
    },
}

impl CtTarget {
    /// The target point (LPS mm).
    pub fn point(&self) -> Result<[f64; 3], AppError> {
        match self {
            CtTarget::Point(p) => Ok(*p),
            CtTarget::Label { path, label } => {
                let labels = imaging::load_labels(path).map_err(|e| ct_error(path, e))?;
                let c = label_mask(&labels, *label, &labels.grid)
                    .centroid()
                    .ok_or_else(|| ct_error(path, format!("no voxel with label {label}")))?;
                Ok([c.x, c.y, c.z])
            }
        }
    }
}

/// The imaging planner's plan as the demo's needle placement (scene frame).
pub fn biopsy_plan(p: &Plan, placement: &Placement, standoff: f64) -> BiopsyPlan {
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

/// What the CT demo planned and did.
#[derive(Debug)]
pub struct CtDemoOutcome {
    /// The session.
    pub demo: DemoOutcome,
    /// The plans of the imaging planner (the session took the first, the best).
    pub plans: PlanResult,
    /// The placement as recorded.
    pub registration: CtRegistration,
}

/// `ctbot demo --ct`: the scan of `[scene.patient] kind = "ct"` as the scene, the
/// imaging planner's best plan to `target` (default the scan's `target_lps_mm`), then
/// the scripted session to it ([`fly`]). `progress` shows the set-up and is cleared
/// before the session.
pub fn run_demo(
    cfg: &Config,
    target: Option<&CtTarget>,
    run: DemoRun,
    progress: &ProgressBar,
) -> Result<CtDemoOutcome, AppError> {
    let mut cfg = cfg.clone();
    let ct = cfg.scene.ct.as_mut().ok_or_else(|| AppError::Ct {
        path: String::new(),
        message: "no scan: give --ct PATH or [scene.patient] kind = \"ct\"".into(),
    })?;
    if let Some(t) = target {
        ct.target_lps_mm = Some(t.point()?);
    }
    let target = ct.target_lps_mm.ok_or_else(|| AppError::Ct {
        path: ct.path.display().to_string(),
        message: "no target: give --target X,Y,Z or --target-label FILE".into(),
    })?;
    let settings = settings(&cfg)?;
    let built = build(&cfg, progress)?;
    progress.set_message("planning");
    let o = ct_plan_options();
    let p = &built.patient;
    let plans = plan(
        &p.volume,
        &p.segmentation,
        &p.placement,
        &built.scene,
        &settings.model,
        &Vector3::from(target),
        built.padding_below_hu,
        &o,
    )
    .map_err(|e| AppError::Plan(e.to_string()))?;
    progress.finish_and_clear();
    let best = plans
        .plans
        .first()
        .ok_or_else(|| AppError::Plan("the planner returned no plan".into()))?;
    let plan = biopsy_plan(best, &p.placement, o.reach.standoff);
    let registration = built.registration.clone();
    let demo = fly(
        &settings,
        built.planner(),
        plan,
        DemoRun {
            ct_registration: Some(registration.clone()),
            ..run
        },
    )?;
    Ok(CtDemoOutcome {
        demo,
        plans,
        registration,
    })
}

/// Reads paired fiducials from CSV: one pair a line, `robot_x, robot_y, robot_z`
/// (needle tip from FK, robot base frame, m) then `image_x, image_y, image_z` (LPS mm);
/// blank lines, `#` comments and a header line without numbers are skipped.
pub fn read_pairs(path: &Path) -> Result<(Vec<Vector3>, Vec<Vector3>), AppError> {
    let text = std::fs::read_to_string(path).map_err(|e| ct_error(path, e))?;
    let (mut robot, mut image) = (Vec::new(), Vec::new());
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let values: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
        let v = match values {
            Ok(v) => v,
            Err(_) if robot.is_empty() && n == 0 => continue,
            Err(e) => return Err(ct_error(path, format!("line {}: {e}", n + 1))),
        };
        if v.len() != 6 {
            return Err(ct_error(
                path,
                format!(
                    "line {}: expected 6 numbers (robot x,y,z m, image x,y,z LPS mm), got {}",
                    n + 1,
                    v.len()
                ),
            ));
        }
        robot.push(Vector3::new(v[0], v[1], v[2]));
        image.push(Vector3::new(v[3], v[4], v[5]));
    }
    Ok((robot, image))
}

/// `ctbot register`: the rigid registration of the pairs in a CSV file ([`read_pairs`]);
/// refused when a fiducial is an outlier.
pub fn register_csv(path: &Path) -> Result<(Registration, RegistrationSection), AppError> {
    let (robot, image) = read_pairs(path)?;
    let r = register_points(&robot, &image, &RegisterOptions::default())
        .map_err(|e| ct_error(path, e))?;
    if !r.outliers.is_empty() {
        return Err(ct_error(
            path,
            format!(
                "fiducials {:?} (0-based, in file order) look wrong (leave-one-out errors {:?} mm): re-pick or re-touch them",
                r.outliers,
                r.loo_errors_mm
                    .iter()
                    .map(|e| (e * 100.0).round() / 100.0)
                    .collect::<Vec<_>>()
            ),
        ));
    }
    let section = RegistrationSection::from_registration(&r);
    Ok((r, section))
}

/// The CT flags of `ctbot demo`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct CtDemoArgs {
    /// A CT scan as the patient (DICOM folder, .nrrd/.nhdr or .nii/.nii.gz): sets
    /// `[scene.patient] kind = "ct"` with this path; the demo goes to the best plan of the
    /// imaging planner.
    #[arg(long)]
    pub ct: Option<PathBuf>,
    /// The target in LPS mm: X,Y,Z.
    #[arg(long, value_parser = imaging::cli::parse_point, conflicts_with = "target_label", allow_hyphen_values = true)]
    pub target: Option<[f64; 3]>,
    /// A label map (.nrrd/.nii); the target is the centroid of label --label.
    #[arg(long)]
    pub target_label: Option<PathBuf>,
    /// The label id of the target in --target-label.
    #[arg(long, default_value_t = 1)]
    pub label: u32,
}

impl CtDemoArgs {
    /// Whether the demo runs on a scan (the flag or the configuration).
    pub fn is_ct(&self, cfg: &Config) -> bool {
        self.ct.is_some() || cfg.scene.ct.is_some()
    }

    /// The configuration with the scan of `--ct` as the patient, and the target.
    pub fn apply(&self, cfg: &Config) -> (Config, Option<CtTarget>) {
        let mut cfg = cfg.clone();
        if let Some(p) = &self.ct {
            let mut ct = cfg.scene.ct.take().unwrap_or_default();
            ct.path = p.clone();
            cfg.scene.scene.patient = collision::scene::PatientConfig::None;
            cfg.scene.ct = Some(ct);
        }
        let target = match (&self.target, &self.target_label) {
            (Some(t), _) => Some(CtTarget::Point(*t)),
            (None, Some(f)) => Some(CtTarget::Label {
                path: f.clone(),
                label: self.label,
            }),
            (None, None) => None,
        };
        (cfg, target)
    }
}

impl CtDemoOutcome {
    /// The plan and placement lines `ctbot demo --ct` prints.
    pub fn summary(&self) -> Vec<String> {
        let r = &self.plans;
        let p = &r.plans[0];
        let one = |v: &[f64; 3]| v.map(|x| (x * 10.0).round() / 10.0);
        let mut out = vec![format!("  scan              {}", self.registration.scan)];
        if self.registration.nominal {
            out.push(format!(
                "  placement         NOMINAL (no [registration]): supine, centred in the bore, target at scene z = {} m; not a position for the real robot",
                imaging::patient::NOMINAL_TARGET_Z_M
            ));
        } else {
            out.push(format!(
                "  placement         registered: FRE {:.2} mm, leave-one-out TRE {}, {} fiducials",
                self.registration.fre_mm.unwrap_or(f64::NAN),
                self.registration
                    .tre_loo_mm
                    .map(|t| format!("{t:.2} mm"))
                    .unwrap_or("n/a".into()),
                self.registration.points
            ));
        }
        out.push(format!(
            "  plan taken        #0 of {} (the best: lowest cost {:.1}); {} directions tried, feasible cone {:.1} deg ({} directions)",
            r.plans.len(),
            p.cost,
            r.candidates,
            r.cone.half_angle_deg,
            r.cone.directions
        ));
        out.push(format!(
            "  target            {:?} mm LPS",
            one(&p.target_lps_mm)
        ));
        out.push(format!(
            "  skin entry        {:?} mm LPS",
            one(&p.entry_lps_mm)
        ));
        out.push(format!(
            "  depth             {:.1} mm, lung crossed {:.1} mm, pleural crossings {}",
            p.depth_mm, p.lung_mm, p.pleural_crossings
        ));
        out.push(format!(
            "  clearances        bone {:.1} mm, robot {:.1} mm; tilt {:.1} deg, incidence {:.1} deg",
            p.bone_clearance_mm, p.robot_clearance_mm, p.tilt_deg, p.incidence_deg
        ));
        out.push(format!("  rejected          {}", r.rejected));
        out
    }
}
