//! The scene section with a CT scan as the patient (`[scene.patient] kind = "ct"`) and
//! the robot-to-CT registration (`[registration]`).
//!
//! `[scene]` is the collision crate's `SceneConfig`, whose patient is the MIRD phantom, a
//! mesh or none; the host adds a fourth kind, a scan, which the imaging crate turns into
//! patient structures (the host's `ct` module). [`SceneSection`] holds both: the collision
//! crate's scene (with `patient = none` when the patient is a scan) and the scan.
//!
//! ```toml
//! [scene.patient]
//! kind = "ct"
//! path = "scan/"                 # DICOM folder, .nrrd/.nhdr or .nii/.nii.gz
//! target_lps_mm = [-85.0, -30.0, 570.0]
//! position = "supine"           # prone, left-decubitus, right-decubitus
//! [[scene.patient.organs_at_risk]]
//! path = "heart.nii.gz"
//! label = 1
//! name = "heart"
//! [[scene.patient.organs_at_risk]]
//! path = "totalsegmentator.dcm"  # DICOM SEG, RTSTRUCT, .seg.nrrd or a label map
//! segment = "aorta"              # segment label / ROI name; every segment if omitted
//! clearance_mm = 3.0
//! [scene.patient.anatomy]        # the automatic thoracic structures
//! enabled = true
//! [scene.patient.structures]     # their clearances (mm)
//! mediastinum_mm = 3.0
//!
//! [registration]                 # written by `ctbot register`
//! rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
//! translation_m = [0.1, -0.2, 0.3]
//! fre_mm = 0.6
//! tre_loo_mm = 0.9
//! points = 6
//! ```

use super::{ConfigError, invalid};
use collision::scene::{PatientConfig, SceneConfig};
use imaging::anatomy::AnatomyOptions;
use imaging::patient::{CtPatientConfig, OrganAtRisk, PatientPosition, SurfaceOptions};
use imaging::register::Registration;
use imaging::risk::StructureRules;
use imaging::segment::SegmentOptions;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The `kind` of a scan patient in `[scene.patient]`.
pub const CT_KIND: &str = "ct";

/// `[scene.patient] kind = "ct"`: a scan as the patient. Every key but `path` is
/// optional; the defaults are the imaging crate's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct CtScan {
    /// DICOM folder, `.nrrd`/`.nhdr` or `.nii`/`.nii.gz`.
    pub path: PathBuf,
    /// DICOM SeriesInstanceUID (default: the series with the most slices).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub series: Option<String>,
    /// The target (LPS mm) the nominal placement brings into the robot's reach.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_lps_mm: Option<[f64; 3]>,
    /// Organs at risk in files (label maps, DICOM SEG, RTSTRUCT, Slicer .seg.nrrd): the
    /// planner keeps the needle's tube from them; those of 5 cm or more also join the
    /// teleoperation gate.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub organs_at_risk: Vec<OrganAtRisk>,
    /// How the patient lies.
    pub position: PatientPosition,
    /// Segmentation thresholds and sizes.
    pub segment: SegmentOptions,
    /// Mesh resolutions and which structures go into the scene.
    pub surfaces: SurfaceOptions,
    /// The automatic thoracic structures.
    pub anatomy: AnatomyOptions,
    /// Their clearances.
    pub structures: StructureRules,
}

impl CtScan {
    /// The imaging crate's settings of this scan with the registration (if any).
    pub fn patient_config(&self, registration: Option<&RegistrationSection>) -> CtPatientConfig {
        CtPatientConfig {
            path: self.path.clone(),
            series: self.series.clone(),
            segment: self.segment,
            surfaces: self.surfaces,
            registration: registration.map(RegistrationSection::to_registration),
            target_lps_mm: self.target_lps_mm,
            organs_at_risk: self.organs_at_risk.clone(),
            position: self.position,
            anatomy: self.anatomy.clone(),
            structures: self.structures.clone(),
            frame_of_reference: None,
        }
    }
}

/// `[scene]`: the collision scene, whose patient may be a scan. Build it with
/// the host's `app::build_scene`, which loads the scan; `scene` alone has no patient then.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(try_from = "toml::Table", into = "toml::Table")]
pub struct SceneSection {
    /// The collision crate's scene (`patient = none` when `ct` is set).
    pub scene: SceneConfig,
    /// The scan, when `[scene.patient] kind = "ct"`.
    pub ct: Option<CtScan>,
}

impl std::ops::Deref for SceneSection {
    type Target = SceneConfig;
    fn deref(&self) -> &SceneConfig {
        &self.scene
    }
}

/// A serde error with its key path below `prefix`.
fn located<E: std::fmt::Display>(prefix: &str, e: serde_path_to_error::Error<E>) -> String {
    let path = e.path().to_string();
    let inner = e.into_inner().to_string();
    if path == "." || path.is_empty() {
        format!("{prefix}: {inner}")
    } else {
        format!("{prefix}.{path}: {inner}")
    }
}

impl TryFrom<toml::Table> for SceneSection {
    type Error = String;
    fn try_from(mut t: toml::Table) -> Result<Self, String> {
        let is_ct = t
            .get("patient")
            .and_then(|p| p.get("kind"))
            .and_then(toml::Value::as_str)
            == Some(CT_KIND);
        let ct = if is_ct {
            let Some(toml::Value::Table(mut p)) = t.remove("patient") else {
                return Err("scene.patient: must be a table".into());
            };
            p.remove("kind");
            let mut none = toml::Table::new();
            none.insert("kind".into(), toml::Value::String("none".into()));
            t.insert("patient".into(), toml::Value::Table(none));
            Some(
                serde_path_to_error::deserialize::<_, CtScan>(toml::Value::Table(p))
                    .map_err(|e| located("scene.patient", e))?,
            )
        } else {
            None
        };
        let scene = serde_path_to_error::deserialize::<_, SceneConfig>(toml::Value::Table(t))
            .map_err(|e| located("scene", e))?;
        Ok(SceneSection { scene, ct })
    }
}

impl From<SceneSection> for toml::Table {
    fn from(s: SceneSection) -> toml::Table {
        // Every field is a plain number, string, bool, array or table.
        let mut t = toml::Table::try_from(&s.scene).unwrap_or_default();
        if let Some(ct) = &s.ct {
            let mut p = toml::Table::try_from(ct).unwrap_or_default();
            p.insert("kind".into(), toml::Value::String(CT_KIND.into()));
            t.insert("patient".into(), toml::Value::Table(p));
        }
        t
    }
}

/// `[registration]`: the rigid transform from the CT (LPS, mm) to the robot base frame
/// (m), `p_base = R p_LPS / 1000 + t`, from paired fiducials (`ctbot register`). When
/// present, the scan is placed by it instead of the nominal placement.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistrationSection {
    /// Rotation base <- LPS (row-major 3x3, orthonormal, determinant +1).
    pub rotation: [[f64; 3]; 3],
    /// Translation (m).
    pub translation_m: [f64; 3],
    /// Fiducial registration error (RMS, mm).
    pub fre_mm: f64,
    /// Leave-one-out target registration error estimate (RMS, mm); absent with 3 points.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tre_loo_mm: Option<f64>,
    /// Number of fiducial pairs.
    pub points: u32,
}

impl RegistrationSection {
    /// The section of a registration result.
    pub fn from_registration(r: &Registration) -> Self {
        Self {
            rotation: r.rotation,
            translation_m: r.translation,
            fre_mm: r.fre_mm,
            tre_loo_mm: r.tre_loo_mm,
            points: u32::try_from(r.residuals_mm.len()).unwrap_or(u32::MAX),
        }
    }

    /// The registration as the imaging crate takes it (the per-point errors are not
    /// kept in the file).
    pub fn to_registration(&self) -> Registration {
        Registration {
            rotation: self.rotation,
            translation: self.translation_m,
            fre_mm: self.fre_mm,
            residuals_mm: Vec::new(),
            loo_errors_mm: Vec::new(),
            tre_loo_mm: self.tre_loo_mm,
            outliers: Vec::new(),
        }
    }

    /// The section as a TOML snippet (`[registration]` and its keys) for a session
    /// configuration file.
    pub fn to_toml_snippet(&self) -> String {
        let mut root = toml::Table::new();
        root.insert(
            "registration".into(),
            toml::Value::Table(toml::Table::try_from(self).unwrap_or_default()),
        );
        toml::to_string(&root).unwrap_or_default()
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let all_finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !self.rotation.iter().all(|r| all_finite(r)) {
            return Err(invalid("registration.rotation", "must hold finite numbers"));
        }
        let r = nalgebra::Matrix3::from_fn(|i, j| self.rotation[i][j]);
        let off = (r * r.transpose() - nalgebra::Matrix3::identity()).amax();
        if off > 1e-6 || r.determinant() < 0.0 {
            return Err(invalid(
                "registration.rotation",
                format!(
                    "must be a rotation (orthonormal, determinant +1): |R R^T - I| = {off:.2e}, det = {:.6}",
                    r.determinant()
                ),
            ));
        }
        if !all_finite(&self.translation_m) {
            return Err(invalid(
                "registration.translation_m",
                "must hold finite numbers",
            ));
        }
        if !(self.fre_mm.is_finite() && self.fre_mm >= 0.0) {
            return Err(invalid(
                "registration.fre_mm",
                format!("must be >= 0, got {}", self.fre_mm),
            ));
        }
        if let Some(t) = self.tre_loo_mm
            && !(t.is_finite() && t >= 0.0)
        {
            return Err(invalid(
                "registration.tre_loo_mm",
                format!("must be >= 0, got {t}"),
            ));
        }
        if self.points < 3 {
            return Err(invalid(
                "registration.points",
                format!(
                    "a registration needs at least 3 fiducials, got {}",
                    self.points
                ),
            ));
        }
        Ok(())
    }
}

/// Checks the scan patient and the registration (called by [`super::Config::validate`]).
pub(super) fn validate(
    scene: &SceneSection,
    registration: Option<&RegistrationSection>,
) -> Result<(), ConfigError> {
    if let Some(ct) = &scene.ct {
        if ct.path.as_os_str().is_empty() {
            return Err(invalid(
                "scene.patient.path",
                "a CT patient needs the scan: a DICOM folder, .nrrd/.nhdr or .nii/.nii.gz",
            ));
        }
        if let Some(t) = ct.target_lps_mm
            && !t.iter().all(|v| v.is_finite())
        {
            return Err(invalid(
                "scene.patient.target_lps_mm",
                format!("must hold finite numbers, got {t:?}"),
            ));
        }
        for (i, o) in ct.organs_at_risk.iter().enumerate() {
            if o.path.as_os_str().is_empty() {
                return Err(invalid(
                    &format!("scene.patient.organs_at_risk[{i}].path"),
                    "must name a label map (.nrrd/.nhdr, .nii/.nii.gz), a DICOM SEG or RTSTRUCT, or a .seg.nrrd",
                ));
            }
            if o.label == Some(0) || o.segment.as_deref() == Some("0") {
                return Err(invalid(
                    &format!("scene.patient.organs_at_risk[{i}].label"),
                    "must be > 0 (0 is the background)",
                ));
            }
        }
    }
    if let Some(r) = registration {
        if scene.ct.is_none() {
            return Err(invalid(
                "registration",
                "places a scan: it needs [scene.patient] kind = \"ct\"",
            ));
        }
        r.validate()?;
    }
    debug_assert!(scene.ct.is_none() || scene.scene.patient == PatientConfig::None);
    Ok(())
}

#[cfg(test)]
mod tests {
    use crate::config::{Config, ConfigError, default_toml, parse_config};
    use collision::scene::PatientConfig;
    use std::path::PathBuf;

    const CT: &str = "[scene.patient]\nkind = \"ct\"\npath = \"scan.nrrd\"\n";

    const REGISTRATION: &str = "[registration]\nrotation = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]\n\
         translation_m = [0.1, -0.2, 0.3]\nfre_mm = 0.5\ntre_loo_mm = 0.8\npoints = 5\n";

    #[test]
    fn a_ct_patient_parses_with_the_imaging_defaults_and_round_trips() {
        let cfg = parse_config(CT, &[], "").expect("ct patient");
        let ct = cfg.scene.ct.as_ref().expect("the patient is a scan");
        assert_eq!(ct.path, PathBuf::from("scan.nrrd"));
        assert_eq!(ct.segment, imaging::SegmentOptions::default());
        assert_eq!(
            cfg.scene.patient,
            PatientConfig::None,
            "no phantom key is kept"
        );
        assert_eq!(cfg.scene.bore, Config::default().scene.bore);
        let back = parse_config(&cfg.to_toml(), &[], "").expect("round trip");
        assert_eq!(back, cfg);
        let text = format!(
            "{CT}target_lps_mm = [-85.0, -30.0, 570.0]\n[[scene.patient.organs_at_risk]]\n\
             path = \"heart.nii.gz\"\nlabel = 2\n[scene.patient.surfaces]\nbone = true\n{REGISTRATION}"
        );
        let cfg = parse_config(&text, &["scene.patient.segment.body_hu=-300".into()], "")
            .expect("full ct patient");
        let ct = cfg.scene.ct.as_ref().expect("scan");
        assert_eq!(ct.target_lps_mm, Some([-85.0, -30.0, 570.0]));
        assert_eq!(ct.organs_at_risk[0].label, Some(2));
        assert!(ct.surfaces.bone);
        assert_eq!(ct.segment.body_hu, -300.0);
        let r = cfg.registration.as_ref().expect("registration");
        assert_eq!(r.points, 5);
        let p = ct.patient_config(Some(r));
        assert_eq!(
            p.registration.expect("placed by it").translation,
            [0.1, -0.2, 0.3]
        );
        assert_eq!(
            parse_config(&cfg.to_toml(), &[], "").expect("round trip"),
            cfg
        );
        // The phantom stays the default, and the default file is unchanged by the kind.
        assert_eq!(
            parse_config(&default_toml(), &[], "").expect("defaults"),
            Config::default()
        );
        assert!(Config::default().scene.ct.is_none());
    }

    #[test]
    fn ct_patient_errors_name_the_key() {
        let e = parse_config(&format!("{CT}colour = 1\n"), &[], "f.toml: ").expect_err("unknown");
        assert!(e.to_string().starts_with("f.toml: scene.patient"), "{e}");
        assert!(e.to_string().contains("unknown field `colour`"), "{e}");
        let e = parse_config(
            &format!("{CT}[scene.patient.segment]\nbogus = 1\n"),
            &[],
            "",
        )
        .expect_err("unknown nested");
        assert!(e.to_string().contains("scene.patient.segment"), "{e}");
        assert!(e.to_string().contains("bogus"), "{e}");
        let e = parse_config("[scene.patient]\nkind = \"ct\"\n", &[], "").expect_err("no path");
        assert!(e.to_string().starts_with("scene.patient.path: "), "{e}");
        let e = parse_config(
            &format!("{CT}[[scene.patient.organs_at_risk]]\npath = \"h.nrrd\"\nlabel = 0\n"),
            &[],
            "",
        )
        .expect_err("label 0");
        assert!(
            e.to_string()
                .starts_with("scene.patient.organs_at_risk[0].label"),
            "{e}"
        );
        let e = parse_config("[scene.bore]\nradius = \"wide\"\n", &[], "").expect_err("scene");
        assert!(e.to_string().contains("scene.bore.radius"), "{e}");
    }

    #[test]
    fn registration_is_checked_and_needs_a_scan() {
        let e = parse_config(REGISTRATION, &[], "").expect_err("no scan");
        assert!(
            matches!(e, ConfigError::Invalid { ref key, .. } if key == "registration"),
            "{e}"
        );
        let skew = REGISTRATION.replace("[0.0, -1.0, 0.0]", "[0.0, -1.1, 0.0]");
        let e = parse_config(&format!("{CT}{skew}"), &[], "").expect_err("not a rotation");
        assert!(
            e.to_string()
                .starts_with("registration.rotation: must be a rotation"),
            "{e}"
        );
        let mirror = REGISTRATION.replace("[0.0, 0.0, 1.0]]", "[0.0, 0.0, -1.0]]");
        let e = parse_config(&format!("{CT}{mirror}"), &[], "").expect_err("reflection");
        assert!(e.to_string().starts_with("registration.rotation"), "{e}");
        let two = REGISTRATION.replace("points = 5", "points = 2");
        let e = parse_config(&format!("{CT}{two}"), &[], "").expect_err("2 points");
        assert!(e.to_string().starts_with("registration.points"), "{e}");
        let e =
            parse_config(&format!("{CT}{REGISTRATION}scale = 1\n"), &[], "").expect_err("unknown");
        assert!(e.to_string().contains("scale"), "{e}");
    }

    #[test]
    fn the_registration_snippet_parses_back() {
        let cfg = parse_config(&format!("{CT}{REGISTRATION}"), &[], "").expect("config");
        let r = cfg.registration.clone().expect("registration");
        let snippet = r.to_toml_snippet();
        assert!(snippet.starts_with("[registration]"), "{snippet}");
        let back = parse_config(&format!("{CT}{snippet}"), &[], "").expect("snippet");
        assert_eq!(back.registration, Some(r));
    }
}
