//! `Scene::gate_query` (one walk) gives what the three separate queries give.

use crate::common::scene;
use crate::scene::needle_in_left_lung;
use collision::{PatientConfig, Scene, SceneConfig};
use kinematics::JointVector;
use proptest::prelude::*;
use std::sync::OnceLock;

/// The default bore and table without a patient.
fn empty_scene() -> &'static Scene {
    static S: OnceLock<Scene> = OnceLock::new();
    S.get_or_init(|| {
        Scene::new(&SceneConfig {
            patient: PatientConfig::None,
            ..SceneConfig::default()
        })
        .expect("scene without a patient")
    })
}

/// A configuration from unit samples over the joint ranges (all seven joints).
fn config(s: &Scene, u: &[f64]) -> JointVector {
    let m = &s.robot().model;
    JointVector::from_fn(|i, _| {
        let j = m.joint(i);
        j.lower + u[i] * (j.upper - j.lower)
    })
}

/// Asserts that the one-walk answer equals the three queries' answers.
fn assert_same(s: &Scene, q: &JointVector, margin: f64) {
    let a = s.gate_query(q, margin);
    assert_eq!(a.distances, s.min_distance(q), "min_distance at {q:?}");
    assert_eq!(a.hit, s.check(q, margin).err(), "check at {q:?}");
    assert_eq!(a.needle, s.needle_state(q), "needle_state at {q:?}");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn one_walk_answers_like_the_three_queries(
        u in proptest::collection::vec(0.0f64..1.0, 7),
        margin in 0.0f64..0.02,
    ) {
        assert_same(scene(), &config(scene(), &u), margin);
        assert_same(empty_scene(), &config(empty_scene(), &u), margin);
    }
}

/// Around a configuration with the needle in the lung (the gate's expensive case): the
/// needle inside the skin, near the ribs, some configurations colliding.
#[test]
fn one_walk_answers_like_the_three_queries_with_the_needle_in_tissue() {
    let s = scene();
    let (q0, _) = needle_in_left_lung(s);
    let mut rng = 0x2545_F491_4F6C_DD1Du64;
    let mut unit = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let (mut inside, mut hits) = (0, 0);
    for k in 0..64 {
        let mut q = q0;
        for i in 0..7 {
            q[i] += 0.02 * unit();
        }
        let margin = 0.002 * (k % 4) as f64;
        assert_same(s, &q, margin);
        // The check decides these near-contact cases on exact queries of the parts of
        // the needle the bounds left open: the same first pair as the exhaustive query.
        assert_eq!(
            s.check(&q, margin).err().map(|c| c.pair()),
            s.collisions(&q, margin).first().map(|c| c.pair()),
            "at {q:?}"
        );
        inside += usize::from(s.needle_state(&q).tip_inside_skin);
        hits += usize::from(s.check(&q, margin).is_err());
    }
    assert!(inside > 16, "only {inside} of 64 with the tip inside");
    assert!(hits > 0 && hits < 64, "{hits} of 64 colliding");
}
