//! Known answers of the collision scene.

use crate::common::{scene, structure};
use collision::math::{Vector3, closest_segment_segment};
use collision::{Capsule, Obstacle, Other, PartId, PatientConfig, Scene, SceneConfig};
use kinematics::ik::{SolveOptions, Target, solve};
use kinematics::{JointVector, Pose};
use proptest::prelude::*;

fn skin(s: &Scene) -> usize {
    structure(s, "skin")
}

#[test]
fn robot_at_zero_outside_the_patient_is_free() {
    let s = scene();
    let q = JointVector::zeros();
    assert_eq!(s.check(&q, 0.005), Ok(()));
    assert!(s.collisions(&q, 0.005).is_empty());
    let md = s.min_distance(&q);
    assert!(md.nearest.distance > 0.005, "{:?}", md.nearest);
    // Link 5 runs 20 cm anterior of the bore axis over the chest (skin at y = -0.10):
    // clearance 0.10 - 0.025 = 0.075 m.
    let (caps, _) = s.place(&q);
    let (d, on_part, on_skin) =
        s.exact_capsule_structure(&caps[PartId::Link5.index()], skin(s), 1.0);
    assert!((d - 0.075).abs() < 0.002, "{d}");
    assert!((on_part - on_skin).norm() - d < 1e-4);
    // The nearest thing to link 5 is no farther than the skin.
    assert!(md.parts[PartId::Link5.index()].distance <= d + 1e-6);
}

#[test]
fn a_link_moved_into_the_bore_wall_collides() {
    let cfg = SceneConfig {
        patient: PatientConfig::None,
        ..Default::default()
    };
    let s = Scene::new(&cfg).expect("scene");
    let r_bore = cfg.bore.radius;
    let mut found = None;
    'search: for q1 in [-0.15, 0.15] {
        for k in 0..16 {
            let q = JointVector::from_column_slice(&[
                q1,
                0.0,
                k as f64 * std::f64::consts::PI / 8.0,
                0.872,
                0.872,
                0.0,
                0.0,
            ]);
            for c in s.collisions(&q, 0.0) {
                if matches!(c.part, PartId::Link4 | PartId::Link5)
                    && c.other == Other::Obstacle(Obstacle::Bore)
                {
                    found = Some((q, c));
                    break 'search;
                }
            }
        }
    }
    let (q, c) = found.expect("some bent configuration reaches the bore wall");
    // Independent geometry: the link's surface reaches beyond the bore radius inside the gantry.
    let (caps, _) = s.place(&q);
    let cap = caps[c.part.index()];
    let reach = [cap.a, cap.b]
        .iter()
        .map(|p| (p.x * p.x + p.y * p.y).sqrt())
        .fold(0.0, f64::max)
        + cap.radius;
    assert!(reach >= r_bore - 1e-4, "reach {reach}");
    assert!(c.distance <= 0.0);
    assert!(s.check(&q, 0.0).is_err());
    // A wider bore clears the same configuration of the bore.
    let wide = Scene::new(&SceneConfig {
        patient: PatientConfig::None,
        bore: collision::BoreConfig {
            radius: 0.6,
            outer_radius: 1.2,
            ..Default::default()
        },
        ..Default::default()
    })
    .expect("scene");
    assert!(
        !wide
            .collisions(&q, 0.0)
            .iter()
            .any(|c| c.other == Other::Obstacle(Obstacle::Bore))
    );
}

#[test]
fn a_link_fully_inside_the_closed_phantom_collides() {
    let s = scene();
    // Move the robot base into the trunk: links 4 and 5 lie entirely inside the skin.
    let base = Pose::from_parts(
        nalgebra::Translation3::new(0.0, 0.0, 0.45),
        s.base_pose().rotation,
    );
    let (caps, _) = s.robot().place(&base, &JointVector::zeros());
    let link = caps[PartId::Link4.index()];
    assert!(s.contains(skin(s), &link.a) && s.contains(skin(s), &link.b));
    // Its surface is clear of the skin surface (a hollow-mesh test would call it free).
    let seg = parry3d::shape::Segment::new(
        collision::math::to_parry(&link.a),
        collision::math::to_parry(&link.b),
    );
    let id = parry3d::math::Pose::IDENTITY;
    let m = &s.structures()[skin(s)].mesh;
    let pm = parry3d::shape::TriMesh::new(
        m.vertices.iter().map(collision::math::to_parry).collect(),
        m.triangles.clone(),
    )
    .expect("mesh");
    let surface = parry3d::query::distance(&id, &seg, &id, &pm)
        .expect("distance")
        .distance as f64;
    assert!(surface > link.radius + 0.02, "{surface}");
    // Inside is a collision, with a negative clearance.
    let all = s.collisions_placed(&caps, 0.0);
    for p in [PartId::Link4, PartId::Link5] {
        assert!(
            all.iter().any(|c| c.part == p
                && c.other == Other::Obstacle(Obstacle::Structure(skin(s)))
                && c.distance < 0.0),
            "{all:?}"
        );
    }
    let err = s.check_placed(&caps, 0.0).expect_err("inside collides");
    assert_ne!(err.part, PartId::Needle);
    // The needle may be inside the skin: it is never reported against skin or lungs.
    assert!(
        !all.iter().any(|c| c.part == PartId::Needle
            && c.other == Other::Obstacle(Obstacle::Structure(skin(s))))
    );
}

/// A collision-free configuration with the needle tip in the left lung, the needle
/// crossing the rib cage in the gap between ribs 7 (top 53.5 cm) and 8 (bottom
/// 54.9 cm), by IK from several seeds and approach directions.
pub(crate) fn needle_in_left_lung(s: &Scene) -> (JointVector, Vector3) {
    let inv = s.base_pose().inverse();
    // Middle of the rib ring at x = 0.10 m (between the two ellipses).
    let y_ring = -0.5
        * (0.098 * (1.0f64 - (0.10f64 / 0.17).powi(2)).sqrt()
            + 0.092 * (1.0f64 - (0.10f64 / 0.164).powi(2)).sqrt());
    let tip_y = -0.045;
    for axis in [
        Vector3::new(0.0, 1.0, -0.5),
        Vector3::new(0.0, 1.0, -1.0),
        Vector3::new(0.0, 0.5, -1.0),
        Vector3::new(0.0, 1.0, -0.3),
    ] {
        let a = axis.normalize();
        let tip = Vector3::new(0.10, tip_y, 0.542 + (tip_y - y_ring) * a.z / a.y);
        for seed in 0..4u64 {
            let opts = SolveOptions {
                tol_position: 1e-5,
                tol_orientation: 1e-4,
                seed: 0xC0FFEE + seed,
                ..Default::default()
            };
            let target = Target::Needle {
                tip: (inv * nalgebra::Point3::from(tip)).coords,
                axis: inv.rotation * a,
            };
            let q0 = JointVector::from_column_slice(&[0.0, 0.0, 0.0, 0.3, 0.3, 0.3, 0.05]);
            if let Ok(sol) = solve(&s.robot().model, &q0, &target, &opts)
                && s.check(&sol.q, 0.0).is_ok()
            {
                return (sol.q, a);
            }
        }
    }
    panic!("no collision-free IK solution with the tip in the lung");
}

#[test]
fn needle_tip_in_the_lung_is_allowed_but_the_driver_at_that_depth_is_not() {
    let s = scene();
    let (q, axis) = needle_in_left_lung(s);
    let left = structure(s, "left lung");
    let ns = s.needle_state(&q);
    assert!(ns.tip_inside_skin);
    assert!(
        ns.tip_in.contains(&left) && ns.tip_in.contains(&skin(s)),
        "{:?}",
        ns.tip_in
    );
    // Depth along the needle to the analytic trunk surface (x/0.2)^2 + (y/0.1)^2 = 1.
    let tip = Vector3::from(ns.tip);
    let d = -axis;
    let (a, b, c) = (
        (d.x / 0.2).powi(2) + (d.y / 0.1).powi(2),
        2.0 * (tip.x * d.x / 0.04 + tip.y * d.y / 0.01),
        (tip.x / 0.2).powi(2) + (tip.y / 0.1).powi(2) - 1.0,
    );
    let depth = (-b + (b * b - 4.0 * a * c).sqrt()) / (2.0 * a);
    assert!((ns.depth - depth).abs() < 0.003, "{} vs {depth}", ns.depth);
    let entry = Vector3::from(ns.entry.expect("entry point"));
    assert!(((entry.x / 0.2).powi(2) + (entry.y / 0.1).powi(2) - 1.0).abs() < 0.03);
    // The same depth with the needle driver: collision with the skin.
    let (mut caps, _) = s.place(&q);
    let needle = caps[PartId::Needle.index()];
    caps[PartId::Driver.index()] = Capsule {
        a: needle.a,
        b: needle.b,
        radius: caps[PartId::Driver.index()].radius,
    };
    let err = s.check_placed(&caps, 0.0).expect_err("driver in the body");
    assert_eq!(err.part, PartId::Driver);
    assert_eq!(err.other, Other::Obstacle(Obstacle::Structure(skin(s))));
    // The pair is typed; its text names both sides.
    let pair = err.pair();
    assert_eq!(pair.other_name(s), "skin");
    assert_eq!(pair.display(s).to_string(), "needle driver - skin");
}

#[test]
fn needle_through_a_rib_is_reported_and_between_ribs_is_free() {
    let s = scene();
    let ribs = structure(s, "ribs");
    // Rib 5 spans z 46.5..47.9 cm; at x = 0 its ring spans y -9.8..-9.2 cm.
    let start = Vector3::new(0.0, -0.15, 0.472);
    let hits = s.path_hits(&start, &Vector3::y(), 0.2);
    let rib = &hits[ribs];
    assert!(!rib.needle_allowed);
    let first = rib.first_hit.expect("the path meets rib 5");
    assert!((first - 0.052).abs() < 0.001, "{first}");
    let (e, x) = rib.intervals[0];
    assert!(((x - e) - 0.006).abs() < 0.001, "{:?}", rib.intervals);
    let sk = &hits[skin(s)];
    assert!((sk.first_hit.expect("skin") - 0.05).abs() < 0.0015);
    // As a needle: the check names the ribs.
    let (mut caps, _) = s.place(&JointVector::zeros());
    let r = caps[PartId::Needle.index()].radius;
    caps[PartId::Needle.index()] = Capsule {
        a: start,
        b: Vector3::new(0.0, -0.085, 0.472),
        radius: r,
    };
    let err = s
        .check_placed(&caps, 0.0)
        .expect_err("needle through a rib");
    assert_eq!(
        (err.part, err.other),
        (PartId::Needle, Other::Obstacle(Obstacle::Structure(ribs)))
    );
    // Through the intercostal space between ribs 5 and 6 (z 47.9..49.3 cm): allowed.
    caps[PartId::Needle.index()] = Capsule {
        a: Vector3::new(0.0, -0.15, 0.486),
        b: Vector3::new(0.0, -0.085, 0.486),
        radius: r,
    };
    assert_eq!(s.check_placed(&caps, 0.0), Ok(()));
    let gap = s.path_hits(&Vector3::new(0.0, -0.15, 0.486), &Vector3::y(), 0.065);
    assert!(
        gap[ribs].first_hit.is_none() && gap[ribs].clearance > 0.005,
        "{:?}",
        gap[ribs]
    );
}

#[test]
fn self_collision_of_non_adjacent_parts_is_found() {
    let s = scene();
    let pairs = PartId::self_collision_pairs();
    let mut found = None;
    for i in 0..400 {
        let q = collision::workspace::sample(s, i);
        if let Err(c) = s.check(&q, 0.0)
            && let Other::Part(b) = c.other
        {
            found = Some((q, c.part, b));
            break;
        }
    }
    let (q, a, b) = found.expect("some sample self-collides");
    assert!(pairs.contains(&(a, b)));
    let (caps, _) = s.place(&q);
    let (ca, cb) = (caps[a.index()], caps[b.index()]);
    let (u, v) = closest_segment_segment(&ca.a, &ca.b, &cb.a, &cb.b);
    assert!((ca.at(u) - cb.at(v)).norm() < ca.radius + cb.radius);
}

#[test]
fn min_distance_witnesses_are_consistent() {
    let s = scene();
    for i in [3u64, 17, 29] {
        let q = collision::workspace::sample(s, i);
        let md = s.min_distance(&q);
        for pd in md.parts {
            if pd.distance.is_finite() && pd.distance > 0.0 {
                let gap = (Vector3::from(pd.on_part) - Vector3::from(pd.on_other)).norm();
                assert!(
                    (gap - pd.distance).abs() < 0.002 + 0.05 * pd.distance,
                    "{pd:?} gap {gap}"
                );
            }
            assert!(md.nearest.distance <= pd.distance);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    /// The fast check and the exhaustive exact query agree, and a larger margin never
    /// frees a configuration.
    #[test]
    fn fast_check_agrees_with_exact_queries(u in proptest::collection::vec(0.0f64..1.0, 6)) {
        let s = scene();
        let m = &s.robot().model;
        let q = JointVector::from_fn(|i, _| if i < 6 { m.joint(i).lower + u[i] * (m.joint(i).upper - m.joint(i).lower) } else { 0.0 });
        let fast = s.check(&q, 0.0);
        let all = s.collisions(&q, 0.0);
        prop_assert_eq!(fast.is_err(), !all.is_empty());
        if fast.is_err() {
            prop_assert!(s.check(&q, 0.01).is_err());
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]
    /// The three queries of the one walk over the obstacles agree: the first hit is the
    /// first of all hits, every hit lies at or below the margin and no nearer than its part's
    /// nearest thing, and the exact minimum distance is below the margin exactly when
    /// something is hit (outside the searches' tolerance around the margin).
    #[test]
    fn first_hit_all_hits_and_min_distance_agree(
        u in proptest::collection::vec(0.0f64..1.0, 6),
        margin in 0.0f64..0.02,
    ) {
        let s = scene();
        let m = &s.robot().model;
        let q = JointVector::from_fn(|i, _| if i < 6 { m.joint(i).lower + u[i] * (m.joint(i).upper - m.joint(i).lower) } else { 0.0 });
        let first = s.check(&q, margin);
        let all = s.collisions(&q, margin);
        let md = s.min_distance_exact(&q);
        prop_assert_eq!(first.is_err(), !all.is_empty());
        prop_assert_eq!(first.err().map(|c| c.pair()), all.first().map(|c| c.pair()));
        for c in &all {
            // A span the search could not decide at its finest length counts as touching
            // at the margin (reported at the margin itself).
            prop_assert!(c.distance <= margin, "{:?}", c);
            let near = md.parts[c.part.index()].distance;
            prop_assert!(near <= c.distance + 1e-3 + 0.02 * c.distance.abs(), "{:?} vs {}", c, near);
        }
        let band = 2e-3;
        if md.nearest.distance < margin - band {
            prop_assert!(first.is_err(), "{:?}", md.nearest);
        }
        if md.nearest.distance > margin + band {
            prop_assert!(first.is_ok(), "{:?} {:?}", first, md.nearest);
        }
        prop_assert_eq!(md.nearest.pair().is_some(), md.nearest.distance.is_finite());
    }
}

/// The voxel sides answer the inside test exactly: every structure, points in and
/// around its box (a grid of 20^3 and points within 1 mm of its vertices), the same as
/// parry's projection; and most points far from the surface never reach it.
#[test]
fn the_voxel_sides_agree_with_the_exact_inside_test() {
    use collision::side::{Side, SideGrid};
    let s = scene();
    for (k, st) in s.structures().iter().enumerate() {
        let grid = SideGrid::build(&st.mesh, |p| s.contains_exact(k, p));
        let (lo, hi) = st.mesh.bbox();
        let pad = Vector3::repeat(0.01);
        let (lo, span) = (lo - pad, hi - lo + pad * 2.0);
        let mut points: Vec<Vector3> = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                for l in 0..20 {
                    let f = Vector3::new(i as f64 + 0.37, j as f64 + 0.61, l as f64 + 0.13) / 20.0;
                    points.push(lo + span.component_mul(&f));
                }
            }
        }
        for (n, v) in st.mesh.vertices.iter().enumerate().step_by(7) {
            let d = Vector3::new((n % 3) as f64 - 1.0, (n % 5) as f64 - 2.0, 1.0) * 0.0003;
            points.push(v + d);
        }
        let mut decided = 0;
        for p in &points {
            let exact = s.contains_exact(k, p);
            assert_eq!(s.contains(k, p), exact, "{} at {p:?}", st.name);
            match grid.side(p) {
                Side::Inside => assert!(exact, "{} at {p:?}", st.name),
                Side::Outside => assert!(!exact, "{} at {p:?}", st.name),
                Side::Near => continue,
            }
            decided += 1;
        }
        // The 8 000 box points are mostly away from the surface.
        assert!(
            decided > 4000,
            "{}: {decided} of {} decided",
            st.name,
            points.len()
        );
    }
}
