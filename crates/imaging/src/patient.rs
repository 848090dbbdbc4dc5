//! The CT in the collision scene: where the scan is (registered or nominal) and the
//! patient structures built from its segmentation.
//!
//! Frames: LPS (patient, mm, the image's world coordinates); the scene frame (m; the
//! bore axis is z, +y posterior, the table top at `table.y_top`; see `collision::scene`);
//! the robot's DH base frame (`BasePose`). A [`Placement`] maps LPS to the scene:
//! `p_scene = R p_LPS / 1000 + t`.
//!
//! Nominal placement (no registration): the patient lies supine (LPS axes = scene
//! axes, `R = I`), centred laterally on the bore axis (the midpoint of the body's x
//! extent at x = 0), the back on the table (largest body y at `table.y_top`), and moved
//! along the bore so that the target (or, without one, the lungs' centre) is at
//! `z = NOMINAL_TARGET_Z_M`, the level where the default robot base reaches the chest.
//! Every plan made on a nominal placement says so.

use crate::anatomy::{Anatomy, AnatomyOptions, anatomy_structures, thoracic_structures};
use crate::io::{ImportError, load_ct_frame};
use crate::labels::{LabelError, StructureSpec, load_structures};
use crate::register::Registration;
use crate::risk::{RiskStructure, Rule, StructureRules};
use crate::segment::{SegmentError, SegmentOptions, Segmentation, segment};
use crate::surface::mask_surface;
use crate::volume::{Mask, Volume};
use collision::mesh::{MeshError, RepairReport};
use collision::phantom::{Structure, StructureKind};
use collision::scene::{SceneConfig, SceneError, TableConfig};
use indicatif::ProgressBar;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Scene z (m) of the target at the nominal placement: the level of the MIRD phantom's
/// right upper lobe target of the demo, well inside the default robot's reach.
pub const NOMINAL_TARGET_Z_M: f64 = 0.570;

/// How the patient lies on the table (the side facing up is the side the robot,
/// above, can enter from).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PatientPosition {
    /// On the back: anterior up.
    #[default]
    Supine,
    /// On the front: posterior up.
    Prone,
    /// On the left side: the right side up.
    LeftDecubitus,
    /// On the right side: the left side up.
    RightDecubitus,
}

impl PatientPosition {
    /// The rotation about the bore axis from LPS to the scene (deg): supine 0.
    fn angle_deg(self) -> f64 {
        match self {
            PatientPosition::Supine => 0.0,
            PatientPosition::Prone => 180.0,
            // Right side up: Rz(+90) takes LPS -x (right) to scene -y (up).
            PatientPosition::LeftDecubitus => 90.0,
            PatientPosition::RightDecubitus => -90.0,
        }
    }
}

/// Where the scan is in the scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Placement {
    /// Rotation scene <- LPS (row-major).
    pub rotation: [[f64; 3]; 3],
    /// Translation (m).
    pub translation: [f64; 3],
    /// Whether this is the nominal placement (no registration).
    pub nominal: bool,
}

impl Placement {
    fn r(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|r, c| self.rotation[r][c])
    }

    /// LPS (mm) -> scene (m).
    pub fn to_scene(&self, p_lps_mm: &Vector3<f64>) -> Vector3<f64> {
        self.r() * (p_lps_mm * 1e-3) + Vector3::from(self.translation)
    }

    /// A direction in LPS -> scene.
    pub fn dir_to_scene(&self, d: &Vector3<f64>) -> Vector3<f64> {
        self.r() * d
    }

    /// Scene (m) -> LPS (mm).
    pub fn to_lps(&self, p_scene_m: &Vector3<f64>) -> Vector3<f64> {
        self.r().transpose() * (p_scene_m - Vector3::from(self.translation)) * 1e3
    }

    /// The nominal placement (see the module documentation) for `anchor_lps_mm` (the
    /// target; `None`: the lungs' centroid, else the body's), the patient supine.
    pub fn nominal(
        seg: &Segmentation,
        anchor_lps_mm: Option<&Vector3<f64>>,
        table: &TableConfig,
    ) -> Placement {
        Self::nominal_in(seg, anchor_lps_mm, table, PatientPosition::Supine)
    }

    /// [`Placement::nominal`] for a patient lying in `position`: the scan turned about
    /// the bore axis so that the side facing up is up, then centred and laid on the
    /// table.
    pub fn nominal_in(
        seg: &Segmentation,
        anchor_lps_mm: Option<&Vector3<f64>>,
        table: &TableConfig,
        position: PatientPosition,
    ) -> Placement {
        let (lo, hi) = mask_bounds(&seg.body);
        let anchor = anchor_lps_mm
            .copied()
            .or_else(|| seg.lungs.centroid())
            .or_else(|| seg.body.centroid())
            .unwrap_or((lo + hi) / 2.0);
        let r = *nalgebra::Rotation3::from_axis_angle(
            &Vector3::z_axis(),
            position.angle_deg().to_radians(),
        )
        .matrix();
        let (mut slo, mut shi) = (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        );
        for c in 0..8 {
            let q = Vector3::new(
                if c & 1 == 0 { lo.x } else { hi.x },
                if c & 2 == 0 { lo.y } else { hi.y },
                if c & 4 == 0 { lo.z } else { hi.z },
            );
            let s = r * q;
            slo = slo.inf(&s);
            shi = shi.sup(&s);
        }
        let az = (r * anchor).z;
        Placement {
            rotation: std::array::from_fn(|i| {
                std::array::from_fn(|j| (r[(i, j)] * 1e12).round() / 1e12)
            }),
            translation: [
                -(slo.x + shi.x) / 2.0 * 1e-3,
                table.y_top - shi.y * 1e-3,
                NOMINAL_TARGET_Z_M - az * 1e-3,
            ],
            nominal: true,
        }
    }

    /// The placement given by a registration (LPS -> robot base) and the scene's base
    /// pose (scene <- base).
    pub fn registered(reg: &Registration, cfg: &SceneConfig) -> Result<Placement, SceneError> {
        let base = cfg.base.pose()?;
        let r = base.rotation.matrix() * reg.rotation_matrix();
        let t = base * nalgebra::Point3::from(Vector3::from(reg.translation));
        Ok(Placement {
            rotation: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
            translation: [t.x, t.y, t.z],
            nominal: false,
        })
    }
}

/// LPS bounding box of a mask's voxel centres (mm).
pub fn mask_bounds(m: &Mask) -> (Vector3<f64>, Vector3<f64>) {
    let g = &m.grid;
    m.data
        .par_iter()
        .enumerate()
        .filter(|(_, v)| **v != 0)
        .map(|(idx, _)| {
            let [i, j, k] = g.ijk(idx);
            let p = g.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
            (p, p)
        })
        .reduce(
            || {
                (
                    Vector3::repeat(f64::INFINITY),
                    Vector3::repeat(f64::NEG_INFINITY),
                )
            },
            |a, b| (a.0.inf(&b.0), a.1.sup(&b.1)),
        )
}

/// Mesh resolutions of the CT structures (mm) and which structures go into the scene.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SurfaceOptions {
    /// Body surface step (mm). Default 8.
    pub body_step_mm: f64,
    /// Lung surface step (mm). Default 8.
    pub lung_step_mm: f64,
    /// Bone surface step (mm). Default 3 (ribs are about 6 mm thick).
    pub bone_step_mm: f64,
    /// Whether the lungs are in the scene (the needle may enter them).
    pub lungs: bool,
    /// Whether bone is in the scene (the needle may not enter it). Default false: the
    /// planner keeps the bone clearance on the image itself, and a bone surface of a
    /// whole chest has some 10^5 triangles, which makes the scene's distance fields slow
    /// to build; enable it when the teleoperation gate must also know the bone.
    pub bone: bool,
    /// Organ-at-risk surface step (mm; at least the voxel spacing is used). Default 2:
    /// organs at risk may be small (a vessel), and a coarser step smooths them away.
    pub organ_step_mm: f64,
}

impl Default for SurfaceOptions {
    fn default() -> Self {
        Self {
            body_step_mm: 8.0,
            lung_step_mm: 8.0,
            bone_step_mm: 3.0,
            lungs: true,
            bone: false,
            organ_step_mm: 2.0,
        }
    }
}

/// The patient structures of the scene from a segmentation: "skin" (the body surface,
/// closed across the field-of-view cut), "lungs", "bone" and each user's organ at risk
/// large enough for a mesh (kind `Other`: the needle may not enter them; smaller ones
/// and the automatic structures are the planner's). Each is validated like a user's mesh; the
/// repair reports follow the structures.
pub fn ct_structures(
    seg: &Segmentation,
    placement: &Placement,
    o: &SurfaceOptions,
) -> Result<(Vec<Structure>, Vec<RepairReport>), MeshError> {
    let to_scene = |p: &Vector3<f64>| placement.to_scene(p);
    let mut jobs: Vec<(&str, StructureKind, &Mask, f64)> =
        vec![("skin", StructureKind::Skin, &seg.body, o.body_step_mm)];
    for r in seg.organs_at_risk.iter().filter(|r| !r.automatic) {
        if meshable(&r.mask) {
            jobs.push((&r.name, StructureKind::Other, &r.mask, o.organ_step_mm));
        }
    }
    if o.lungs && seg.lungs.data.contains(&1) {
        jobs.push(("lungs", StructureKind::Lung, &seg.lungs, o.lung_step_mm));
    }
    if o.bone && seg.bone.data.contains(&1) {
        jobs.push(("bone", StructureKind::Other, &seg.bone, o.bone_step_mm));
    }
    let meshes: Vec<Result<(TriMeshOut, RepairReport), MeshError>> = jobs
        .par_iter()
        .map(|(_, _, m, step)| mask_surface(m, *step, to_scene))
        .collect();
    let mut out = Vec::new();
    let mut reports = Vec::new();
    for ((name, kind, _, _), r) in jobs.into_iter().zip(meshes) {
        let (mesh, rep) = r?;
        out.push(Structure {
            name: name.to_string(),
            kind,
            mesh,
        });
        reports.push(rep);
    }
    Ok((out, reports))
}

type TriMeshOut = collision::mesh::TriMesh;

/// An organ at risk in a file: a label map (`.nrrd`/`.nhdr`, `.nii`/`.nii.gz`), a DICOM
/// SEG or RTSTRUCT, or a Slicer `.seg.nrrd`, on any grid overlapping the CT (see
/// [`crate::labels`]): the needle's tube keeps `clearance_mm` from it in the planner;
/// organs large enough for the scene's meshes ([`MIN_ORGAN_MM`]) also join the
/// teleoperation gate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrganAtRisk {
    /// The file.
    pub path: PathBuf,
    /// The segment: its name (SEG SegmentLabel, RTSTRUCT ROIName, Slicer segment name)
    /// or a label map's number; `None` (and no `label`): every segment.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segment: Option<String>,
    /// A label map's label id (the older spelling of `segment = "N"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<u32>,
    /// The structure's name (default: the segment's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The clearance the needle's surface keeps (mm; default
    /// [`StructureRules::organ_at_risk_mm`], 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clearance_mm: Option<f64>,
}

impl OrganAtRisk {
    /// The file and segment it names.
    pub fn spec(&self) -> StructureSpec {
        StructureSpec {
            path: self.path.clone(),
            segment: self.segment.clone().or(self.label.map(|l| l.to_string())),
        }
    }
}

/// Smallest bounding-box diagonal of an organ at risk in the collision scene (mm): the
/// scene's mesh check takes patient structures of 5 cm to 5 m. Smaller ones (a vessel)
/// are the planner's only.
pub const MIN_ORGAN_MM: f64 = 50.0;

/// Loads the organs at risk onto the CT grid (`ct_frame`: the CT's FrameOfReferenceUID,
/// which a SEG or RTSTRUCT must match), with the notes the loader made.
pub fn organ_masks(
    organs: &[OrganAtRisk],
    grid: &crate::volume::Grid,
    ct_frame: Option<&str>,
    rules: &StructureRules,
) -> Result<(Vec<RiskStructure>, Vec<String>), CtError> {
    let mut out = Vec::new();
    let mut notes = Vec::new();
    for o in organs {
        let spec = o.spec();
        let loaded = load_structures(&spec, grid, ct_frame)?;
        let several = loaded.len() > 1;
        for l in loaded {
            let name = match (&o.name, several) {
                (Some(n), false) => n.clone(),
                (Some(n), true) => format!("{n}: {}", l.name),
                (None, _) => l.name.clone(),
            };
            for n in &l.notes {
                notes.push(format!("{spec} ({name}): {n}"));
            }
            out.push(RiskStructure {
                name,
                mask: l.mask,
                clearance_mm: o.clearance_mm.unwrap_or(rules.organ_at_risk_mm),
                rule: Rule::Hard,
                automatic: false,
            });
        }
    }
    Ok((out, notes))
}

/// Whether a mask is large enough for the scene's meshes (see [`MIN_ORGAN_MM`]).
fn meshable(m: &Mask) -> bool {
    let (lo, hi) = mask_bounds(m);
    (hi - lo).norm() + m.grid.spacing.iter().sum::<f64>() / 3.0 >= MIN_ORGAN_MM
}

/// The `[scene.patient] kind = "ct"` settings: where the scan is and how it becomes the
/// scene's patient.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CtPatientConfig {
    /// DICOM folder, `.nrrd`/`.nhdr` or `.nii`/`.nii.gz`.
    pub path: PathBuf,
    /// SeriesInstanceUID (DICOM; default the series with the most slices).
    pub series: Option<String>,
    /// Segmentation thresholds.
    pub segment: SegmentOptions,
    /// Mesh resolutions.
    pub surfaces: SurfaceOptions,
    /// The robot-to-CT registration; `None`: the nominal placement.
    pub registration: Option<Registration>,
    /// The target (LPS mm) the nominal placement brings into reach.
    pub target_lps_mm: Option<[f64; 3]>,
    /// How the patient lies (the nominal placement turns the scan accordingly).
    pub position: PatientPosition,
    /// Organs at risk in files.
    pub organs_at_risk: Vec<OrganAtRisk>,
    /// The automatic thoracic structures.
    pub anatomy: AnatomyOptions,
    /// Clearances of the automatic structures.
    pub structures: StructureRules,
    /// The scan's FrameOfReferenceUID (set by the loader, not configured).
    #[serde(skip)]
    pub frame_of_reference: Option<String>,
}

/// Why a CT patient could not be built.
#[derive(Debug, thiserror::Error)]
pub enum CtError {
    /// Import failed.
    #[error(transparent)]
    Import(#[from] ImportError),
    /// Segmentation failed.
    #[error(transparent)]
    Segment(#[from] SegmentError),
    /// A surface was refused by the mesh validation.
    #[error("CT surface: {0}")]
    Mesh(#[from] MeshError),
    /// The scene configuration is invalid.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// An organ at risk could not be loaded.
    #[error(transparent)]
    Label(#[from] LabelError),
}

/// A CT ready for the scene: the volume, its segmentation, its placement and the patient
/// structures (scene frame, m).
#[derive(Clone, Debug)]
pub struct CtPatient {
    /// The CT (HU).
    pub volume: Volume,
    /// The segmentation.
    pub segmentation: Segmentation,
    /// Where the scan is in the scene.
    pub placement: Placement,
    /// The structures for `Scene::from_structures`.
    pub structures: Vec<Structure>,
    /// What the mesh validation repaired, per structure.
    pub repairs: Vec<RepairReport>,
    /// HU below which a voxel is padding (the segmentation's
    /// `SegmentOptions::padding_below_hu`): the planner's skin is real only above it.
    pub padding_below_hu: f32,
    /// The automatic thoracic structures.
    pub anatomy: Anatomy,
    /// What the user should know about the structures (coarse grids, organs too small
    /// for the scene's meshes, structures not found).
    pub notes: Vec<String>,
}

/// Loads, segments and places a CT and builds its patient structures: what the host
/// calls for `[scene.patient] kind = "ct"`, then `Scene::from_structures(scene,
/// patient.structures.clone())`.
pub fn scene_patient_from_ct(
    cfg: &CtPatientConfig,
    scene: &SceneConfig,
    progress: &ProgressBar,
) -> Result<CtPatient, CtError> {
    let (volume, frame) = load_ct_frame(&cfg.path, cfg.series.as_deref(), progress)?;
    let cfg = CtPatientConfig {
        frame_of_reference: frame,
        ..cfg.clone()
    };
    patient_from_volume(volume, &cfg, scene)
}

/// [`scene_patient_from_ct`] for a volume already in memory (`cfg.path` is unused).
pub fn patient_from_volume(
    volume: Volume,
    cfg: &CtPatientConfig,
    scene: &SceneConfig,
) -> Result<CtPatient, CtError> {
    let mut segmentation = segment(&volume, &cfg.segment)?;
    let (mut organs, mut notes) = organ_masks(
        &cfg.organs_at_risk,
        &volume.grid,
        cfg.frame_of_reference.as_deref(),
        &cfg.structures,
    )?;
    for o in &organs {
        if !meshable(&o.mask) {
            notes.push(format!(
                "{}: smaller than {MIN_ORGAN_MM} mm across, checked by the planner only (not in the teleoperation gate)",
                o.name
            ));
        }
    }
    let anatomy = thoracic_structures(&volume, &segmentation, &cfg.anatomy);
    notes.extend(anatomy.notes.iter().cloned());
    organs.extend(anatomy_structures(&anatomy, &cfg.structures));
    segmentation.organs_at_risk = organs;
    let placement = match &cfg.registration {
        Some(r) => Placement::registered(r, scene)?,
        None => Placement::nominal_in(
            &segmentation,
            cfg.target_lps_mm.map(Vector3::from).as_ref(),
            &scene.table,
            cfg.position,
        ),
    };
    let (structures, repairs) = ct_structures(&segmentation, &placement, &cfg.surfaces)?;
    Ok(CtPatient {
        volume,
        segmentation,
        placement,
        structures,
        repairs,
        padding_below_hu: cfg.segment.padding_below_hu,
        anatomy,
        notes,
    })
}
