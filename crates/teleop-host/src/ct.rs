//! A CT scan as the session's patient: the scene from `[scene.patient] kind = "ct"`,
//! its placement (the `[registration]` or the nominal placement) as recorded on
//! `/ct/registration`, the target, and the registration from a CSV of paired fiducials
//! (`ctbot register`). The demo on a scan is `ct_demo`.

use crate::config::{Config, RegistrationSection};
use crate::error::AppError;
use crate::recording::{CtRegistration, FoxPose, Time};
use crate::slicer::Planner;
use crate::slicer::planner::{CtPlanning, ct_plan_options};
use collision::scene::Scene;
use imaging::patient::{CtPatient, Placement, scene_patient_from_ct};
use imaging::register::{Registration, register_fiducials};
use indicatif::ProgressBar;
use kinematics::{Pose, Vector3};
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
}

impl CtScene {
    /// The imaging planner on this scan ([`ct_plan_options`]), as Slicer's TARGETING
    /// uses it.
    pub fn planner(&self) -> Planner {
        Planner::ct(
            self.scene.clone(),
            CtPlanning {
                patient: self.patient.clone(),
                options: ct_plan_options(),
            },
        )
    }
}

pub(crate) fn ct_error(path: &Path, e: impl std::fmt::Display) -> AppError {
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
                let spec = imaging::labels::StructureSpec {
                    path: path.clone(),
                    segment: Some(label.to_string()),
                };
                let c = imaging::labels::target_point(&spec, &labels.grid, None)
                    .map_err(|e| ct_error(path, e))?
                    .centroid;
                Ok([c.x, c.y, c.z])
            }
        }
    }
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
    let r = register_fiducials(&robot, &image).map_err(|e| ct_error(path, e))?;
    let section = RegistrationSection::from_registration(&r);
    Ok((r, section))
}
