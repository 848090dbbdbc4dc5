//! The planner's settings, its result and its errors.

use crate::reach::ReachOptions;
use crate::risk::{RiskScore, Rule};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Settings of [`super::plan`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PlanOptions {
    /// Number of plans returned. Default 5.
    pub k: usize,
    /// Spacing of the candidate directions (deg). Default 2.5 (an intercostal space of
    /// 14 mm seen from 6 cm is about 6 deg wide after the clearances).
    pub direction_step_deg: f64,
    /// Largest angle between the needle and the scene's downward axis (deg). Default
    /// 90: any direction from above the patient as positioned.
    pub max_tilt_deg: f64,
    /// Largest angle between the needle and the inward skin normal (deg). Default 90
    /// (no limit: the incidence is priced in the cost).
    pub max_incidence_deg: f64,
    /// The needle's outer radius (mm). Default 0.635 (18G); `ctbot plan` takes it from
    /// the scene's robot geometry (its gauge).
    pub needle_radius_mm: f64,
    /// Length before the target where the automatic structures are not checked (mm):
    /// at least this, and the lesion's radius (see [`super::lesion_radius_mm`]) plus 3 mm,
    /// within which their voxels are left out too (the vessel filter answers at a
    /// nodule's edge). Default 5.
    pub target_free_mm: f64,
    /// Smallest distance between the path and bone (mm). Default 2.
    pub min_bone_clearance_mm: f64,
    /// Step of the bone distance grid (mm; at least the finest voxel spacing). Default 1.
    pub grid_step_mm: f64,
    /// How many image-feasible candidates get the IK and collision check. Default 400.
    pub max_robot_checks: usize,
    /// The robot's part of the path (standoff, q7 start, margin, IK attempts).
    pub reach: ReachOptions,
}

impl Default for PlanOptions {
    fn default() -> Self {
        Self {
            k: 5,
            direction_step_deg: 2.5,
            max_tilt_deg: 90.0,
            max_incidence_deg: 90.0,
            needle_radius_mm: 0.635,
            target_free_mm: 5.0,
            min_bone_clearance_mm: 2.0,
            grid_step_mm: 1.0,
            max_robot_checks: 400,
            reach: ReachOptions::default(),
        }
    }
}

/// One planned needle path.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Skin entry (LPS mm).
    pub entry_lps_mm: [f64; 3],
    /// Target (LPS mm).
    pub target_lps_mm: [f64; 3],
    /// Unit direction entry -> target (LPS).
    pub direction: [f64; 3],
    /// Entry to target (mm).
    pub depth_mm: f64,
    /// Smallest distance between the path and bone (mm).
    pub bone_clearance_mm: f64,
    /// Smallest distance between the robot (all parts but the needle) and the bore,
    /// table and patient, before and at the end of the insertion (mm).
    pub robot_clearance_mm: f64,
    /// Joint configuration with the tip at the target (m, rad).
    pub q: [f64; 7],
    /// Pre-insertion configuration (tip `standoff` before the entry).
    pub q_pre: [f64; 7],
    /// Aerated lung crossed (mm).
    pub lung_mm: f64,
    /// Times the path enters the lung (pleural punctures).
    pub pleural_crossings: usize,
    /// Angle to the inward skin normal (deg).
    pub incidence_deg: f64,
    /// Angle to the posterior axis (deg).
    pub tilt_deg: f64,
    /// Ranking cost (lower is better).
    pub cost: f64,
    /// Whether the scan is at the nominal placement (no registration).
    pub nominal: bool,
    /// Angle between the needle and the pleural normal where it enters the lung (deg; 0
    /// = perpendicular; 0 without lung on the path).
    #[serde(default)]
    pub pleural_incidence_deg: f64,
    /// Path length within 10 mm of emphysema (mm).
    #[serde(default)]
    pub emphysema_mm: f64,
    /// Whether the path crosses a fissure (only when no path avoids every fissure).
    #[serde(default)]
    pub crosses_fissure: bool,
    /// Smallest distance between the needle's centre line and the voxel centres of each
    /// structure that comes within about 12 mm of the path (mm; 0 when it crosses).
    #[serde(default)]
    pub clearances_mm: BTreeMap<String, f64>,
    /// The risk indices.
    #[serde(default)]
    pub risk: RiskScore,
    /// Whether the pre-insertion configuration keeps the headroom to the joint limits
    /// that the procedure's corrections need (`ReachOptions::headroom_m`, `headroom_rad`);
    /// a plan without it costs [`NO_HEADROOM_COST`] more.
    #[serde(default = "yes")]
    pub joint_headroom: bool,
}

fn yes() -> bool {
    true
}

/// The ranking cost of a plan whose pre-insertion pose lies within the headroom of a
/// joint limit.
pub const NO_HEADROOM_COST: f64 = 15.0;

/// The cone of feasible directions at the target.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DirectionCone {
    /// Unit mean direction (LPS, entry -> target).
    pub axis: [f64; 3],
    /// Largest angle of a feasible direction from the axis (deg).
    pub half_angle_deg: f64,
    /// Number of feasible directions.
    pub directions: usize,
}

/// How many candidates each constraint ruled out (each candidate counts once, for the
/// first constraint it failed, in this order).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rejections {
    /// From below the patient as positioned (tilt), or beyond the skin incidence limit.
    pub angle: usize,
    /// Skin farther than the needle's travel.
    pub too_deep: usize,
    /// Entry on the field-of-view cut or outside the image.
    pub entry_not_visible: usize,
    /// The path crosses bone.
    pub bone_in_the_way: usize,
    /// The path passes closer to bone than the clearance.
    pub bone_too_close: usize,
    /// The needle's tube meets a structure (any of `structures`).
    #[serde(default)]
    pub organ_at_risk: usize,
    /// Per structure: how many paths its tube check ruled out (the first structure the
    /// path meets from the skin in).
    #[serde(default)]
    pub structures: BTreeMap<String, usize>,
    /// Paths that cross only a fissure (kept aside; used when nothing else is left).
    #[serde(default)]
    pub fissure_only: usize,
    /// No IK solution for the pre-insertion pose.
    pub out_of_reach: usize,
    /// Every configuration found collides.
    pub robot_collides: usize,
    /// Image-feasible but beyond `max_robot_checks` (not checked).
    pub not_checked: usize,
}

impl std::fmt::Display for Rejections {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "from below / angle {}, too deep {}, entry not on visible skin {}, bone in the way {}, bone closer than the clearance {}, structures in the way {}{}, crossing only a fissure {}, out of reach {}, robot collides {}, not checked {}",
            self.angle,
            self.too_deep,
            self.entry_not_visible,
            self.bone_in_the_way,
            self.bone_too_close,
            self.organ_at_risk,
            if self.structures.is_empty() {
                String::new()
            } else {
                format!(
                    " ({})",
                    self.structures
                        .iter()
                        .map(|(k, v)| format!("{k} {v}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            },
            self.fissure_only,
            self.out_of_reach,
            self.robot_collides,
            self.not_checked
        )
    }
}

/// The plans for one target.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanResult {
    /// Target (LPS mm).
    pub target_lps_mm: [f64; 3],
    /// The best plans, best first.
    pub plans: Vec<Plan>,
    /// The feasible directions.
    pub cone: DirectionCone,
    /// Directions tried.
    pub candidates: usize,
    /// What ruled the others out.
    pub rejected: Rejections,
    /// Whether the scan is at the nominal placement.
    pub nominal: bool,
    /// The needle's outer radius the tube checks used (mm).
    #[serde(default)]
    pub needle_radius_mm: f64,
    /// The structures checked: name, rule, clearance, voxels.
    #[serde(default)]
    pub organs_at_risk: Vec<StructureInfo>,
    /// When a better image path exists from another side than the patient's position
    /// allows (e.g. posterior, for a supine patient): where it enters and which
    /// position it needs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub other_position: Option<OtherPosition>,
}

/// A structure the planner checked.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StructureInfo {
    /// Its name.
    pub name: String,
    /// Its rule.
    pub rule: Rule,
    /// The clearance of the needle's surface (mm).
    pub clearance_mm: f64,
    /// Its voxels on the CT grid.
    pub voxels: usize,
    /// Whether it was found in the CT (not given as a file).
    pub automatic: bool,
}

/// A better path the patient's position does not allow.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OtherPosition {
    /// The position it needs: "prone", "supine", "left lateral decubitus" (left side
    /// down) or "right lateral decubitus".
    pub position: String,
    /// Its image cost (without the robot terms).
    pub cost: f64,
    /// Its skin entry (LPS mm).
    pub entry_lps_mm: [f64; 3],
    /// Its depth (mm).
    pub depth_mm: f64,
}

/// Why planning failed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    /// The target is outside the image.
    #[error("target {0:?} (LPS mm) is outside the image")]
    TargetOutsideImage([f64; 3]),
    /// The target is outside the body.
    #[error("target {0:?} (LPS mm) is outside the body")]
    TargetOutsideBody([f64; 3]),
    /// The target is in bone.
    #[error("target {0:?} (LPS mm) is in bone")]
    TargetInBone([f64; 3]),
    /// The target is in an organ at risk.
    #[error("target {0:?} (LPS mm) is in the organ at risk {1}")]
    TargetInOrganAtRisk([f64; 3], String),
    /// An option is out of range.
    #[error("plan option {0}")]
    Option(&'static str),
    /// Nothing feasible.
    #[error(
        "no feasible needle path among {candidates} directions: {rejected}{}",
        advice(other_position)
    )]
    NoFeasiblePath {
        /// Directions tried.
        candidates: usize,
        /// What ruled them out.
        rejected: Box<Rejections>,
        /// A path that passes every image check with the patient in another position.
        other_position: Option<Box<OtherPosition>>,
    },
}

fn advice(o: &Option<Box<OtherPosition>>) -> String {
    match o {
        Some(o) => format!(
            "; with the patient {} a path passes every image check (entry {:?} LPS mm, depth {:.1} mm): plan again with --position",
            o.position,
            o.entry_lps_mm.map(|v| (v * 10.0).round() / 10.0),
            o.depth_mm
        ),
        None => String::new(),
    }
}
