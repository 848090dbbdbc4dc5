//! Needle planning on the image.
//!
//! For a target (LPS mm) the planner tries needle directions `d` (entry -> target) on
//! a Fibonacci sphere of about `direction_step_deg` spacing. For each it walks from the
//! target back along `-d` through the segmented body (steps of half the planning grid)
//! to the skin, measuring on the way every structure of [`crate::risk`], and keeps the
//! path when:
//!
//! 1. **position**: `d` is within `max_tilt_deg` (90) of the scene's downward (posterior
//!    in the scene) axis: the robot comes from above the patient as positioned.
//!    Directions that pass every image constraint but need another patient position
//!    are counted, and the best of them is reported ([`PlanResult::other_position`]);
//! 2. **depth**: the skin is reached within the needle's travel
//!    ([`crate::reach::max_depth`]);
//! 3. **visible skin**: the first point outside the body is inside the image and is
//!    not padding (the skin there is real, not the field-of-view cut);
//! 4. **bone**: the path crosses no bone and keeps `min_bone_clearance_mm` from it
//!    (exact Euclidean distance transform of the bone mask on a grid of
//!    `grid_step_mm` around the target). Distances run to voxel centres; a mask's
//!    surface may lie up to half a voxel nearer, which every clearance check adds
//!    (half the largest voxel spacing);
//! 5. **structures**: the needle's tube (`needle_radius_mm` plus each structure's
//!    clearance) meets no hard structure (mediastinum, airways, vessels >= 3 mm,
//!    bullae, ITA corridor, intercostal bundles, spinal canal, the user's organs at
//!    risk of any size). Distances come from an exact distance transform of each
//!    structure on its own grid (the CT's, or every `grid_step_mm` when finer),
//!    sampled trilinearly (accurate to a few tenths of a mm away from the surface).
//!    The automatic structures are not checked over the last `target_free_mm` before
//!    the target (the lesion itself, which the vessel filter may touch). A path that
//!    crosses only fissures is kept aside and used, flagged, when no path avoids every
//!    fissure;
//! 6. **robot**: the robot places the needle on it, collision-free, through the whole
//!    insertion ([`crate::reach::needle_configuration`]), checked for the best
//!    `max_robot_checks` candidates of steps 1-5. The entry is where the line meets the
//!    scene's skin mesh, the skin the session measures its depth against: planned and
//!    reached depths agree.
//!
//! Ranking (lower is better):
//! `cost = 20 * max(0, pleural crossings - 1) + 0.5 * aerated lung crossed (mm)
//!        + 0.1 * depth (mm) + 0.2 * skin incidence (deg) + 2 * max(0, 10 - bone
//!        clearance (mm)) + 1 * max(0, 20 - robot clearance (mm))
//!        + 30 * pneumothorax index + 30 * haemorrhage index + 20 * fissure crossed`
//! (the indices of [`crate::risk::RiskScore`]). The fixed angle limits of earlier
//! versions gave way to these factors: skin incidence is priced, not limited
//! (`max_incidence_deg` 90 by default). The best `k` are returned with their joint
//! configuration, every factor, and the cone of all feasible directions (axis = their
//! normalised mean, half-angle = the largest angle from it). When none is feasible the
//! error counts what ruled out the candidates, per constraint and per structure.

use crate::anatomy::names;
use crate::morph::distance_transform;
use crate::patient::Placement;
use crate::reach::{ReachFailure, ReachOptions, max_depth, needle_configuration};
use crate::risk::{RiskFactors, RiskScore, Rule};
use crate::segment::Segmentation;
use crate::volume::{Grid, Mask, Volume, trilinear};
use collision::phantom::StructureKind;
use collision::robot::PartId;
use collision::scene::Scene;
use kinematics::RobotModel;
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Settings of [`plan`].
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
    /// at least this, and the lesion's radius (see [`lesion_radius_mm`]) plus 3 mm,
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
}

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

/// Unit directions on a Fibonacci sphere with about `step_deg` spacing.
pub fn sphere_directions(step_deg: f64) -> Vec<Vector3<f64>> {
    let step = step_deg.to_radians();
    let n = ((4.0 * std::f64::consts::PI) / (step * step))
        .ceil()
        .max(8.0) as usize;
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).sqrt();
            let th = golden * i as f64;
            Vector3::new(r * th.cos(), r * th.sin(), z)
        })
        .collect()
}

/// Bone distance (mm) on an axis-aligned LPS grid around the target.
struct BoneField {
    grid: Grid,
    dist: Vec<f32>,
}

impl BoneField {
    fn new(bone: &Mask, centre: &Vector3<f64>, half: f64, step: f64) -> BoneField {
        let n = ((2.0 * half) / step).ceil() as usize + 1;
        let origin = centre - Vector3::repeat(half);
        let grid = Grid::axis_aligned([n, n, n], [step; 3], [origin.x, origin.y, origin.z]);
        let mut m = vec![0u8; grid.len()];
        m.par_iter_mut().enumerate().for_each(|(idx, v)| {
            let [i, j, k] = grid.ijk(idx);
            *v = bone.contains(&grid.to_lps(&Vector3::new(i as f64, j as f64, k as f64))) as u8;
        });
        let dist = distance_transform(&m, grid.dims, grid.spacing);
        BoneField { grid, dist }
    }

    fn at(&self, p: &Vector3<f64>) -> f64 {
        trilinear(&self.grid, &self.dist, &self.grid.to_ijk(p), f32::INFINITY) as f64
    }
}

/// The distance (mm) to one structure on a box around it, within reach of the target.
struct StructureField {
    name: String,
    rule: Rule,
    clearance: f64,
    automatic: bool,
    grid: Grid,
    dist: Vec<f32>,
}

impl StructureField {
    /// The field of `mask` on a box: the mask's voxels within `reach` (mm) of `centre`,
    /// grown by `margin`; `None` when no voxel is within reach. The box's grid is the
    /// CT's, every `f` voxels along an axis where the CT is finer than `step`; a box
    /// cell is set when any CT voxel in it is (conservative).
    fn distances(
        mask: &Mask,
        centre: &Vector3<f64>,
        reach: f64,
        margin: f64,
        step: f64,
        exclude_mm: f64,
    ) -> Option<(Grid, Vec<f32>)> {
        let excluded = |i: usize, j: usize, k: usize| {
            exclude_mm > 0.0
                && (mask
                    .grid
                    .to_lps(&Vector3::new(i as f64, j as f64, k as f64))
                    - centre)
                    .norm()
                    < exclude_mm
        };
        let g = &mask.grid;
        let [lo, hi] = {
            let r = g.index_ranges(
                &(centre - Vector3::repeat(reach)),
                &(centre + Vector3::repeat(reach)),
            );
            [
                [r[0].start, r[1].start, r[2].start],
                [r[0].end, r[1].end, r[2].end],
            ]
        };
        // The set voxels' box inside the reach.
        let (mut blo, mut bhi) = ([usize::MAX; 3], [0usize; 3]);
        for k in lo[2]..hi[2] {
            for j in lo[1]..hi[1] {
                let row = g.index(0, j, k);
                for i in lo[0]..hi[0] {
                    if mask.data[row + i] != 0 && !excluded(i, j, k) {
                        for (a, v) in [i, j, k].into_iter().enumerate() {
                            blo[a] = blo[a].min(v);
                            bhi[a] = bhi[a].max(v);
                        }
                    }
                }
            }
        }
        if blo[0] == usize::MAX {
            return None;
        }
        let f: [usize; 3] =
            std::array::from_fn(|a| ((step / g.spacing[a]).floor() as usize).max(1));
        let grow: [usize; 3] =
            std::array::from_fn(|a| (margin / g.spacing[a]).ceil() as usize + f[a]);
        let s0: [usize; 3] = std::array::from_fn(|a| blo[a].saturating_sub(grow[a]).max(lo[a]));
        let s1: [usize; 3] = std::array::from_fn(|a| (bhi[a] + grow[a] + 1).min(hi[a]));
        let dims: [usize; 3] = std::array::from_fn(|a| (s1[a] - s0[a]).div_ceil(f[a]).max(1));
        let sp: [f64; 3] = std::array::from_fn(|a| g.spacing[a] * f[a] as f64);
        // Cell c covers CT voxels s0 + c f .. s0 + c f + f - 1; its centre:
        let first = Vector3::from_fn(|a, _| s0[a] as f64 + (f[a] as f64 - 1.0) / 2.0);
        let grid = Grid {
            dims,
            spacing: sp,
            origin: g.to_lps(&first),
            direction: g.direction,
        };
        let mut m = vec![0u8; grid.len()];
        m.par_chunks_mut(dims[0] * dims[1])
            .enumerate()
            .for_each(|(ck, plane)| {
                for cj in 0..dims[1] {
                    for ci in 0..dims[0] {
                        let mut any = false;
                        'cell: for k in s0[2] + ck * f[2]..(s0[2] + (ck + 1) * f[2]).min(s1[2]) {
                            for j in s0[1] + cj * f[1]..(s0[1] + (cj + 1) * f[1]).min(s1[1]) {
                                let row = g.index(0, j, k);
                                for i in s0[0] + ci * f[0]..(s0[0] + (ci + 1) * f[0]).min(s1[0]) {
                                    if mask.data[row + i] != 0 && !excluded(i, j, k) {
                                        any = true;
                                        break 'cell;
                                    }
                                }
                            }
                        }
                        plane[cj * dims[0] + ci] = any as u8;
                    }
                }
            });
        let dist = distance_transform(&m, grid.dims, grid.spacing);
        Some((grid, dist))
    }

    fn at(&self, p: &Vector3<f64>) -> f64 {
        trilinear(&self.grid, &self.dist, &self.grid.to_ijk(p), f32::INFINITY) as f64
    }
}

#[derive(Clone)]
struct Candidate {
    d: Vector3<f64>,
    entry: Vector3<f64>,
    depth: f64,
    bone: f64,
    lung_mm: f64,
    crossings: usize,
    incidence: f64,
    tilt: f64,
    cost: f64,
    pleural_incidence: f64,
    emphysema_mm: f64,
    fissure: bool,
    clearances: BTreeMap<String, f64>,
    risk: RiskScore,
}

enum ImageCheck {
    Ok(Candidate),
    /// Image-feasible, but from below the patient as positioned.
    OtherSide(Candidate),
    Angle,
    TooDeep,
    NotVisible,
    BoneInTheWay,
    BoneTooClose,
    Structure(String),
}

/// Outward normal of the body at `p` from the mask's occupancy around it.
fn body_normal(body: &Mask, p: &Vector3<f64>, h: f64) -> Option<Vector3<f64>> {
    let mut g = Vector3::zeros();
    for a in -2i32..=2 {
        for b in -2i32..=2 {
            for c in -2i32..=2 {
                let o = Vector3::new(a as f64, b as f64, c as f64) * h;
                if body.contains(&(p + o)) {
                    g -= o;
                }
            }
        }
    }
    g.try_normalize(1e-9)
}

/// The image side of a planning problem: the scan, its segmentation, its placement in
/// the scene and the HU below which a voxel is padding (the field-of-view cut).
#[derive(Clone, Copy)]
pub struct PlanImage<'a> {
    /// The CT (HU).
    pub ct: &'a Volume,
    /// Its segmentation (body, lungs, bone, organs at risk).
    pub seg: &'a Segmentation,
    /// Where the scan is in the scene.
    pub placement: &'a Placement,
    /// HU below which a voxel is padding (`SegmentOptions::padding_below_hu`).
    pub padding_below_hu: f32,
}

impl<'a> PlanImage<'a> {
    /// The planning image of a CT patient.
    pub fn of(patient: &'a crate::patient::CtPatient) -> Self {
        Self {
            ct: &patient.volume,
            seg: &patient.segmentation,
            placement: &patient.placement,
            padding_below_hu: patient.padding_below_hu,
        }
    }
}

/// What the walk along one direction needs, fixed for a plan.
struct Walk<'a> {
    image: PlanImage<'a>,
    o: &'a PlanOptions,
    field: BoneField,
    target: Vector3<f64>,
    /// Planning grid step (mm).
    h: f64,
    /// Walking step (mm).
    ds: f64,
    depth_max_mm: f64,
    fields: Vec<StructureField>,
    /// Length before the target where the automatic structures are not checked (mm).
    target_free: f64,
    /// Half the CT's largest voxel spacing (mm): how far a mask's surface may lie
    /// beyond its voxel centres.
    half_voxel: f64,
}

impl Walk<'_> {
    /// Steps 1-5 of the module's list for direction `d`.
    fn check(&self, d: &Vector3<f64>) -> ImageCheck {
        let (seg, o, t, ds, h) = (self.image.seg, self.o, self.target, self.ds, self.h);
        let tilt = self
            .image
            .placement
            .dir_to_scene(d)
            .angle(&Vector3::y())
            .to_degrees();
        let (mut bone, mut lung_mm, mut crossings) = (f64::INFINITY, 0.0, 0usize);
        let mut near = vec![f64::INFINITY; self.fields.len()];
        let mut emphysema_mm = 0.0;
        let mut in_lung = seg.lungs.contains(&t);
        let mut pleura = None;
        let mut s = 0.0;
        let exit = loop {
            let p = t - d * s;
            if !seg.body.contains(&p) {
                break p;
            }
            bone = bone.min(self.field.at(&p));
            for (f, n) in self.fields.iter().zip(near.iter_mut()) {
                if f.automatic && s < self.target_free {
                    continue;
                }
                let v = f.at(&p);
                *n = n.min(v);
                if f.name == names::EMPHYSEMA && v < 10.0 {
                    emphysema_mm += ds;
                }
            }
            let l = seg.lungs.contains(&p);
            if l {
                lung_mm += ds;
            }
            // Walking outward: leaving the lung toward the skin is a pleural puncture
            // on the way in.
            if in_lung && !l {
                crossings += 1;
                pleura = Some(p);
            }
            in_lung = l;
            s += ds;
            if s > self.depth_max_mm + ds {
                return ImageCheck::TooDeep;
            }
        };
        if in_lung {
            crossings += 1;
            pleura = Some(exit);
        }
        let depth = (s - ds / 2.0).max(0.0);
        let ct = self.image.ct;
        let visible = ct.grid.nearest(&exit).is_some()
            && ct.sample(&exit, f32::NEG_INFINITY) >= self.image.padding_below_hu;
        if !visible {
            return ImageCheck::NotVisible;
        }
        let entry = t - d * depth;
        let incidence = body_normal(&seg.body, &entry, h)
            .map(|n| (-d).angle(&n).to_degrees())
            .unwrap_or(90.0);
        if incidence > o.max_incidence_deg {
            return ImageCheck::Angle;
        }
        if bone < h * 0.5 || seg.bone.contains(&entry) {
            return ImageCheck::BoneInTheWay;
        }
        if bone < o.min_bone_clearance_mm + self.half_voxel {
            return ImageCheck::BoneTooClose;
        }
        // The tube: radius plus clearance. Of several structures met, the one met
        // first from the skin in is named (the walk ran outward; rank by the closest
        // approach instead, which is what the count needs: one name per path).
        // Distances run to voxel centres; a structure's surface lies up to half a voxel
        // nearer.
        let r = o.needle_radius_mm + self.half_voxel;
        let mut fissure = false;
        let mut blocked: Option<(f64, &str)> = None;
        for (f, &n) in self.fields.iter().zip(&near) {
            if f.rule == Rule::Soft || n >= r + f.clearance {
                continue;
            }
            if f.rule == Rule::Fissure {
                fissure = true;
                continue;
            }
            let depth_in = n - r - f.clearance;
            if blocked.is_none_or(|(b, _)| depth_in < b) {
                blocked = Some((depth_in, &f.name));
            }
        }
        if let Some((_, name)) = blocked {
            return ImageCheck::Structure(name.to_string());
        }
        let pleural_incidence = pleura
            .and_then(|p| body_normal(&seg.lungs, &p, h))
            .map(|n| (-d).angle(&n).to_degrees())
            .unwrap_or(0.0);
        let dist_of = |name: &str| {
            self.fields
                .iter()
                .zip(&near)
                .find(|(f, _)| f.name == name)
                .map(|(f, n)| (n - r - f.clearance).max(0.0))
                .unwrap_or(f64::INFINITY)
        };
        let risk = RiskScore::of(&RiskFactors {
            lung_mm,
            pleural_crossings: crossings,
            fissures_crossed: fissure as usize,
            pleural_incidence_deg: pleural_incidence,
            emphysema_mm,
            small_vessel_mm: dist_of(names::VESSELS_SMALL),
            large_vessel_mm: dist_of(names::VESSELS_LARGE),
        });
        let cost = 20.0 * crossings.saturating_sub(1) as f64
            + 0.5 * lung_mm
            + 0.1 * depth
            + 0.2 * incidence
            + 2.0 * (10.0 - bone).max(0.0)
            + 30.0 * risk.pneumothorax
            + 30.0 * risk.haemorrhage
            + if fissure { 20.0 } else { 0.0 };
        let clearances = self
            .fields
            .iter()
            .zip(&near)
            .filter(|(_, n)| n.is_finite())
            .map(|(f, n)| (f.name.clone(), *n))
            .collect();
        let c = Candidate {
            d: *d,
            entry,
            depth,
            bone,
            lung_mm,
            crossings,
            incidence,
            tilt,
            cost,
            pleural_incidence,
            emphysema_mm,
            fissure,
            clearances,
            risk,
        };
        if tilt > o.max_tilt_deg {
            return ImageCheck::OtherSide(c);
        }
        ImageCheck::Ok(c)
    }
}

/// Refuses options out of range and targets the image rules out.
fn check_request(image: &PlanImage, t: &Vector3<f64>, o: &PlanOptions) -> Result<(), PlanError> {
    if !(o.direction_step_deg >= 0.5 && o.direction_step_deg <= 45.0) {
        return Err(PlanError::Option("direction_step_deg must be in [0.5, 45]"));
    }
    if !(o.grid_step_mm > 0.0 && o.min_bone_clearance_mm >= 0.0 && o.k > 0) {
        return Err(PlanError::Option(
            "grid_step_mm > 0, min_bone_clearance_mm >= 0, k > 0",
        ));
    }
    let ta = [t.x, t.y, t.z];
    let seg = image.seg;
    if image.ct.grid.nearest(t).is_none() {
        return Err(PlanError::TargetOutsideImage(ta));
    }
    if !seg.body.contains(t) {
        return Err(PlanError::TargetOutsideBody(ta));
    }
    if seg.bone.contains(t) {
        return Err(PlanError::TargetInBone(ta));
    }
    if let Some(r) = seg
        .organs_at_risk
        .iter()
        .find(|r| !r.automatic && r.mask.contains(t))
    {
        return Err(PlanError::TargetInOrganAtRisk(ta, r.name.clone()));
    }
    Ok(())
}

/// Step 6: the robot on an image-feasible candidate (IK, collisions, clearance).
fn robot_check(
    walk: &Walk,
    scene: &Scene,
    model: &RobotModel,
    c: &Candidate,
) -> Result<Plan, ReachFailure> {
    let (placement, o, t) = (walk.image.placement, walk.o, walk.target);
    let dir_s = placement.dir_to_scene(&c.d);
    // The entry on the scene's skin mesh (the skin the session measures against).
    let t_s = placement.to_scene(&t);
    let back = (c.depth + 30.0) * 1e-3;
    let start = t_s - dir_s * back;
    let (entry_s, depth_m) = match scene
        .path_hits(&start, &dir_s, back)
        .iter()
        .find(|h| h.kind == StructureKind::Skin)
        .and_then(|h| h.first_hit)
    {
        Some(s) => (start + dir_s * s, back - s),
        None => (placement.to_scene(&c.entry), c.depth * 1e-3),
    };
    let entry = placement.to_lps(&entry_s);
    let depth = depth_m * 1e3;
    let nc = needle_configuration(scene, model, &entry_s, &dir_s, depth_m, &o.reach)?;
    let q = nc.q_target();
    let clearance = [nc.q_pre, q]
        .iter()
        .map(|q| {
            scene
                .min_distance(q)
                .parts
                .iter()
                .filter(|p| p.part != PartId::Needle)
                .map(|p| p.distance)
                .fold(f64::INFINITY, f64::min)
        })
        .fold(f64::INFINITY, f64::min)
        * 1e3;
    let arr = |v: &kinematics::JointVector| std::array::from_fn(|i| v[i]);
    Ok(Plan {
        entry_lps_mm: [entry.x, entry.y, entry.z],
        target_lps_mm: [t.x, t.y, t.z],
        direction: [c.d.x, c.d.y, c.d.z],
        depth_mm: depth,
        bone_clearance_mm: c.bone,
        robot_clearance_mm: clearance,
        q: arr(&q),
        q_pre: arr(&nc.q_pre),
        lung_mm: c.lung_mm,
        pleural_crossings: c.crossings,
        incidence_deg: c.incidence,
        tilt_deg: c.tilt,
        cost: c.cost + (20.0 - clearance).max(0.0),
        nominal: placement.nominal,
        pleural_incidence_deg: c.pleural_incidence,
        emphysema_mm: c.emphysema_mm,
        crosses_fissure: c.fissure,
        clearances_mm: c.clearances.clone(),
        risk: c.risk.clone(),
    })
}

/// The cone of the feasible directions (axis: their normalised mean).
fn direction_cone(plans: &[Plan]) -> DirectionCone {
    let mean: Vector3<f64> = plans.iter().map(|p| Vector3::from(p.direction)).sum();
    let axis = mean
        .try_normalize(1e-12)
        .unwrap_or(Vector3::from(plans[0].direction));
    let half = plans
        .iter()
        .map(|p| Vector3::from(p.direction).angle(&axis).to_degrees())
        .fold(0.0, f64::max);
    DirectionCone {
        axis: [axis.x, axis.y, axis.z],
        half_angle_deg: half,
        directions: plans.len(),
    }
}

/// Plans needle paths to `target_lps_mm` on `image`. `scene` holds the CT patient at
/// the image's placement (see [`crate::patient`]); `model` is the robot's kinematic
/// model.
pub fn plan(
    image: &PlanImage,
    scene: &Scene,
    model: &RobotModel,
    target_lps_mm: &Vector3<f64>,
    o: &PlanOptions,
) -> Result<PlanResult, PlanError> {
    let t = *target_lps_mm;
    check_request(image, &t, o)?;
    let min_sp = image
        .ct
        .grid
        .spacing
        .iter()
        .cloned()
        .fold(f64::INFINITY, f64::min);
    let h = o.grid_step_mm.max(min_sp);
    let depth_max_mm = max_depth(model, &o.reach) * 1e3;
    let lesion = lesion_radius_mm(image.ct, &t);
    let walk = Walk {
        image: *image,
        o,
        field: BoneField::new(
            &image.seg.bone,
            &t,
            depth_max_mm + o.min_bone_clearance_mm + 2.0 * h,
            h,
        ),
        target: t,
        h,
        ds: h.min(min_sp) / 2.0,
        depth_max_mm,
        fields: structure_fields(image.seg, &t, depth_max_mm, o, h, lesion + 3.0),
        target_free: o.target_free_mm.max(lesion + 3.0),
        half_voxel: image.ct.grid.spacing.iter().cloned().fold(0.0, f64::max) / 2.0,
    };
    let dirs = sphere_directions(o.direction_step_deg);
    let checks: Vec<ImageCheck> = dirs.par_iter().map(|d| walk.check(d)).collect();
    let mut rej = Rejections::default();
    let (mut cands, mut fissure_only, mut other_side) = (Vec::new(), Vec::new(), Vec::new());
    for c in checks {
        match c {
            ImageCheck::Ok(c) if c.fissure => fissure_only.push(c),
            ImageCheck::Ok(c) => cands.push(c),
            ImageCheck::OtherSide(c) => {
                rej.angle += 1;
                other_side.push(c);
            }
            ImageCheck::Angle => rej.angle += 1,
            ImageCheck::TooDeep => rej.too_deep += 1,
            ImageCheck::NotVisible => rej.entry_not_visible += 1,
            ImageCheck::BoneInTheWay => rej.bone_in_the_way += 1,
            ImageCheck::BoneTooClose => rej.bone_too_close += 1,
            ImageCheck::Structure(name) => {
                rej.organ_at_risk += 1;
                *rej.structures.entry(name).or_default() += 1;
            }
        }
    }
    // A fissure is crossed only when no path avoids every fissure.
    if cands.is_empty() {
        cands = fissure_only;
    } else {
        rej.fissure_only = fissure_only.len();
    }
    cands.sort_by(|a, b| a.cost.total_cmp(&b.cost));
    let best_here = cands.first().map(|c| c.cost);
    if cands.len() > o.max_robot_checks {
        rej.not_checked = cands.len() - o.max_robot_checks;
        cands.truncate(o.max_robot_checks);
    }
    let robot: Vec<Result<Plan, ReachFailure>> = cands
        .par_iter()
        .map(|c| robot_check(&walk, scene, model, c))
        .collect();
    let mut plans = Vec::new();
    for r in robot {
        match r {
            Ok(p) => plans.push(p),
            Err(ReachFailure::TooDeep) => rej.too_deep += 1,
            Err(ReachFailure::OutOfReach) => rej.out_of_reach += 1,
            Err(ReachFailure::Collides) => rej.robot_collides += 1,
        }
    }
    let other_position = other_side
        .iter()
        .filter(|c| !c.fissure)
        .min_by(|a, b| a.cost.total_cmp(&b.cost))
        .filter(|c| plans.is_empty() || best_here.is_none_or(|b| c.cost < b - 5.0))
        .map(|c| OtherPosition {
            position: position_for(&c.d).to_string(),
            cost: c.cost,
            entry_lps_mm: [c.entry.x, c.entry.y, c.entry.z],
            depth_mm: c.depth,
        });
    if plans.is_empty() {
        return Err(PlanError::NoFeasiblePath {
            candidates: dirs.len(),
            rejected: Box::new(rej),
            other_position: other_position.map(Box::new),
        });
    }
    let cone = direction_cone(&plans);
    plans.sort_by(|a, b| a.cost.total_cmp(&b.cost));
    plans.truncate(o.k);
    Ok(PlanResult {
        target_lps_mm: [t.x, t.y, t.z],
        plans,
        cone,
        candidates: dirs.len(),
        rejected: rej,
        nominal: image.placement.nominal,
        needle_radius_mm: o.needle_radius_mm,
        organs_at_risk: image
            .seg
            .organs_at_risk
            .iter()
            .map(|r| StructureInfo {
                name: r.name.clone(),
                rule: r.rule,
                clearance_mm: r.clearance_mm,
                voxels: r.mask.count(),
                automatic: r.automatic,
            })
            .collect(),
        other_position,
    })
}

/// The position whose upward side is the side a needle direction (LPS, into the
/// patient) enters from.
fn position_for(d: &Vector3<f64>) -> &'static str {
    let side = -d;
    let sides = [
        (-Vector3::y(), "supine"),
        (Vector3::y(), "prone"),
        (Vector3::x(), "right-decubitus (left side up)"),
        (-Vector3::x(), "left-decubitus (right side up)"),
    ];
    sides
        .iter()
        .max_by(|a, b| side.dot(&a.0).total_cmp(&side.dot(&b.0)))
        .map(|s| s.1)
        .unwrap_or("supine")
}

/// The radius (mm) of the soft-tissue lesion around a target: the smallest radius at
/// which less than half of a sphere about the target (200 directions, steps of 0.5 mm,
/// up to 30 mm) is brighter than -400 HU; 0 when the target is not in soft tissue.
/// Vessels that leave the lesion cover a small part of each sphere and do not count.
pub fn lesion_radius_mm(ct: &Volume, t: &Vector3<f64>) -> f64 {
    let dirs = sphere_directions(14.0);
    let mut r = 0.0;
    while r < 30.0 {
        let next = r + 0.5;
        let bright = dirs
            .iter()
            .filter(|d| ct.sample(&(t + *d * next), -1000.0) > -400.0)
            .count();
        if 2 * bright < dirs.len() {
            break;
        }
        r = next;
    }
    r
}

/// The distance fields of the structures within reach of the target.
fn structure_fields(
    seg: &Segmentation,
    t: &Vector3<f64>,
    depth_max_mm: f64,
    o: &PlanOptions,
    h: f64,
    lesion_mm: f64,
) -> Vec<StructureField> {
    seg.organs_at_risk
        .par_iter()
        .filter_map(|r| {
            let margin = o.needle_radius_mm + r.clearance_mm + 12.0;
            // The automatic structures' voxels in the lesion are the lesion.
            let exclude = if r.automatic { lesion_mm } else { 0.0 };
            let (grid, dist) =
                StructureField::distances(&r.mask, t, depth_max_mm + margin, margin, h, exclude)?;
            Some(StructureField {
                name: r.name.clone(),
                rule: r.rule,
                clearance: r.clearance_mm,
                automatic: r.automatic,
                grid,
                dist,
            })
        })
        .collect()
}
