//! The needle against the patient: where the tip is, and every structure along a
//! straight line (for planning a needle path).

use super::{Scene, arr};
use crate::math::{Pose, Vector3, segment_triangle, to_parry};
use crate::phantom::StructureKind;
use crate::robot::PartId;
use kinematics::JointVector;
use parry3d::query::RayCast;
use serde::{Deserialize, Serialize};

/// The needle relative to the patient.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NeedleState {
    /// Tip position (m, scene frame).
    pub tip: [f64; 3],
    /// Unit needle axis (toward the tip's advance).
    pub direction: [f64; 3],
    /// Whether the tip is inside the skin.
    pub tip_inside_skin: bool,
    /// Depth of the tip below the skin along the needle (m): the distance from the
    /// skin entry point to the tip; 0 outside.
    pub depth: f64,
    /// Where the needle crosses the skin (m), when the tip is inside and the entry lies
    /// on the needle.
    pub entry: Option<[f64; 3]>,
    /// Structures that contain the tip (indices into [`Scene::structures`]).
    pub tip_in: Vec<usize>,
}

/// One structure along a straight path.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PathHit {
    /// Index into [`Scene::structures`].
    pub structure: usize,
    /// Its name.
    pub name: String,
    /// Its kind.
    pub kind: StructureKind,
    /// Whether the needle may pass through it.
    pub needle_allowed: bool,
    /// Whether the path starts inside it.
    pub start_inside: bool,
    /// Distance along the path (m) to the first point inside (0 if it starts inside);
    /// `None` if the path never enters.
    pub first_hit: Option<f64>,
    /// The (enter, exit) distances along the path (m) of every passage through it.
    pub intervals: Vec<(f64, f64)>,
    /// Minimum distance (m) between the path and the structure's surface (0 when the
    /// path crosses it or starts inside).
    pub clearance: f64,
}

impl Scene {
    /// The needle relative to the skin: whether the tip is inside, its depth along the
    /// needle below the skin and the entry point, and the structures holding the tip.
    pub fn needle_state(&self, q: &JointVector) -> NeedleState {
        let (_, tip) = self.place(q);
        self.needle_state_at(&tip)
    }

    /// [`Scene::needle_state`] for the placed tip frame.
    pub(super) fn needle_state_at(&self, tip: &Pose) -> NeedleState {
        let p = tip.translation.vector;
        let d = tip.rotation.matrix().column(2).into_owned();
        let tip_in: Vec<usize> = (0..self.structures.len())
            .filter(|&s| {
                let (lo, hi) = &self.boxes[s];
                crate::math::dist_to_box(&p, lo, hi) == 0.0 && self.contains(s, &p)
            })
            .collect();
        let skin = self.skin_index();
        let inside = skin.is_some_and(|s| tip_in.contains(&s));
        let (mut depth, mut entry) = (0.0, None);
        if let (true, Some(s)) = (inside, skin) {
            let ray = parry3d::query::Ray::new(to_parry(&p), to_parry(&-d));
            let len = self.robot.needle_length();
            match self.parry[s].cast_ray(&parry3d::math::Pose::IDENTITY, &ray, len as f32, false) {
                Some(toi) => {
                    depth = toi as f64;
                    entry = Some(arr(&(p - d * depth)));
                }
                None => depth = len,
            }
        }
        NeedleState {
            tip: arr(&p),
            direction: arr(&d),
            tip_inside_skin: inside,
            depth,
            entry,
            tip_in,
        }
    }

    /// The structures along the straight path `start + s dir`, `s` in [0, length]
    /// (m): for planning a needle path (entry, first contact, passages, clearance).
    pub fn path_hits(&self, start: &Vector3, dir: &Vector3, length: f64) -> Vec<PathHit> {
        let d = dir.try_normalize(1e-15).unwrap_or(Vector3::z());
        let end = start + d * length;
        let slo = start.inf(&end);
        let shi = start.sup(&end);
        let id = parry3d::math::Pose::IDENTITY;
        let mut out = Vec::with_capacity(self.structures.len());
        for (si, s) in self.structures.iter().enumerate() {
            let (blo, bhi) = self.boxes[si];
            let start_inside = self.contains(si, start);
            let mut ts = Vec::new();
            if !(shi.x < blo.x
                || shi.y < blo.y
                || shi.z < blo.z
                || slo.x > bhi.x
                || slo.y > bhi.y
                || slo.z > bhi.z)
            {
                for t in 0..s.mesh.len() {
                    let [a, b, c] = s.mesh.corners(t);
                    let tlo = a.inf(&b).inf(&c);
                    let thi = a.sup(&b).sup(&c);
                    if thi.x < slo.x
                        || thi.y < slo.y
                        || thi.z < slo.z
                        || tlo.x > shi.x
                        || tlo.y > shi.y
                        || tlo.z > shi.z
                    {
                        continue;
                    }
                    if let Some((tt, _)) = segment_triangle(start, &end, &a, &b, &c) {
                        ts.push(tt * length);
                    }
                }
            }
            ts.sort_by(f64::total_cmp);
            ts.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
            let mut intervals = Vec::new();
            let mut inside = start_inside;
            let mut open = 0.0;
            for &t in &ts {
                if inside {
                    intervals.push((open, t));
                } else {
                    open = t;
                }
                inside = !inside;
            }
            if inside {
                intervals.push((open, length));
            }
            let clearance = if !intervals.is_empty() {
                0.0
            } else {
                let seg = parry3d::shape::Segment::new(to_parry(start), to_parry(&end));
                parry3d::query::distance(&id, &seg, &id, &self.parry[si])
                    .map(|r| r.distance as f64)
                    .unwrap_or(f64::INFINITY)
            };
            out.push(PathHit {
                structure: si,
                name: s.name.clone(),
                kind: s.kind,
                needle_allowed: s.kind.needle_allowed(),
                start_inside,
                first_hit: intervals.first().map(|iv| iv.0),
                intervals,
                clearance,
            });
        }
        out
    }

    /// The structures along the current needle line: from the needle's back end
    /// through the tip and `ahead` metres beyond it (distances measured from the back
    /// end; the tip is at `needle_length`).
    pub fn needle_path_distances(&self, q: &JointVector, ahead: f64) -> Vec<PathHit> {
        let (caps, _) = self.place(q);
        let n = &caps[PartId::Needle.index()];
        let len = (n.b - n.a).norm();
        let dir = (n.b - n.a) / len.max(1e-12);
        self.path_hits(&n.a, &dir, len + ahead.max(0.0))
    }
}
