//! Needle planning on the image.
//!
//! For a target (LPS mm) the planner tries needle directions `d` (entry -> target) on
//! a Fibonacci sphere of about `direction_step_deg` spacing. For each it walks from the
//! target back along `-d` through the segmented body (steps of half the planning grid)
//! to the skin, and keeps the path when:
//!
//! 1. **angle**: `d` is within `max_tilt_deg` of the scene's posterior axis (the patient
//!    lies on the table; the robot comes from above) and within `max_incidence_deg` of
//!    the inward skin normal at the entry;
//! 2. **depth**: the skin is reached within the needle's travel
//!    ([`crate::reach::max_depth`]);
//! 3. **visible skin**: the first point outside the body is inside the image and is
//!    not padding (the skin there is real, not the field-of-view cut);
//! 4. **bone**: the path crosses no bone and keeps `min_bone_clearance_mm` from it
//!    (exact Euclidean distance transform of the bone mask on a grid of
//!    `grid_step_mm` around the target);
//! 5. **organs at risk**: the path crosses no organ-at-risk label
//!    ([`Segmentation::organs_at_risk`]);
//! 6. **robot**: the robot places the needle on it, collision-free, through the whole
//!    insertion ([`crate::reach::needle_configuration`]), checked for the best
//!    `max_robot_checks` candidates of steps 1-5.
//!
//! Ranking (lower is better):
//! `cost = 20 * max(0, pleural crossings - 1) + 0.5 * aerated lung crossed (mm)
//!        + 0.1 * depth (mm) + 0.2 * incidence (deg) + 2 * max(0, 10 - bone clearance (mm))
//!        + 1 * max(0, 20 - robot clearance (mm))`.
//! The best `k` are returned with their joint configuration, and the cone of all
//! feasible directions (axis = their normalised mean, half-angle = the largest angle
//! from it). When none is feasible the error counts what ruled out the candidates.

use crate::morph::distance_transform;
use crate::patient::Placement;
use crate::reach::{ReachFailure, ReachOptions, max_depth, needle_configuration};
use crate::segment::Segmentation;
use crate::volume::{Grid, Mask, Volume, trilinear};
use collision::robot::PartId;
use collision::scene::Scene;
use kinematics::RobotModel;
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Settings of [`plan`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PlanOptions {
    /// Number of plans returned. Default 5.
    pub k: usize,
    /// Spacing of the candidate directions (deg). Default 2.5 (an intercostal space of
    /// 14 mm seen from 6 cm is about 6 deg wide after the clearances).
    pub direction_step_deg: f64,
    /// Largest angle between the needle and the posterior axis (deg). Default 70.
    pub max_tilt_deg: f64,
    /// Largest angle between the needle and the inward skin normal (deg). Default 60.
    pub max_incidence_deg: f64,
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
            max_tilt_deg: 70.0,
            max_incidence_deg: 60.0,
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
    /// Outside the angle limits (tilt or skin incidence).
    pub angle: usize,
    /// Skin farther than the needle's travel.
    pub too_deep: usize,
    /// Entry on the field-of-view cut or outside the image.
    pub entry_not_visible: usize,
    /// The path crosses bone.
    pub bone_in_the_way: usize,
    /// The path passes closer to bone than the clearance.
    pub bone_too_close: usize,
    /// The path crosses an organ at risk.
    #[serde(default)]
    pub organ_at_risk: usize,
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
            "angle limits {}, too deep {}, entry not on visible skin {}, bone in the way {}, bone closer than the clearance {}, organ at risk in the way {}, out of reach {}, robot collides {}, not checked {}",
            self.angle,
            self.too_deep,
            self.entry_not_visible,
            self.bone_in_the_way,
            self.bone_too_close,
            self.organ_at_risk,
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
    #[error("no feasible needle path among {candidates} directions: {rejected}")]
    NoFeasiblePath {
        /// Directions tried.
        candidates: usize,
        /// What ruled them out.
        rejected: Rejections,
    },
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

#[derive(Clone, Copy)]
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
}

enum ImageCheck {
    Ok(Candidate),
    Angle,
    TooDeep,
    NotVisible,
    BoneInTheWay,
    BoneTooClose,
    OrganAtRisk,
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
        if tilt > o.max_tilt_deg {
            return ImageCheck::Angle;
        }
        let (mut bone, mut lung_mm, mut crossings) = (f64::INFINITY, 0.0, 0usize);
        let mut organ = false;
        let mut in_lung = seg.lungs.contains(&t);
        let mut s = 0.0;
        let exit = loop {
            let p = t - d * s;
            if !seg.body.contains(&p) {
                break p;
            }
            bone = bone.min(self.field.at(&p));
            organ = organ || seg.organs_at_risk.iter().any(|(_, m)| m.contains(&p));
            let l = seg.lungs.contains(&p);
            if l {
                lung_mm += ds;
            }
            // Walking outward: leaving the lung toward the skin is a pleural puncture
            // on the way in.
            if in_lung && !l {
                crossings += 1;
            }
            in_lung = l;
            s += ds;
            if s > self.depth_max_mm + ds {
                return ImageCheck::TooDeep;
            }
        };
        if in_lung {
            crossings += 1;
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
        if bone < o.min_bone_clearance_mm {
            return ImageCheck::BoneTooClose;
        }
        if organ {
            return ImageCheck::OrganAtRisk;
        }
        let cost = 20.0 * crossings.saturating_sub(1) as f64
            + 0.5 * lung_mm
            + 0.1 * depth
            + 0.2 * incidence
            + 2.0 * (10.0 - bone).max(0.0);
        ImageCheck::Ok(Candidate {
            d: *d,
            entry,
            depth,
            bone,
            lung_mm,
            crossings,
            incidence,
            tilt,
            cost,
        })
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
    if let Some((name, _)) = seg.organs_at_risk.iter().find(|(_, m)| m.contains(t)) {
        return Err(PlanError::TargetInOrganAtRisk(ta, name.clone()));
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
    let entry_s = placement.to_scene(&c.entry);
    let dir_s = placement.dir_to_scene(&c.d);
    let nc = needle_configuration(scene, model, &entry_s, &dir_s, c.depth * 1e-3, &o.reach)?;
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
        entry_lps_mm: [c.entry.x, c.entry.y, c.entry.z],
        target_lps_mm: [t.x, t.y, t.z],
        direction: [c.d.x, c.d.y, c.d.z],
        depth_mm: c.depth,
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
    };
    let dirs = sphere_directions(o.direction_step_deg);
    let checks: Vec<ImageCheck> = dirs.par_iter().map(|d| walk.check(d)).collect();
    let mut rej = Rejections::default();
    let mut cands = Vec::new();
    for c in checks {
        match c {
            ImageCheck::Ok(c) => cands.push(c),
            ImageCheck::Angle => rej.angle += 1,
            ImageCheck::TooDeep => rej.too_deep += 1,
            ImageCheck::NotVisible => rej.entry_not_visible += 1,
            ImageCheck::BoneInTheWay => rej.bone_in_the_way += 1,
            ImageCheck::BoneTooClose => rej.bone_too_close += 1,
            ImageCheck::OrganAtRisk => rej.organ_at_risk += 1,
        }
    }
    cands.sort_by(|a, b| a.cost.total_cmp(&b.cost));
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
    if plans.is_empty() {
        return Err(PlanError::NoFeasiblePath {
            candidates: dirs.len(),
            rejected: rej,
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
    })
}
