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

use crate::io::{ImportError, load_ct, load_labels};
use crate::register::Registration;
use crate::segment::{SegmentError, SegmentOptions, Segmentation, label_mask, segment};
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
    /// target; `None`: the lungs' centroid, else the body's).
    pub fn nominal(
        seg: &Segmentation,
        anchor_lps_mm: Option<&Vector3<f64>>,
        table: &TableConfig,
    ) -> Placement {
        let (lo, hi) = mask_bounds(&seg.body);
        let anchor = anchor_lps_mm
            .copied()
            .or_else(|| seg.lungs.centroid())
            .or_else(|| seg.body.centroid())
            .unwrap_or((lo + hi) / 2.0);
        Placement {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [
                -(lo.x + hi.x) / 2.0 * 1e-3,
                table.y_top - hi.y * 1e-3,
                NOMINAL_TARGET_Z_M - anchor.z * 1e-3,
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
/// closed across the field-of-view cut), "lungs", "bone" and each organ at risk (kind
/// `Other`: the needle may not enter them). Each is validated like a user's mesh; the
/// repair reports follow the structures.
pub fn ct_structures(
    seg: &Segmentation,
    placement: &Placement,
    o: &SurfaceOptions,
) -> Result<(Vec<Structure>, Vec<RepairReport>), MeshError> {
    let to_scene = |p: &Vector3<f64>| placement.to_scene(p);
    let mut jobs: Vec<(&str, StructureKind, &Mask, f64)> =
        vec![("skin", StructureKind::Skin, &seg.body, o.body_step_mm)];
    for (name, m) in &seg.organs_at_risk {
        jobs.push((name, StructureKind::Other, m, o.organ_step_mm));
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

/// An organ at risk given as a label map (`.nrrd`/`.nhdr` or `.nii`/`.nii.gz`, on any grid
/// overlapping the CT): the voxels of `label` become a structure the needle must not
/// enter, in the planner and in the teleoperation gate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrganAtRisk {
    /// The label map.
    pub path: PathBuf,
    /// The label id of the organ. Default 1.
    #[serde(default = "first_label")]
    pub label: u32,
    /// The structure's name (default: `organ_at_risk_<index>`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
}

fn first_label() -> u32 {
    1
}

/// Smallest bounding-box diagonal of an organ at risk (mm): the collision scene's mesh
/// check takes patient structures of 5 cm to 5 m.
pub const MIN_ORGAN_MM: f64 = 50.0;

/// Loads the organs at risk onto the CT grid: their names and masks.
pub fn organ_masks(
    organs: &[OrganAtRisk],
    grid: &crate::volume::Grid,
) -> Result<Vec<(String, Mask)>, CtError> {
    organs
        .iter()
        .enumerate()
        .map(|(i, o)| {
            let labels = load_labels(&o.path)?;
            let m = label_mask(&labels, o.label, grid);
            if !m.data.contains(&1) {
                return Err(CtError::EmptyLabel {
                    path: o.path.display().to_string(),
                    label: o.label,
                });
            }
            let (lo, hi) = mask_bounds(&m);
            let size_mm = (hi - lo).norm() + grid.spacing.iter().sum::<f64>() / 3.0;
            if size_mm < MIN_ORGAN_MM {
                return Err(CtError::OrganTooSmall {
                    path: o.path.display().to_string(),
                    label: o.label,
                    size_mm,
                });
            }
            let name = o.name.clone().unwrap_or(format!("organ_at_risk_{i}"));
            Ok((name, m))
        })
        .collect()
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
    /// Organ-at-risk label maps.
    pub organs_at_risk: Vec<OrganAtRisk>,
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
    /// An organ at risk is smaller than the scene's meshes can be.
    #[error(
        "{path}: label {label} is {size_mm:.0} mm across; organs at risk must be at least {MIN_ORGAN_MM} mm (bounding-box diagonal): dilate the label"
    )]
    OrganTooSmall {
        /// The label map.
        path: String,
        /// The label id.
        label: u32,
        /// Its bounding-box diagonal (mm).
        size_mm: f64,
    },
    /// An organ-at-risk label map has no voxel of its label inside the CT.
    #[error("{path}: no voxel with label {label} inside the CT")]
    EmptyLabel {
        /// The label map.
        path: String,
        /// The label id.
        label: u32,
    },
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
}

/// Loads, segments and places a CT and builds its patient structures: what the host
/// calls for `[scene.patient] kind = "ct"`, then `Scene::from_structures(scene,
/// patient.structures.clone())`.
pub fn scene_patient_from_ct(
    cfg: &CtPatientConfig,
    scene: &SceneConfig,
    progress: &ProgressBar,
) -> Result<CtPatient, CtError> {
    let volume = load_ct(&cfg.path, cfg.series.as_deref(), progress)?;
    patient_from_volume(volume, cfg, scene)
}

/// [`scene_patient_from_ct`] for a volume already in memory (`cfg.path` is unused).
pub fn patient_from_volume(
    volume: Volume,
    cfg: &CtPatientConfig,
    scene: &SceneConfig,
) -> Result<CtPatient, CtError> {
    let mut segmentation = segment(&volume, &cfg.segment)?;
    segmentation.organs_at_risk = organ_masks(&cfg.organs_at_risk, &volume.grid)?;
    let placement = match &cfg.registration {
        Some(r) => Placement::registered(r, scene)?,
        None => Placement::nominal(
            &segmentation,
            cfg.target_lps_mm.map(Vector3::from).as_ref(),
            &scene.table,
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
    })
}
