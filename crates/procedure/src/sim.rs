//! The simulated patient and robot: where the needle really goes.
//!
//! Everything here is the simulator's truth; the host sees it only through the check
//! scans the scanner sends over DICOM. The error sources, all drawn from one seed:
//!
//! - **Registration error**: the robot-to-CT registration the host uses is off by a rigid
//!   transform (rotation about the planned entry, translation), so a commanded guide pose
//!   lands elsewhere in the patient.
//! - **The robot**: by default the calibrated twin places the guide ([`crate::robot`]:
//!   DH errors, backlash, pretension, friction, sag, tube bending, quantisation); with
//!   [`ErrorModel::twin`] off, drawn offsets stand in for it: the guide yields under the
//!   insertion load (a constant lateral offset and tilt for a procedure) and each re-aim
//!   adds a backlash offset drawn anew. Either way the insertion load shortens the depth
//!   (a drawn shortfall).
//! - **Needle deflection**: a bevel tip bends the needle's path with a constant curvature
//!   toward the bevel side (a circular arc per insertion).
//! - **Steering in tissue**: a re-aim of the guide with the needle in the body turns the
//!   tip direction only by a share (the steering efficiency) of the commanded angle.
//! - **Target displacement**: the approaching tip pushes the nodule along the needle, up
//!   to a drawn amplitude, from 10 mm before its surface to contact.

use crate::scanner::{MetalSegment, polyline};
use kinematics::rng::SplitMix64;
use nalgebra::{Isometry3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Outer radius of the simulated needle (mm): 18 G, 1.27 mm outer diameter.
pub const NEEDLE_RADIUS_MM: f64 = 0.635;
/// Length of needle shaft drawn outside the skin (mm): up to the guide.
pub const SHAFT_OUTSIDE_MM: f64 = 40.0;
/// Integration step of the needle's path (mm).
const STEP_MM: f64 = 0.5;

/// Magnitudes of the error sources (standard deviations unless said).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ErrorModel {
    /// The calibrated twin places the guide (default); off: the drawn compliance and
    /// backlash below stand in for it.
    #[serde(default = "default_twin")]
    pub twin: bool,
    /// Registration translation, per axis (mm).
    pub registration_mm: f64,
    /// Registration rotation, per axis (deg).
    pub registration_deg: f64,
    /// Guide compliance: lateral offset, per axis perpendicular to the needle (mm; drawn
    /// robot only).
    pub compliance_mm: f64,
    /// Guide compliance: tilt, per axis (deg; drawn robot only).
    pub compliance_deg: f64,
    /// Depth shortfall under the insertion load: mean (mm).
    pub depth_shortfall_mm: f64,
    /// Backlash after each re-aim, lateral per axis (mm; drawn robot only).
    pub backlash_mm: f64,
    /// Needle path curvature: mean of its magnitude (1/m).
    pub curvature_per_m: f64,
    /// Needle path curvature: spread (1/m).
    pub curvature_sd_per_m: f64,
    /// Steering efficiency of a re-aim with the needle in tissue: mean (share of the angle).
    pub steering_efficiency: f64,
    /// Steering efficiency: spread.
    pub steering_sd: f64,
    /// Nodule push by the needle at contact: mean (mm).
    pub target_push_mm: f64,
    /// Nodule push: spread (mm).
    pub target_push_sd_mm: f64,
}

fn default_twin() -> bool {
    true
}

impl Default for ErrorModel {
    fn default() -> Self {
        Self {
            twin: true,
            registration_mm: 0.8,
            registration_deg: 0.4,
            compliance_mm: 0.3,
            compliance_deg: 0.3,
            depth_shortfall_mm: 0.4,
            backlash_mm: 0.1,
            curvature_per_m: 0.5,
            curvature_sd_per_m: 0.2,
            steering_efficiency: 0.65,
            steering_sd: 0.1,
            target_push_mm: 0.8,
            target_push_sd_mm: 0.3,
        }
    }
}

/// The rigid transform `p -> rotation (p - pivot) + pivot + translation` (CT frame, mm).
pub fn about(
    pivot: &Vector3<f64>,
    rotation: Rotation3<f64>,
    translation: Vector3<f64>,
) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(pivot + translation - rotation * pivot),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

fn small_rotation(rng: &mut SplitMix64, sd_deg: f64) -> Rotation3<f64> {
    let v = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sd_deg.to_radians();
    Rotation3::new(v)
}

/// Two unit vectors perpendicular to `d` and to each other.
pub fn perpendiculars(d: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let a = if d.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let b1 = d.cross(&a).normalize();
    (b1, d.cross(&b1))
}

/// The errors of one procedure, drawn from a seed.
#[derive(Clone, Debug)]
pub struct Draw {
    /// Registration error: true pose = this applied to the pose the host commands.
    pub registration: Isometry3<f64>,
    /// Compliance offset (mm, perpendicular to the needle) and tilt.
    pub compliance_offset: Vector3<f64>,
    /// Compliance tilt.
    pub compliance_tilt: Rotation3<f64>,
    /// Path curvature (1/mm).
    pub curvature: f64,
    /// Bevel side: angle about the needle axis (rad).
    pub bevel_angle: f64,
    /// Steering efficiency of re-aims in tissue.
    pub steering: f64,
    /// Nodule push at contact (mm).
    pub push_mm: f64,
    rng: SplitMix64,
}

impl Draw {
    /// The errors of procedure `seed`, with the planned entry as the registration pivot.
    pub fn new(m: &ErrorModel, seed: u64, entry: &Vector3<f64>, dir: &Vector3<f64>) -> Self {
        let mut rng = SplitMix64::new(seed ^ 0x05EE_D0FC_7B07_u64);
        let rot = small_rotation(&mut rng, m.registration_deg);
        let tr = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * m.registration_mm;
        let registration = about(entry, rot, tr);
        let (b1, b2) = perpendiculars(dir);
        let compliance_offset = (b1 * rng.normal() + b2 * rng.normal()) * m.compliance_mm;
        let compliance_tilt = small_rotation(&mut rng, m.compliance_deg);
        let curvature = (m.curvature_per_m + rng.normal() * m.curvature_sd_per_m).max(0.0) * 1e-3;
        let bevel_angle = rng.next_f64() * std::f64::consts::TAU;
        let steering = (m.steering_efficiency + rng.normal() * m.steering_sd).clamp(0.2, 1.0);
        let push_mm = (m.target_push_mm + rng.normal() * m.target_push_sd_mm).max(0.0);
        Self {
            registration,
            compliance_offset,
            compliance_tilt,
            curvature,
            bevel_angle,
            steering,
            push_mm,
            rng,
        }
    }

    /// A fresh backlash offset (mm) perpendicular to `dir`.
    pub fn backlash(&mut self, m: &ErrorModel, dir: &Vector3<f64>) -> Vector3<f64> {
        let (b1, b2) = perpendiculars(dir);
        (b1 * self.rng.normal() + b2 * self.rng.normal()) * m.backlash_mm
    }
}

/// The guide's pose: the line the needle leaves it on (a point on the skin side, unit
/// direction into the body).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct GuidePose {
    /// The point the needle would cross the skin at (LPS mm).
    pub entry: [f64; 3],
    /// Unit direction into the body.
    pub dir: [f64; 3],
}

/// The needle in the patient: its path from the skin hole to the tip.
#[derive(Clone, Debug)]
pub struct NeedleTruth {
    /// Path points from the skin hole to the tip (mm), STEP_MM apart.
    pub path: Vec<Vector3<f64>>,
    /// Direction of the tip.
    pub tip_dir: Vector3<f64>,
    /// Unit bevel side (perpendicular to the tip direction).
    pub bevel: Vector3<f64>,
    /// Direction of the shaft outside the body (from the guide into the skin).
    pub shaft_dir: Vector3<f64>,
}

impl NeedleTruth {
    /// The needle at the skin, along the true guide line.
    pub fn at_skin(entry: Vector3<f64>, dir: Vector3<f64>, bevel_angle: f64) -> Self {
        let (b1, b2) = perpendiculars(&dir);
        Self {
            path: vec![entry],
            tip_dir: dir,
            bevel: b1 * bevel_angle.cos() + b2 * bevel_angle.sin(),
            shaft_dir: dir,
        }
    }

    /// The tip (mm).
    pub fn tip(&self) -> Vector3<f64> {
        self.path[self.path.len() - 1]
    }

    /// Depth inserted past the skin (mm, along the path).
    pub fn depth(&self) -> f64 {
        (self.path.len() - 1) as f64 * STEP_MM
    }

    /// Advances the tip by `mm` along an arc of `curvature` (1/mm) toward the bevel.
    pub fn insert(&mut self, mm: f64, curvature: f64) {
        let n = (mm / STEP_MM).round().max(0.0) as usize;
        for _ in 0..n {
            let d = self.tip_dir;
            // Keep the bevel perpendicular to the direction as it turns.
            let b = (self.bevel - d * self.bevel.dot(&d)).normalize();
            self.tip_dir = (d + b * (curvature * STEP_MM)).normalize();
            self.bevel = (b - self.tip_dir * b.dot(&self.tip_dir)).normalize();
            let t = self.tip();
            self.path.push(t + self.tip_dir * STEP_MM);
        }
    }

    /// Pulls back to `depth` mm (no further than the skin).
    pub fn retract_to(&mut self, depth: f64) {
        let keep = ((depth / STEP_MM).round().max(0.0) as usize + 1).min(self.path.len());
        self.path.truncate(keep);
        if self.path.len() >= 2 {
            let n = self.path.len();
            self.tip_dir = (self.path[n - 1] - self.path[n - 2]).normalize();
        } else {
            self.tip_dir = self.shaft_dir;
        }
    }

    /// Turns the tip by `r` (the share tissue lets through of a re-aim), and the shaft
    /// outside with the guide by `guide`.
    pub fn steer(&mut self, r: &Rotation3<f64>, guide: &Rotation3<f64>) {
        self.tip_dir = (r * self.tip_dir).normalize();
        self.bevel = r * self.bevel;
        self.shaft_dir = (guide * self.shaft_dir).normalize();
    }

    /// Replaces the path in the body with a straight one along `dir` from the skin hole
    /// (after a retraction the short retained part follows the re-aimed guide).
    pub fn realign(&mut self, dir: Vector3<f64>) {
        let e = self.path[0];
        let d = self.depth();
        let n = self.path.len();
        self.path.clear();
        for i in 0..n {
            self.path.push(e + dir * (i as f64 * STEP_MM));
        }
        let (b1, _) = perpendiculars(&dir);
        let b = (self.bevel - dir * self.bevel.dot(&dir))
            .try_normalize(1e-9)
            .unwrap_or(b1);
        self.bevel = b;
        self.tip_dir = dir;
        self.shaft_dir = dir;
        debug_assert!((self.depth() - d).abs() < 1e-9);
    }

    /// Shifts the path beyond `depth` mm by `offset`, ramped from nothing at `depth` to
    /// all of it at the tip (the part last inserted, into tissue that stood elsewhere).
    pub fn shift_from(&mut self, depth: f64, offset: &Vector3<f64>) {
        let i0 = ((depth / STEP_MM).round().max(0.0) as usize).min(self.path.len() - 1);
        let n = self.path.len() - 1;
        if n <= i0 {
            return;
        }
        for (i, p) in self.path.iter_mut().enumerate().skip(i0 + 1) {
            *p += offset * ((i - i0) as f64 / (n - i0) as f64);
        }
        // The tip keeps its direction: the tissue it entered stood aside, it did not turn.
    }

    /// The needle as metal for the scanner: the shaft outside, then the path.
    pub fn metal(&self) -> Vec<MetalSegment> {
        let mut pts = vec![self.path[0] - self.shaft_dir * SHAFT_OUTSIDE_MM];
        // Every fourth point is enough for the arc (2 mm chords).
        pts.extend(self.path.iter().step_by(4).copied());
        if self.path.len() % 4 != 1 {
            pts.push(self.tip());
        }
        polyline(&pts, NEEDLE_RADIUS_MM)
    }
}

/// The nodule's centre pushed by a tip at `tip` moving along `dir`.
pub fn pushed_target(
    target: &Vector3<f64>,
    radius_mm: f64,
    push_mm: f64,
    tip: &Vector3<f64>,
    dir: &Vector3<f64>,
) -> Vector3<f64> {
    let gap = (tip - target).norm() - radius_mm;
    let s = (1.0 - gap / 10.0).clamp(0.0, 1.0);
    target + dir * (push_mm * s)
}

/// A rotation taking unit `a` to unit `b` (the shortest).
pub fn rotation_between(a: &Vector3<f64>, b: &Vector3<f64>) -> Rotation3<f64> {
    let axis = a.cross(b);
    let s = axis.norm();
    if s < 1e-12 {
        return Rotation3::identity();
    }
    Rotation3::from_axis_angle(&Unit::new_normalize(axis), s.atan2(a.dot(b)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_arc_deflects_as_its_curvature_says() {
        let mut n = NeedleTruth::at_skin(Vector3::zeros(), Vector3::z(), 0.0);
        let k = 0.5e-3; // 0.5 / m
        n.insert(80.0, k);
        // Deflection of a circular arc, small angle: k s^2 / 2 = 1.6 mm.
        let lateral = n.tip().xy().norm();
        assert!((lateral - 1.6).abs() < 0.05, "{lateral}");
        assert!((n.depth() - 80.0).abs() < 1e-9);
        n.retract_to(30.0);
        assert!((n.depth() - 30.0).abs() < 1e-9);
        n.realign(Vector3::y());
        assert!((n.tip() - Vector3::new(0.0, 30.0, 0.0)).norm() < 1e-9);
    }

    #[test]
    fn draws_are_reproducible() {
        let m = ErrorModel::default();
        let (e, d) = (Vector3::new(1.0, 2.0, 3.0), Vector3::z());
        let (a, b) = (Draw::new(&m, 5, &e, &d), Draw::new(&m, 5, &e, &d));
        assert_eq!(a.registration, b.registration);
        assert_eq!(a.curvature, b.curvature);
        assert_ne!(a.registration, Draw::new(&m, 6, &e, &d).registration);
    }
}
