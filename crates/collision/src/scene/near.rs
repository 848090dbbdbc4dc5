//! Every pair within a reach, with witness points ([`Scene::near_pairs`]): the input of
//! velocity dampers (one constraint per near pair).
//!
//! The walk is [`Scene::walk`]'s; each (part, obstacle) pair is measured exactly as
//! [`Scene::min_distance`] measures it (the same `Nearest` visitor, capped at the
//! reach), so the nearest entry here is the nearest entry there. The pairs are kept in
//! a fixed-capacity set ([`NearPairs`]): nothing is allocated per query, and when more
//! pairs are near than it holds, the farthest are dropped.

use super::{Nearest, Other, PartDistance, PartPair, Visitor};
use crate::math::Vector3;
use crate::robot::{Capsule, N_PARTS, PartId};
use crate::scene::{Obstacle, PatientGroup, Scene};
use kinematics::JointVector;
use std::ops::ControlFlow;

/// How many near pairs a [`NearPairs`] holds.
pub const NEAR_CAPACITY: usize = 16;

/// The pairs closer than a reach, nearest kept when there are more than
/// [`NEAR_CAPACITY`]. For a pair of robot parts, `on_part` is on `part` and `on_other`
/// on the other part (one entry per pair).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NearPairs {
    pairs: [PartDistance; NEAR_CAPACITY],
    len: usize,
}

impl Default for NearPairs {
    fn default() -> Self {
        Self {
            pairs: [far(PartId::Tube); NEAR_CAPACITY],
            len: 0,
        }
    }
}

fn far(part: PartId) -> PartDistance {
    PartDistance {
        part,
        other: Other::Obstacle(Obstacle::Bore),
        distance: f64::INFINITY,
        on_part: [0.0; 3],
        on_other: [0.0; 3],
    }
}

impl NearPairs {
    /// The pairs found (in walk order).
    pub fn as_slice(&self) -> &[PartDistance] {
        &self.pairs[..self.len]
    }

    /// Empties the set.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Adds a pair; when full, it replaces the farthest pair if it is nearer.
    pub fn push(&mut self, pd: PartDistance) {
        if self.len < NEAR_CAPACITY {
            self.pairs[self.len] = pd;
            self.len += 1;
            return;
        }
        let (i, worst) = self
            .pairs
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.distance.total_cmp(&b.1.distance))
            .map(|(i, p)| (i, p.distance))
            .unwrap_or((0, f64::INFINITY));
        if pd.distance < worst {
            self.pairs[i] = pd;
        }
    }
}

/// [`Scene::near_pairs`]: each pair's nearest points through `Nearest`, capped at the
/// reach.
struct Near<'s, 'o> {
    nearest: Nearest<'s>,
    reach: f64,
    out: &'o mut NearPairs,
}

impl Near<'_, '_> {
    /// Runs one measurement of `Nearest` for `part` from a fresh cap at the reach and
    /// keeps what it found below it.
    fn measure(&mut self, part: PartId, f: impl FnOnce(&mut Nearest<'_>)) {
        self.nearest.parts[part.index()] = PartDistance {
            distance: self.reach,
            ..far(part)
        };
        f(&mut self.nearest);
        let pd = self.nearest.parts[part.index()];
        if pd.distance < self.reach {
            self.out.push(pd);
        }
    }
}

impl Visitor for Near<'_, '_> {
    fn part_pair(&mut self, p: &PartPair<'_>) -> ControlFlow<()> {
        if p.distance < self.reach {
            let a = p.a;
            self.measure(a, |n| {
                let _ = n.part_pair(p);
            });
        }
        ControlFlow::Continue(())
    }

    fn analytic(
        &mut self,
        part: PartId,
        c: &Capsule,
        obstacle: Obstacle,
        sdf: &impl Fn(&Vector3) -> f64,
    ) -> ControlFlow<()> {
        self.measure(part, |n| {
            let _ = n.analytic(part, c, obstacle, sdf);
        });
        ControlFlow::Continue(())
    }

    fn patient(&mut self, part: PartId, c: &Capsule, g: &PatientGroup) -> ControlFlow<()> {
        self.measure(part, |n| {
            let _ = n.patient(part, c, g);
        });
        ControlFlow::Continue(())
    }
}

impl Scene {
    /// Every pair of the scene's rules with a clearance below `reach` (m) at `q`, with
    /// witness points (scene frame), written into `out` (cleared first). Distances are
    /// [`Scene::min_distance`]'s (exact near the patient, as [`Scene::collisions`]
    /// measures them).
    pub fn near_pairs(&self, q: &JointVector, reach: f64, out: &mut NearPairs) {
        let (caps, _) = self.place(q);
        self.near_pairs_placed(&caps, reach, out);
    }

    /// [`Scene::near_pairs`] for already placed capsules.
    pub fn near_pairs_placed(&self, caps: &[Capsule; N_PARTS], reach: f64, out: &mut NearPairs) {
        out.clear();
        let mut v = Near {
            nearest: Nearest {
                scene: self,
                exact: false,
                parts: core::array::from_fn(|i| far(PartId::ALL[i])),
            },
            reach,
            out,
        };
        let _ = self.walk(caps, &mut v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{PatientConfig, SceneConfig};

    fn scene() -> Scene {
        Scene::new(&SceneConfig {
            patient: PatientConfig::None,
            ..SceneConfig::default()
        })
        .expect("scene")
    }

    #[test]
    fn the_nearest_near_pair_is_the_min_distance() {
        let s = scene();
        let mut q = JointVector::zeros();
        q[0] = 0.12;
        let mut near = NearPairs::default();
        let md = s.min_distance(&q);
        s.near_pairs(&q, md.nearest.distance + 0.05, &mut near);
        assert!(!near.as_slice().is_empty());
        let best = near
            .as_slice()
            .iter()
            .min_by(|a, b| a.distance.total_cmp(&b.distance))
            .copied()
            .expect("a pair");
        assert!((best.distance - md.nearest.distance).abs() < 1e-9);
        for p in near.as_slice() {
            assert!(p.distance < md.nearest.distance + 0.05);
            // The witness points are the distance apart (the part's radius removed).
            let gap = (Vector3::from(p.on_part) - Vector3::from(p.on_other)).norm();
            assert!((gap - p.distance.abs()).abs() < 1e-3, "{p:?}");
        }
        // Nothing within a reach below the nearest distance.
        s.near_pairs(&q, md.nearest.distance - 1e-6, &mut near);
        assert!(near.as_slice().is_empty());
    }

    #[test]
    fn a_full_set_keeps_the_nearest() {
        let mut n = NearPairs::default();
        for k in 0..(NEAR_CAPACITY + 5) {
            n.push(PartDistance {
                distance: 1.0 - k as f64 * 0.01,
                ..far(PartId::Tube)
            });
        }
        let s = n.as_slice();
        assert_eq!(s.len(), NEAR_CAPACITY);
        let worst = s.iter().map(|p| p.distance).fold(0.0, f64::max);
        assert!(worst < 1.0 - 4.0 * 0.01 + 1e-12, "{worst}");
    }
}
