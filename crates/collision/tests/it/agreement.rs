//! The scene's distances and its margin check agree with an exhaustive search over every
//! triangle of the default MIRD phantom: the exact capsule/structure clearance, the
//! pairs `collisions` lists at a margin, and the near pairs' distance-field estimates.

use collision::math::{Vector3, closest_on_triangle, closest_segment_segment, segment_triangle};
use collision::scene::NearPairs;
use collision::{Capsule, Obstacle, Other, PartId, Scene, SceneConfig, StructureKind, TriMesh};
use kinematics::JointVector;
use proptest::prelude::*;
use std::sync::OnceLock;

/// The default scene (the one the teleoperation host builds).
fn default_scene() -> &'static Scene {
    static S: OnceLock<Scene> = OnceLock::new();
    S.get_or_init(|| Scene::new(&SceneConfig::default()).expect("default scene"))
}

/// Tolerance (m) between the exact queries and the exhaustive search (both in f64 on the
/// same vertices; the inside test is parry's, in f32).
const EXACT_TOL: f64 = 1e-6;

/// Below this clearance (m) to the patient `min_distance` (so the near pairs) measures
/// exactly.
const EXACT_BELOW: f64 = 0.01;

/// Tolerance (m) of the distance field's trilinear estimate (what `min_distance` gives
/// beyond 10 mm of the patient) against the exact clearance: a quarter of the default
/// 5 mm step.
const FIELD_TOL: f64 = 1.25e-3;

/// Distance between a segment and a triangle by every feature pair (no hierarchy).
fn segment_triangle_distance(p0: &Vector3, p1: &Vector3, t: [Vector3; 3]) -> f64 {
    let [a, b, c] = t;
    if segment_triangle(p0, p1, &a, &b, &c).is_some() {
        return 0.0;
    }
    let mut d = f64::INFINITY;
    for p in [p0, p1] {
        d = d.min((closest_on_triangle(p, &a, &b, &c).0 - p).norm());
    }
    for (u, v) in [(a, b), (b, c), (c, a)] {
        let (s, t) = closest_segment_segment(p0, p1, &u, &v);
        d = d.min((p0 + (p1 - p0) * s - (u + (v - u) * t)).norm());
    }
    d
}

/// The clearance of a capsule whose axis starts outside `mesh`: every triangle searched.
fn exhaustive_clearance(c: &Capsule, mesh: &TriMesh) -> f64 {
    let d = mesh
        .triangles
        .iter()
        .map(|t| segment_triangle_distance(&c.a, &c.b, t.map(|i| mesh.vertices[i as usize])))
        .fold(f64::INFINITY, f64::min);
    d - c.radius
}

/// The structures a part may not enter (the rules of the scene, docs/COLLISION.md).
fn group(s: &Scene, part: PartId) -> Vec<usize> {
    let st = s.structures();
    let has_skin = s.skin_index().is_some();
    (0..st.len())
        .filter(|&k| {
            if part.may_enter_skin() {
                !st[k].kind.needle_allowed()
            } else {
                !has_skin || matches!(st[k].kind, StructureKind::Skin | StructureKind::Other)
            }
        })
        .collect()
}

/// The nearest clearance of `part` to structure `k` by exhaustive search, `None` when the
/// axis starts inside (penetrating) or the structure's box is beyond `reach`.
fn oracle(s: &Scene, c: &Capsule, k: usize, reach: f64) -> Option<f64> {
    let m = &s.structures()[k].mesh;
    let (lo, hi) = m.bbox();
    let box_gap = |p: &Vector3| collision::math::dist_to_box(p, &lo, &hi);
    if box_gap(&c.a).min(box_gap(&c.b)) - (c.b - c.a).norm() > reach + c.radius {
        return None;
    }
    if s.contains_exact(k, &c.a) {
        return None;
    }
    Some(exhaustive_clearance(c, m))
}

/// Asserts at `q` that the exact clearances are the exhaustive ones, that `collisions`
/// at `margin` lists a (part, structure) pair exactly when its clearance is below the
/// margin, and that the near pairs' distances to the patient are the exact ones (within
/// 10 mm; farther within the field's tolerance, or below them beyond its exact band). Returns how many clear parts within 30 mm of the patient it compared.
fn assert_agree(s: &Scene, q: &JointVector, margin: f64) -> usize {
    let reach = 0.03;
    let (caps, _) = s.place(q);
    let hits = s.collisions(q, margin);
    let mut near = NearPairs::default();
    s.near_pairs(q, reach, &mut near);
    let mut compared = 0;
    for part in PartId::ALL {
        let c = &caps[part.index()];
        let ids = group(s, part);
        let mut nearest = f64::INFINITY;
        for &k in &ids {
            let other = Other::Obstacle(Obstacle::Structure(k));
            let listed = hits.iter().any(|h| h.part == part && h.other == other);
            let Some(truth) = oracle(s, c, k, reach.max(margin)) else {
                if s.contains_exact(k, &c.a) {
                    assert!(
                        listed,
                        "{part:?} starts inside {k} at {q:?} but is not listed"
                    );
                    nearest = f64::NEG_INFINITY;
                }
                continue;
            };
            let (exact, _, _) = s.exact_capsule_structure(c, k, 1.0);
            assert!(
                (exact - truth).abs() < EXACT_TOL,
                "{part:?} - {}: exact {exact} exhaustive {truth} at {q:?}",
                s.name_of(other)
            );
            if (truth - margin).abs() > EXACT_TOL {
                assert_eq!(
                    listed,
                    truth < margin,
                    "{part:?} - {}: clearance {truth}, margin {margin}, listed {listed} at {q:?}",
                    s.name_of(other)
                );
            }
            nearest = nearest.min(truth);
            if truth < 0.0 {
                nearest = f64::NEG_INFINITY;
            }
        }
        // The near pair of this part and its patient group (the field's estimate).
        let pair = near
            .as_slice()
            .iter()
            .find(|p| p.part == part && matches!(p.other, Other::Obstacle(Obstacle::Structure(_))));
        if nearest < 0.0 {
            // Penetrating: the near pair says so too.
            let pair = pair.unwrap_or_else(|| panic!("{part:?} penetrates, no near pair at {q:?}"));
            assert!(
                pair.distance < 0.0,
                "{part:?} penetrates, near pair {pair:?} at {q:?}"
            );
        } else if nearest < reach - FIELD_TOL {
            compared += 1;
            let pair = pair.unwrap_or_else(|| {
                panic!("{part:?} is {nearest} m from the patient, no near pair at {q:?}")
            });
            // Within 10 mm the near pair is the exact clearance; farther, the field's
            // estimate, within a quarter step inside its exact band (nodes exact out to
            // `sdf.exact_band` from the body, half of it but at most 20 mm for the
            // needle's structures, less two steps for the interpolation), and below the
            // clearance beyond it (the nodes hold lower bounds there).
            let sdf = &s.config().sdf;
            let band = if part.may_enter_skin() {
                (0.5 * sdf.exact_band).min(0.02)
            } else {
                sdf.exact_band
            };
            if nearest < EXACT_BELOW - FIELD_TOL {
                assert!(
                    (pair.distance - nearest).abs() < EXACT_TOL,
                    "{part:?}: near pair {} m, exact {nearest} m at {q:?}",
                    pair.distance
                );
            } else if nearest + c.radius < band - 2.0 * sdf.step {
                assert!(
                    (pair.distance - nearest).abs() < FIELD_TOL,
                    "{part:?}: near pair {} m, exact {nearest} m at {q:?}",
                    pair.distance
                );
            } else {
                assert!(
                    pair.distance < nearest + FIELD_TOL,
                    "{part:?}: near pair {} m beyond exact {nearest} m at {q:?}",
                    pair.distance
                );
            }
        }
    }
    compared
}

#[test]
fn the_endoscope_along_the_skin_is_clear_for_the_margin_check_too() {
    // A configuration of the default scene's workspace samples where the endoscope lies
    // 4.1 mm from the skin, nearly parallel to its triangles: parry's segment/mesh query
    // reported it intersecting (-0.8 mm, minus its radius) while the field said 4.2 mm.
    let s = default_scene();
    let q = collision::workspace::sample(s, 19913);
    let skin = s.skin_index().expect("skin");
    let (caps, _) = s.place(&q);
    let endo = &caps[PartId::Endoscope.index()];
    let truth = exhaustive_clearance(endo, &s.structures()[skin].mesh);
    assert!((truth - 0.00408).abs() < 5e-5, "{truth}");
    let (exact, on_part, on_skin) = s.exact_capsule_structure(endo, skin, 1.0);
    assert!((exact - truth).abs() < EXACT_TOL, "{exact} vs {truth}");
    assert!(((on_skin - on_part).norm() - exact).abs() < EXACT_TOL);
    let listed = |margin: f64| {
        s.collisions(&q, margin).iter().any(|c| {
            c.part == PartId::Endoscope && c.other == Other::Obstacle(Obstacle::Structure(skin))
        })
    };
    assert!(!listed(0.0025) && !listed(0.004));
    assert!(listed(0.0042));
    let md = s.min_distance(&q).parts[PartId::Endoscope.index()];
    assert!((md.distance - truth).abs() < EXACT_TOL, "{md:?}");
    assert!(assert_agree(s, &q, 0.0025) > 0);
}

/// A configuration from unit samples over the first six joint ranges (q7 = 0).
fn config(s: &Scene, u: &[f64]) -> JointVector {
    let m = &s.robot().model;
    JointVector::from_fn(|i, _| {
        if i < 6 {
            let j = m.joint(i);
            j.lower + u[i] * (j.upper - j.lower)
        } else {
            0.0
        }
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, max_global_rejects: 4096, ..ProptestConfig::default() })]
    /// On random configurations with a part within 30 mm of the patient, the exact
    /// clearances, the margin check and the near pairs agree with the exhaustive search.
    #[test]
    fn margin_check_and_distances_agree_near_the_patient(
        u in proptest::collection::vec(0.0f64..1.0, 6),
        margin in 0.0f64..0.01,
    ) {
        let s = default_scene();
        let q = config(s, &u);
        let md = s.min_distance(&q);
        prop_assume!(md.parts.iter().any(|p| p.distance < 0.03
            && matches!(p.other, Other::Obstacle(Obstacle::Structure(_)))));
        assert_agree(s, &q, margin);
    }
}
