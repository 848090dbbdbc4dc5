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
    /// The last configurations checked and their clearances: the loop asks for the
    /// clearance of the configuration it commanded in the previous cycle again, and a
    /// query is deterministic in `q`, so it is answered from here.
    last: [Option<(JointVector, Clearance)>; 2],
    /// Checks done (for the benchmark and the status line).
    pub checks: u64,
}

impl SceneGate {
    /// A gate over `scene` refusing configurations closer than `margin` (m).
    pub fn new(scene: Arc<Scene>, margin: f64) -> Self {
        Self {
            scene,
            margin,
            last: [None, None],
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
            Some(p) => p.display(&self.scene).to_string(),
            None => "none".into(),
        }
    }
}

impl Gate for SceneGate {
    fn clearance(&mut self, q: &JointVector) -> Clearance {
        if let Some((_, c)) = self.last.iter().flatten().find(|(lq, _)| lq == q) {
            return *c;
        }
        let c = self.query(q);
        self.last = [Some((*q, c)), self.last[0]];
        c
    }

    fn collision_scene(&self) -> Option<&Scene> {
        Some(&self.scene)
    }
}

impl SceneGate {
    /// One walk over the obstacles ([`Scene::gate_query`]) for the three answers.
    fn query(&mut self, q: &JointVector) -> Clearance {
        self.checks += 1;
        let a = self.scene.gate_query(q, self.margin);
        let nearest = a.distances.nearest;
        let (pair, distance) = match &a.hit {
            Some(c) => (Some(c.pair()), c.distance.min(nearest.distance)),
            None => (nearest.pair(), nearest.distance),
        };
        Clearance {
            distance,
            collides: a.hit.is_some(),
            pair,
            needle_depth: a.needle.tip_inside_skin.then_some(a.needle.depth),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use collision::PatientConfig;
    use collision::scene::SceneConfig;

    #[test]
    fn a_repeated_configuration_is_answered_without_a_new_query() {
        let cfg = SceneConfig {
            patient: PatientConfig::None,
            ..SceneConfig::default()
        };
        let mut gate = SceneGate::new(Arc::new(Scene::new(&cfg).expect("scene")), 0.002);
        let a = JointVector::zeros();
        let mut b = a;
        b[0] = 0.01;
        let ca = gate.clearance(&a);
        let cb = gate.clearance(&b);
        assert_eq!(gate.checks, 2);
        assert_eq!(gate.clearance(&a), ca);
        assert_eq!(gate.clearance(&b), cb);
        assert_eq!(gate.checks, 2);
        // The answers are the queries' answers.
        let mut fresh = SceneGate::new(gate.scene.clone(), 0.002);
        assert_eq!(fresh.clearance(&b), cb);
    }
}
