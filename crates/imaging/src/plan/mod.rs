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

mod fields;
mod types;

pub use types::{
    DirectionCone, NO_HEADROOM_COST, OtherPosition, Plan, PlanError, PlanOptions, PlanResult,
    Rejections, StructureInfo,
};

use crate::anatomy::names;
use crate::patient::Placement;
use crate::reach::{ReachFailure, max_depth, needle_configuration};
use crate::risk::{RiskFactors, RiskScore, Rule};
use crate::segment::Segmentation;
use crate::volume::{Mask, Volume};
use collision::phantom::StructureKind;
use collision::robot::PartId;
use collision::scene::Scene;
use fields::{BoneField, StructureField, structure_fields};
use kinematics::RobotModel;
use nalgebra::Vector3;
use rayon::prelude::*;
use std::collections::BTreeMap;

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
        cost: c.cost
            + (20.0 - clearance).max(0.0)
            + if nc.headroom { 0.0 } else { NO_HEADROOM_COST },
        nominal: placement.nominal,
        pleural_incidence_deg: c.pleural_incidence,
        emphysema_mm: c.emphysema_mm,
        crosses_fissure: c.fissure,
        clearances_mm: c.clearances.clone(),
        risk: c.risk.clone(),
        joint_headroom: nc.headroom,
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
