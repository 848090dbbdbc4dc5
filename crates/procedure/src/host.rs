//! The host's side of the loop: from a check scan to a decision.
//!
//! After each check scan the host has the needle it found (tip, axis at the tip, skin
//! entry, shaft axis, curvature) and the nodule where it now is. It compares them with
//! the plan and with where it believes the tip is, updates its robot-to-CT correction from
//! the needle (the needle is a fiducial: its shaft is the guide's real line), and decides:
//!
//! - **continue** when the predicted miss at the target (the tip carried on along its
//!   axis and its measured curvature for the remaining depth) is small;
//! - **adjust**: a small re-aim of the guide before the next step (the commanded angle
//!   is the needed tip turn over the expected steering efficiency of tissue);
//! - **retract and re-insert** to a shallow depth on a corrected line through the same
//!   skin hole, aimed so that the needle's measured curvature carries it onto the target;
//! - **done** after a confirmation scan within the acceptance distance (or when the
//!   re-insertions allowed are spent).

use crate::sim::{about, rotation_between};
use imaging::needle::NeedleDetection;
use imaging::volume::Volume;
use nalgebra::{Isometry3, Point3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// The host's decision rules.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Policy {
    /// Intermediate check scans, as shares of the planned depth (the final depth always
    /// gets a confirmation scan).
    pub checkpoints: Vec<f64>,
    /// Continue without change below this predicted miss (mm).
    pub continue_below_mm: f64,
    /// Largest predicted miss corrected by a re-aim (mm); beyond it, re-insert.
    pub max_adjust_mm: f64,
    /// Smallest remaining depth a re-aim is worth (mm).
    pub min_adjust_depth_mm: f64,
    /// Confirmation: a tip within this distance of the target is accepted (mm).
    pub accept_mm: f64,
    /// Depth the needle is pulled back to before a re-insertion (mm).
    pub retract_depth_mm: f64,
    /// Re-insertions allowed.
    pub max_reinsertions: usize,
    /// Expected steering efficiency of a re-aim in tissue.
    pub steering_estimate: f64,
    /// Largest guide re-aim commanded in tissue (deg).
    pub max_reaim_deg: f64,
    /// Whether corrections are made (false: check scans observed only).
    pub correct: bool,
}

impl Default for Policy {
    fn default() -> Self {
        Self {
            checkpoints: vec![0.6],
            continue_below_mm: 0.8,
            max_adjust_mm: 6.0,
            min_adjust_depth_mm: 15.0,
            accept_mm: 2.0,
            retract_depth_mm: 15.0,
            max_reinsertions: 2,
            steering_estimate: 0.65,
            max_reaim_deg: 7.8,
            correct: true,
        }
    }
}

/// A needle line: a point and a unit direction (LPS mm).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct Line {
    /// The skin point.
    pub entry: [f64; 3],
    /// Unit direction into the body.
    pub dir: [f64; 3],
}

impl Line {
    /// From vectors.
    pub fn new(e: Vector3<f64>, d: Vector3<f64>) -> Self {
        Self {
            entry: e.into(),
            dir: d.normalize().into(),
        }
    }

    /// The entry as a vector.
    pub fn e(&self) -> Vector3<f64> {
        Vector3::from(self.entry)
    }

    /// The direction as a vector.
    pub fn d(&self) -> Vector3<f64> {
        Vector3::from(self.dir)
    }

    /// The line moved by `t`.
    pub fn moved(&self, t: &Isometry3<f64>) -> Self {
        Self::new((t * Point3::from(self.e())).coords, t.rotation * self.d())
    }

    /// Distance of `p` from the line (mm).
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        let v = p - self.e();
        (v - self.d() * v.dot(&self.d())).norm()
    }
}

/// How far the needle is from where it should be, after one check scan.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Deviation {
    /// Distance of the found tip from the planned line (mm).
    pub lateral_offset_mm: f64,
    /// Angle of the found tip axis to the planned direction (deg).
    pub angle_deg: f64,
    /// Distance of the found tip from where the host believed it was (mm).
    pub tip_vs_belief_mm: f64,
    /// Depth still to go along the tip axis to the target (mm; negative: past it).
    pub remaining_mm: f64,
    /// Distance from the target of the tip carried on along its axis and curvature for
    /// the remaining depth (mm); at the final depth, the tip's distance to the target.
    pub predicted_miss_mm: f64,
    /// How far the nodule moved from its planned place (mm).
    pub target_shift_mm: f64,
}

/// What the host does after a check scan.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "action", rename_all = "snake_case")]
pub enum Decision {
    /// Go on to the next checkpoint unchanged.
    Continue,
    /// Re-aim the guide by `angle_deg` before the next step.
    Adjust {
        /// Guide re-aim commanded (deg).
        angle_deg: f64,
    },
    /// Pull back to `to_depth_mm` and re-insert on a corrected line.
    RetractReinsert {
        /// Depth pulled back to (mm).
        to_depth_mm: f64,
        /// Angle between the old and the new line (deg).
        angle_deg: f64,
    },
    /// Observed only (corrections off).
    Observe,
    /// Finished: the confirmation scan was accepted (or re-insertions are spent).
    Done {
        /// Whether the tip was within the acceptance distance.
        accepted: bool,
    },
}

impl std::fmt::Display for Decision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Decision::Continue => write!(f, "continue"),
            Decision::Adjust { angle_deg } => write!(f, "adjust (re-aim {angle_deg:.1} deg)"),
            Decision::RetractReinsert {
                to_depth_mm,
                angle_deg,
            } => write!(
                f,
                "retract to {to_depth_mm:.0} mm and re-insert ({angle_deg:.1} deg)"
            ),
            Decision::Observe => write!(f, "observe"),
            Decision::Done { accepted: true } => write!(f, "done"),
            Decision::Done { accepted: false } => write!(f, "done (outside acceptance)"),
        }
    }
}

/// The host's knowledge: the plan, its correction of the registration, the command.
#[derive(Clone, Debug)]
pub struct Host {
    /// The planned line (entry, direction) and target.
    pub plan: Line,
    /// Planned target (LPS mm).
    pub planned_target: Vector3<f64>,
    /// The target as last found (LPS mm).
    pub target: Vector3<f64>,
    /// Nodule radius (mm) from the planning scan, for finding it again.
    pub target_radius_mm: f64,
    /// Correction of the registration learned from the needle: predicted CT pose =
    /// correction applied to the commanded pose.
    pub correction: Isometry3<f64>,
    /// The guide line commanded (registration frame).
    pub command: Line,
    /// Depth commanded so far (mm).
    pub depth_mm: f64,
    /// Final depth of the current insertion (mm).
    pub final_depth_mm: f64,
    /// Curvature measured (1/mm, a vector perpendicular to the needle), once seen.
    pub curvature: Vector3<f64>,
    /// Depth lost between command and needle, as measured (mm).
    pub depth_bias_mm: f64,
    /// Re-insertions made.
    pub reinsertions: usize,
    /// Where the tip is expected: it passes `anchor` at commanded depth `anchor_depth_mm`
    /// and goes on along `anchor_dir` (set from the last needle found and the decision).
    pub anchor: Vector3<f64>,
    /// Direction of the expected tip path.
    pub anchor_dir: Vector3<f64>,
    /// Commanded depth at the anchor (mm).
    pub anchor_depth_mm: f64,
    /// The rules.
    pub policy: Policy,
}

impl Host {
    /// A host about to align to `plan` and insert to `target`.
    pub fn new(plan: Line, target: Vector3<f64>, target_radius_mm: f64, policy: Policy) -> Self {
        let depth = (target - plan.e()).dot(&plan.d());
        Self {
            plan,
            planned_target: target,
            target,
            target_radius_mm,
            correction: Isometry3::identity(),
            command: plan,
            depth_mm: 0.0,
            final_depth_mm: depth,
            curvature: Vector3::zeros(),
            depth_bias_mm: 0.0,
            reinsertions: 0,
            anchor: plan.e(),
            anchor_dir: plan.d(),
            anchor_depth_mm: 0.0,
            policy,
        }
    }

    /// Where the host believes the tip is (LPS mm).
    pub fn believed_tip(&self) -> Vector3<f64> {
        self.anchor + self.anchor_dir * (self.depth_mm - self.anchor_depth_mm)
    }

    /// Where the expected needle path meets the skin (LPS mm).
    pub fn anchor_entry(&self) -> Vector3<f64> {
        self.command.moved(&self.correction).e()
    }

    fn anchor_at(&mut self, p: Vector3<f64>, dir: Vector3<f64>, depth: f64) {
        self.anchor = p;
        self.anchor_dir = dir.normalize();
        self.anchor_depth_mm = depth;
    }

    /// The depths of the remaining checkpoints of the current insertion (mm).
    pub fn next_depths(&self) -> Vec<f64> {
        let mut v: Vec<f64> = self
            .policy
            .checkpoints
            .iter()
            .map(|f| f * self.final_depth_mm)
            .filter(|d| *d > self.depth_mm + 5.0 && *d < self.final_depth_mm - 5.0)
            .collect();
        v.push(self.final_depth_mm);
        v
    }

    /// Finds the nodule again near where it was last seen: the soft-tissue blob around
    /// the voxel nearest it, within its radius; kept unchanged when the blob is not a
    /// nodule's size (it touches the chest wall, or is not in the scan).
    pub fn relocate_target(&mut self, scan: &Volume) {
        self.relocate_target_moved(scan, &Vector3::zeros());
    }

    /// [`Self::relocate_target`] in a scan where the tissue stood displaced by `shift`
    /// (mm; the breath's predicted displacement): searched at the displaced position,
    /// kept referred back.
    pub fn relocate_target_moved(&mut self, scan: &Volume, shift: &Vector3<f64>) {
        let at = self.target + shift;
        if let Some(p) = self.find_nodule(scan, &at, self.target_radius_mm) {
            self.target = p - shift;
        }
    }

    /// A needle found in a scan taken with the lung displaced by `shift` and the skin by
    /// `skin` (mm), referred back to end-expiration: the tip less the lung's shift, the
    /// skin hole less the skin's, the tip direction turned as the line from the hole to
    /// the tip turns.
    pub fn refer_back(
        &self,
        d: &NeedleDetection,
        shift: &Vector3<f64>,
        skin: &Vector3<f64>,
    ) -> NeedleDetection {
        let (tip, entry) = (Vector3::from(d.tip_lps_mm), Vector3::from(d.entry_lps_mm));
        let (moved, hole) = (tip - shift, entry - skin);
        let turn = match (
            (tip - entry).try_normalize(1e-9),
            (moved - hole).try_normalize(1e-9),
        ) {
            (Some(a), Some(b)) => rotation_between(&a, &b),
            _ => Rotation3::identity(),
        };
        NeedleDetection {
            tip_lps_mm: moved.into(),
            entry_lps_mm: hole.into(),
            axis: (turn * Vector3::from(d.axis)).normalize().into(),
            shaft_axis: (turn * Vector3::from(d.shaft_axis)).into(),
            curvature_per_mm: (turn * Vector3::from(d.curvature_per_mm)).into(),
            ..d.clone()
        }
    }

    /// Searches `scan` for a blob of the nodule's size whose soft-tissue voxels come
    /// within `search` mm of `c`, nearest first; its centroid (LPS mm).
    pub fn find_nodule(
        &self,
        scan: &Volume,
        c: &Vector3<f64>,
        search: f64,
    ) -> Option<Vector3<f64>> {
        let g = &scan.grid;
        let r = self.target_radius_mm;
        g.nearest(c)?;
        let soft = |v: f32| (-400.0..=400.0).contains(&v);
        let [ri, rj, rk] = g.index_ranges(
            &(c - Vector3::repeat(search)),
            &(c + Vector3::repeat(search)),
        );
        let mut seeds = Vec::new();
        for k in rk.clone() {
            for j in rj.clone() {
                for i in ri.clone() {
                    let d = (g.to_lps(&Vector3::new(i as f64, j as f64, k as f64)) - c).norm();
                    if d <= search && soft(scan.at(i, j, k)) {
                        seeds.push((d, [i, j, k]));
                    }
                }
            }
        }
        seeds.sort_by(|a, b| a.0.total_cmp(&b.0));
        let expected = 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
        let voxel = g.spacing[0] * g.spacing[1] * g.spacing[2];
        let mut tried = std::collections::HashSet::new();
        for (_, s) in seeds {
            if tried.contains(&s) {
                continue;
            }
            // The blob's region: around the last position for a nearby seed (as the
            // nodule is expected there), around the seed for a search further out.
            let centre = if search <= r {
                *c
            } else {
                g.to_lps(&Vector3::new(s[0] as f64, s[1] as f64, s[2] as f64))
            };
            let (sum, n, touches_edge) = blob(scan, s, &centre, 2.0 * r + 3.0, &mut tried);
            let v = n as f64 * voxel;
            if !touches_edge && v > 0.4 * expected && v < 2.0 * expected {
                return Some(sum / n as f64);
            }
            if tried.len() > 200_000 {
                break;
            }
        }
        None
    }

    /// The deviation of the needle `d` found in a check scan.
    pub fn deviation(&self, d: &NeedleDetection) -> Deviation {
        let (tip, axis) = (Vector3::from(d.tip_lps_mm), Vector3::from(d.axis));
        let remaining = (self.target - tip).dot(&axis);
        let miss = if remaining > 1.0 {
            (self.carried(&tip, &axis, remaining) - self.target).norm()
        } else {
            (tip - self.target).norm()
        };
        Deviation {
            lateral_offset_mm: self.plan.distance(&tip),
            angle_deg: axis
                .dot(&self.plan.d())
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees(),
            tip_vs_belief_mm: (tip - self.believed_tip()).norm(),
            remaining_mm: remaining,
            predicted_miss_mm: miss,
            target_shift_mm: (self.target - self.planned_target).norm(),
        }
    }

    /// The tip carried on from `tip` along `axis` with the measured curvature for `s` mm.
    fn carried(&self, tip: &Vector3<f64>, axis: &Vector3<f64>, s: f64) -> Vector3<f64> {
        let k = self.curvature - axis * self.curvature.dot(axis);
        tip + axis * s + k * (0.5 * s * s)
    }

    /// Learns from the needle found: the registration correction (the shaft is the
    /// guide's real line), the depth bias and the curvature.
    pub fn learn(&mut self, d: &NeedleDetection) {
        let (entry, shaft) = (Vector3::from(d.entry_lps_mm), Vector3::from(d.shaft_axis));
        let predicted = self.command.moved(&self.correction);
        let r = rotation_between(&predicted.d(), &shaft);
        let off = entry - predicted.e();
        let perp = off - shaft * off.dot(&shaft);
        let delta = about(&predicted.e(), r, perp);
        self.correction = delta * self.correction;
        let tip = Vector3::from(d.tip_lps_mm);
        let measured_depth = (tip - entry).norm();
        // The depth along the predicted line to the skin point, against the command.
        self.depth_bias_mm = self.depth_mm - measured_depth - (entry - predicted.e()).dot(&shaft);
        if d.length_mm > 30.0 {
            self.curvature = Vector3::from(d.curvature_per_mm);
        }
    }

    /// The decision after a check scan showing `d`; updates the command it implies.
    /// Returns the decision and the guide rotation to apply (registration frame).
    pub fn decide(
        &mut self,
        d: &NeedleDetection,
        dev: &Deviation,
    ) -> (Decision, Option<Rotation3<f64>>) {
        let p = self.policy.clone();
        let at_final = self.depth_mm >= self.final_depth_mm - 0.5;
        if !p.correct {
            self.anchor_at(
                Vector3::from(d.tip_lps_mm),
                Vector3::from(d.axis),
                self.depth_mm,
            );
            return if at_final {
                (
                    Decision::Done {
                        accepted: dev.predicted_miss_mm <= p.accept_mm,
                    },
                    None,
                )
            } else {
                (Decision::Observe, None)
            };
        }
        self.learn(d);
        let (tip, axis) = (Vector3::from(d.tip_lps_mm), Vector3::from(d.axis));
        if at_final {
            let miss = (tip - self.target).norm();
            if miss <= p.accept_mm || self.reinsertions >= p.max_reinsertions {
                return (
                    Decision::Done {
                        accepted: miss <= p.accept_mm,
                    },
                    None,
                );
            }
            return self.reinsert(d);
        }
        let r = dev.remaining_mm;
        if dev.predicted_miss_mm <= p.continue_below_mm {
            // Keep going; the final depth follows the target as found.
            self.final_depth_mm = self.depth_mm + r.max(0.0);
            self.anchor_at(tip, axis, self.depth_mm);
            return (Decision::Continue, None);
        }
        if dev.predicted_miss_mm <= p.max_adjust_mm && r >= p.min_adjust_depth_mm {
            // The tip direction that lands on the target with the measured curvature.
            let aim = self.aim_point(&tip, r);
            let want = (aim - tip).normalize();
            let turn = rotation_between(&axis, &want);
            let angle = turn.angle().to_degrees();
            let cmd_angle = angle / p.steering_estimate;
            if cmd_angle <= p.max_reaim_deg {
                let guide = Rotation3::from_axis_angle(
                    &turn.axis().unwrap_or(nalgebra::Vector3::x_axis()),
                    cmd_angle.to_radians(),
                );
                self.command = Line::new(self.command.e(), guide * self.command.d());
                self.final_depth_mm = self.depth_mm + (self.target - tip).norm();
                self.anchor_at(tip, want, self.depth_mm);
                return (
                    Decision::Adjust {
                        angle_deg: cmd_angle,
                    },
                    Some(guide),
                );
            }
        }
        self.reinsert(d)
    }

    /// The point to aim the straight line at so that the curvature carries the needle to
    /// the target over `s` mm.
    fn aim_point(&self, from: &Vector3<f64>, s: f64) -> Vector3<f64> {
        let dir = (self.target - from).normalize();
        let k = self.curvature - dir * self.curvature.dot(&dir);
        self.target - k * (0.5 * s * s)
    }

    /// Retract and re-insert through the skin hole found, on the corrected line.
    fn reinsert(&mut self, d: &NeedleDetection) -> (Decision, Option<Rotation3<f64>>) {
        let entry = Vector3::from(d.entry_lps_mm);
        let s = (self.target - entry).norm();
        let aim = self.aim_point(&entry, s);
        let want = (aim - entry).normalize();
        // The commanded line whose corrected image is the wanted one.
        let inv = self.correction.inverse();
        let cmd = Line::new(entry, want).moved(&inv);
        let old = self.command.d();
        let angle = old.dot(&cmd.d()).clamp(-1.0, 1.0).acos().to_degrees();
        let guide = rotation_between(&old, &cmd.d());
        self.command = cmd;
        let to = self.policy.retract_depth_mm.min(self.depth_mm);
        self.depth_mm = to;
        self.final_depth_mm = s + self.depth_bias_mm;
        self.reinsertions += 1;
        self.anchor_at(entry, want, self.depth_bias_mm);
        (
            Decision::RetractReinsert {
                to_depth_mm: to,
                angle_deg: angle,
            },
            Some(guide),
        )
    }
}

/// The soft-tissue blob of `scan` flooded from `seed` within `reach` of `centre`: the sum
/// of its voxels' positions, their count, and whether soft tissue goes on past the region
/// (the blob is not an isolated nodule). Its voxels are added to `seen`.
fn blob(
    scan: &Volume,
    seed: [usize; 3],
    centre: &Vector3<f64>,
    reach: f64,
    seen: &mut std::collections::HashSet<[usize; 3]>,
) -> (Vector3<f64>, usize, bool) {
    let g = &scan.grid;
    let soft = |v: f32| (-400.0..=400.0).contains(&v);
    let [ri, rj, rk] = g.index_ranges(
        &(centre - Vector3::repeat(reach)),
        &(centre + Vector3::repeat(reach)),
    );
    let inside = |i: usize, j: usize, k: usize| {
        ri.contains(&i)
            && rj.contains(&j)
            && rk.contains(&k)
            && (g.to_lps(&Vector3::new(i as f64, j as f64, k as f64)) - centre).norm() <= reach
    };
    let mut stack = vec![seed];
    let mut sum = Vector3::zeros();
    let mut n = 0usize;
    let mut touches_edge = false;
    seen.insert(seed);
    while let Some([i, j, k]) = stack.pop() {
        let p = g.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
        sum += p;
        n += 1;
        for (di, dj, dk) in [
            (1, 0, 0),
            (-1, 0, 0),
            (0, 1, 0),
            (0, -1, 0),
            (0, 0, 1),
            (0, 0, -1),
        ] {
            let (a, b, cc) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
            if a < 0 || b < 0 || cc < 0 {
                touches_edge = true;
                continue;
            }
            let q = [a as usize, b as usize, cc as usize];
            if !inside(q[0], q[1], q[2]) {
                if q[0] < g.dims[0]
                    && q[1] < g.dims[1]
                    && q[2] < g.dims[2]
                    && soft(scan.at(q[0], q[1], q[2]))
                {
                    touches_edge = true;
                }
                continue;
            }
            if soft(scan.at(q[0], q[1], q[2])) && seen.insert(q) {
                stack.push(q);
            }
        }
    }
    (sum, n, touches_edge)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn detection(entry: Vector3<f64>, tip: Vector3<f64>) -> NeedleDetection {
        let axis = (tip - entry).normalize();
        NeedleDetection {
            found: true,
            tip_lps_mm: tip.into(),
            axis: axis.into(),
            entry_lps_mm: entry.into(),
            entry_seen: true,
            confidence: 1.0,
            length_mm: (tip - entry).norm() + 40.0,
            shaft_axis: axis.into(),
            curvature_per_mm: [0.0; 3],
            bend_mm: 0.0,
            residual_mm: 0.3,
            candidate_voxels: 100,
            components: 1,
            rejected: Default::default(),
            elapsed_s: 0.0,
        }
    }

    fn host() -> Host {
        let plan = Line::new(Vector3::zeros(), Vector3::z());
        Host::new(plan, Vector3::new(0.0, 0.0, 80.0), 5.0, Policy::default())
    }

    #[test]
    fn on_the_line_it_continues_to_the_target() {
        let mut h = host();
        h.depth_mm = 48.0;
        let d = detection(Vector3::zeros(), Vector3::new(0.0, 0.0, 48.0));
        let dev = h.deviation(&d);
        assert!(dev.lateral_offset_mm < 1e-9 && (dev.remaining_mm - 32.0).abs() < 1e-9);
        assert_eq!(h.decide(&d, &dev).0, Decision::Continue);
        assert!((h.final_depth_mm - 80.0).abs() < 1e-9);
    }

    #[test]
    fn a_shifted_needle_teaches_the_registration_and_is_re_aimed() {
        let mut h = host();
        h.depth_mm = 48.0;
        // The whole needle 2 mm off in x: a registration translation.
        let off = Vector3::new(2.0, 0.0, 0.0);
        let d = detection(off, off + Vector3::new(0.0, 0.0, 48.0));
        let dev = h.deviation(&d);
        assert!((dev.predicted_miss_mm - 2.0).abs() < 1e-9);
        let (dec, guide) = h.decide(&d, &dev);
        // The correction learned is the shift.
        let moved = h.correction * Point3::origin();
        assert!((moved.coords - off).norm() < 1e-9, "{moved}");
        let Decision::Adjust { angle_deg } = dec else {
            panic!("{dec:?}");
        };
        // Needed: atan(2 / 32) = 3.58 deg at the tip, over the steering estimate.
        assert!((angle_deg - (2.0f64 / 32.0).atan().to_degrees() / 0.65).abs() < 1e-6);
        // Turned toward -x.
        let g = guide.expect("a guide rotation");
        assert!((g * Vector3::z()).x < 0.0);
    }

    #[test]
    fn the_confirmation_accepts_or_re_inserts() {
        let mut h = host();
        h.depth_mm = h.final_depth_mm;
        let d = detection(Vector3::zeros(), Vector3::new(0.5, 0.0, 80.0));
        let dev = h.deviation(&d);
        assert_eq!(h.decide(&d, &dev).0, Decision::Done { accepted: true });
        let mut h = host();
        h.depth_mm = h.final_depth_mm;
        let d = detection(Vector3::zeros(), Vector3::new(4.0, 0.0, 80.0));
        let dev = h.deviation(&d);
        let (dec, _) = h.decide(&d, &dev);
        assert!(matches!(dec, Decision::RetractReinsert { .. }), "{dec:?}");
        assert_eq!(h.reinsertions, 1);
        // The new command, seen through the learned correction, aims at the target.
        let l = h.command.moved(&h.correction);
        assert!(l.distance(&h.target) < 1e-6);
        // Observation only: no decision changes the command.
        let mut h = host();
        h.policy.correct = false;
        h.depth_mm = 48.0;
        let d = detection(Vector3::zeros(), Vector3::new(3.0, 0.0, 48.0));
        let dev = h.deviation(&d);
        assert_eq!(h.decide(&d, &dev).0, Decision::Observe);
        assert_eq!(h.command, h.plan);
    }
}
