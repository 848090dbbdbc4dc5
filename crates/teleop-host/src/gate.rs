//! The collision scene as the teleoperation loop's [`Gate`].

use crate::teleop::{Clearance, ContactPair, Gate};
use collision::scene::Scene;
use kinematics::JointVector;
use std::sync::Arc;

/// Checks candidate configurations against a [`Scene`] with a safety margin.
///
/// `distance` is the scene's smallest clearance over the robot parts (the needle inside
/// the skin and lungs is exempt, as the scene defines); `collides` is the scene's margin
/// check, which also covers self-collision; `needle_depth` is set while the tip is
/// inside the skin.
#[derive(Clone)]
pub struct SceneGate {
    scene: Arc<Scene>,
    margin: f64,
    /// Checks done (for the benchmark and the status line).
    pub checks: u64,
}

impl SceneGate {
    /// A gate over `scene` refusing configurations closer than `margin` (m).
    pub fn new(scene: Arc<Scene>, margin: f64) -> Self {
        Self {
            scene,
            margin,
            checks: 0,
        }
    }

    /// The scene.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The margin (m).
    pub fn margin(&self) -> f64 {
        self.margin
    }

    /// `"part - other"` for a person (allocates: for presentation, not for the loop).
    pub fn pair_name(&self, pair: Option<ContactPair>) -> String {
        match pair {
            Some(p) => format!("{} - {}", p.part.name(), self.scene.name_of(p.other)),
            None => "none".into(),
        }
    }
}

impl Gate for SceneGate {
    fn clearance(&mut self, q: &JointVector) -> Clearance {
        self.checks += 1;
        let d = self.scene.min_distance(q);
        let hit = self.scene.check(q, self.margin);
        let needle = self.scene.needle_state(q);
        let (pair, distance) = match &hit {
            Err(c) => (
                ContactPair {
                    part: c.part,
                    other: c.other,
                },
                c.distance.min(d.nearest.distance),
            ),
            Ok(()) => (
                ContactPair {
                    part: d.nearest.part,
                    other: d.nearest.other,
                },
                d.nearest.distance,
            ),
        };
        Clearance {
            distance,
            collides: hit.is_err(),
            pair: Some(pair),
            needle_depth: needle.tip_inside_skin.then_some(needle.depth),
        }
    }
}
