//! What defines a scene: the TOML sections `[bore]`, `[table]`, `[patient]`, `[robot]`,
//! `[base]` and `[sdf]`. Every field has a default; unknown keys are refused.

use super::SceneError;
use crate::math::{Pose, Vector3};
use crate::mesh::MeshLoadOptions;
use crate::phantom::PhantomConfig;
use crate::robot::RobotGeometry;
use serde::{Deserialize, Serialize};

/// The CT gantry: a solid annulus `radius <= r <= outer_radius`, `|z - center_z| <=
/// depth / 2` about the bore axis.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoreConfig {
    /// Whether the gantry is in the scene.
    pub enabled: bool,
    /// Bore radius (m). Default 0.325 (the paper's 65 cm bore; GE 750HD: 0.35).
    pub radius: f64,
    /// Gantry depth along the bore axis (m). Default 1.0 (typical 0.9..1.05).
    pub depth: f64,
    /// Scan plane: z of the middle of the gantry (m). Default 0.555 (the middle of the
    /// lungs, our choice).
    pub center_z: f64,
    /// Outer radius of the gantry housing (m). Default 1.0 (estimate).
    pub outer_radius: f64,
    /// Bore axis position (x, y) in the phantom frame (m). Default (0, 0).
    pub axis_xy: [f64; 2],
}

impl Default for BoreConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            radius: 0.325,
            depth: 1.0,
            center_z: 0.555,
            outer_radius: 1.0,
            axis_xy: [0.0, 0.0],
        }
    }
}

/// The table top: a box `|x| <= half_width`, `y_top <= y <= y_bottom`, `z_min <= z <= z_max`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TableConfig {
    /// Whether the table is in the scene.
    pub enabled: bool,
    /// Half width (m). Default 0.23 (PATIENT.md).
    pub half_width: f64,
    /// y of the top surface (m, posterior is +y). Default 0.10 (the back of the trunk).
    pub y_top: f64,
    /// y of the bottom surface (m). Default 0.17 (7 cm slab).
    pub y_bottom: f64,
    /// Foot end (m). Default -1.3 (estimate).
    pub z_min: f64,
    /// Head end (m). Default 0.95 (estimate: 25 cm beyond the top of the trunk).
    pub z_max: f64,
}

impl Default for TableConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            half_width: 0.23,
            y_top: 0.10,
            y_bottom: 0.17,
            z_min: -1.3,
            z_max: 0.95,
        }
    }
}

/// The pose of the robot's DH base frame (frame 0) in the scene frame.
///
/// Default (our choice, reproducing the paper's set-up: stage outside the bore beyond
/// the head, arm reaching along the bore axis over the chest): DH x0 -> +y (posterior),
/// y0 -> +x (the patient's left), so z0 -> -z (the needle at q = 0 points toward the
/// feet); origin at (0, -0.20, 0.75) m: on the midline 20 cm anterior of the bore axis
/// (10 cm above the sternum, 12.5 cm below the top of a 65 cm bore) and 5 cm above the
/// top of the trunk. q1 then moves the base along -x (lateral), q2 along -z (into the
/// bore), q3 rolls about the bore axis direction.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BasePose {
    /// Origin of the DH base frame (m, scene frame).
    pub position: [f64; 3],
    /// Direction of the DH x0 axis in the scene frame.
    pub x_axis: [f64; 3],
    /// Direction of the DH y0 axis in the scene frame (orthogonalised against x).
    pub y_axis: [f64; 3],
}

impl Default for BasePose {
    fn default() -> Self {
        Self {
            position: [0.0, -0.20, 0.75],
            x_axis: [0.0, 1.0, 0.0],
            y_axis: [1.0, 0.0, 0.0],
        }
    }
}

impl BasePose {
    /// The rigid transform scene <- DH base.
    pub fn pose(&self) -> Result<Pose, SceneError> {
        let x = Vector3::from(self.x_axis);
        let y0 = Vector3::from(self.y_axis);
        let xn = x
            .try_normalize(1e-12)
            .ok_or(SceneError::Config("base x_axis is zero".into()))?;
        let y = (y0 - xn * xn.dot(&y0))
            .try_normalize(1e-12)
            .ok_or(SceneError::Config(
                "base y_axis is parallel to x_axis".into(),
            ))?;
        let z = xn.cross(&y);
        let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[
            xn, y, z,
        ]));
        Ok(Pose::from_parts(
            nalgebra::Translation3::from(Vector3::from(self.position)),
            r,
        ))
    }
}

/// Where the patient comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum PatientConfig {
    /// The MIRD-5 phantom generated at the given resolution.
    Mird(PhantomConfig),
    /// A closed body-surface mesh (PLY/STL/OBJ) used as the skin.
    Mesh {
        /// Path of the file.
        path: String,
        /// Units and transform.
        #[serde(default)]
        options: MeshLoadOptions,
    },
    /// No patient (robot, bore and table only).
    None,
}

impl Default for PatientConfig {
    fn default() -> Self {
        PatientConfig::Mird(PhantomConfig::default())
    }
}

/// The signed distance fields of the patient.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SdfConfig {
    /// Grid step (m). Default 0.005; the fast bound is conservative by
    /// `step * sqrt(3) / 2` (4.3 mm), resolved exactly by parry when it matters.
    pub step: f64,
    /// Padding of the grid around the meshes (m). Default 0.05.
    pub pad: f64,
    /// Distance outside the body within which grid values are exact (m). Default
    /// 0.045: the link radius (0.025) + a 10 mm margin + twice the trilinear bound.
    /// Beyond it the field holds proven bounds only, so a check of a fatter part or a
    /// larger margin falls back to exact parry queries more often (never a wrong answer).
    pub exact_band: f64,
}

impl Default for SdfConfig {
    fn default() -> Self {
        Self {
            step: 0.005,
            pad: 0.05,
            exact_band: 0.045,
        }
    }
}

/// Everything that defines a scene (TOML sections `[bore]`, `[table]`, `[patient]`,
/// `[robot]`, `[base]`, `[sdf]`; every field has a default).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneConfig {
    /// The CT gantry.
    pub bore: BoreConfig,
    /// The table.
    pub table: TableConfig,
    /// The patient.
    pub patient: PatientConfig,
    /// The robot's collision geometry and kinematic model.
    pub robot: RobotGeometry,
    /// The robot base pose.
    pub base: BasePose,
    /// The distance fields.
    pub sdf: SdfConfig,
}
