//! The exact distance between a segment (a capsule's axis) and a triangle mesh, in
//! `f64`, over the mesh's bounding-volume hierarchy.
//!
//! parry 0.31's `closest_points(Segment, TriMesh)` runs its GJK per triangle in `f32`:
//! for a segment lying nearly parallel to a triangle (a thin part along the skin) it
//! reports `Intersecting` for a segment millimetres clear of the mesh, and elsewhere
//! overestimates the distance by up to about 0.4 mm (measured on the MIRD skin against
//! an exhaustive search over every triangle). This module replaces it: the BVH (parry's,
//! only for pruning) gives the candidate triangles, and each segment/triangle distance is
//! the exact minimum of the crossing test, the two end points against the face and the
//! segment against the three edges.

use crate::math::{Vector3, closest_on_triangle, closest_segment_segment, segment_triangle};
use parry3d::partitioning::{BvhNode, TraversalAction};

/// How many pieces a segment is cut into for pruning (a long diagonal segment's box is
/// far larger than the segment; the pieces' boxes follow it).
const PIECES: usize = 8;

/// The nearest points between a segment and a mesh, when nearer than a cap.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct SegmentMesh {
    /// Distance (m): 0 when the segment crosses a triangle.
    pub distance: f64,
    /// The nearest point on the segment.
    pub on_segment: Vector3,
    /// The nearest point on the mesh.
    pub on_mesh: Vector3,
}

/// Exact nearest points between segment `p0 p1` and triangle `abc`.
pub(super) fn segment_triangle_closest(
    p0: &Vector3,
    p1: &Vector3,
    a: &Vector3,
    b: &Vector3,
    c: &Vector3,
) -> SegmentMesh {
    if let Some((t, _)) = segment_triangle(p0, p1, a, b, c) {
        let p = p0 + (p1 - p0) * t;
        return SegmentMesh {
            distance: 0.0,
            on_segment: p,
            on_mesh: p,
        };
    }
    let mut best = SegmentMesh {
        distance: f64::INFINITY,
        on_segment: *p0,
        on_mesh: *a,
    };
    let mut take = |ps: Vector3, pm: Vector3| {
        let d = (ps - pm).norm();
        if d < best.distance {
            best = SegmentMesh {
                distance: d,
                on_segment: ps,
                on_mesh: pm,
            };
        }
    };
    for p in [p0, p1] {
        take(*p, closest_on_triangle(p, a, b, c).0);
    }
    for (u, v) in [(a, b), (b, c), (c, a)] {
        let (s, t) = closest_segment_segment(p0, p1, u, v);
        take(p0 + (p1 - p0) * s, u + (v - u) * t);
    }
    best
}

/// Distance between two axis-aligned boxes (0 when they overlap).
fn box_box(lo: &Vector3, hi: &Vector3, node: &BvhNode) -> f64 {
    let (nlo, nhi) = (node.mins(), node.maxs());
    let gap = |k: usize, l: f32, h: f32| (f64::from(l) - hi[k]).max(lo[k] - f64::from(h)).max(0.0);
    let g = Vector3::new(
        gap(0, nlo.x, nhi.x),
        gap(1, nlo.y, nhi.y),
        gap(2, nlo.z, nhi.z),
    );
    g.norm()
}

/// The exact nearest points between segment `p0 p1` and the mesh (`parry`'s hierarchy
/// over triangles `parry.indices()` of the `f64` vertices `vertices`), or `None` when
/// every triangle is at least `cap` (m) away.
pub(super) fn segment_mesh(
    parry: &parry3d::shape::TriMesh,
    vertices: &[Vector3],
    p0: &Vector3,
    p1: &Vector3,
    cap: f64,
) -> Option<SegmentMesh> {
    // The hierarchy's boxes are in f32: widen the pruning by their rounding.
    const F32_SLACK: f64 = 1e-5;
    let pieces: [(Vector3, Vector3); PIECES] = core::array::from_fn(|k| {
        let a = p0 + (p1 - p0) * (k as f64 / PIECES as f64);
        let b = p0 + (p1 - p0) * ((k + 1) as f64 / PIECES as f64);
        (a.inf(&b), a.sup(&b))
    });
    let indices = parry.indices();
    let mut best: Option<SegmentMesh> = None;
    let mut bound = cap;
    parry.bvh().traverse(|node: &BvhNode| {
        let near = pieces
            .iter()
            .map(|(lo, hi)| box_box(lo, hi, node))
            .fold(f64::INFINITY, f64::min);
        if near - F32_SLACK >= bound {
            return TraversalAction::Prune;
        }
        if let Some(i) = node.leaf_data() {
            let [a, b, c] = indices[i as usize].map(|v| vertices[v as usize]);
            let r = segment_triangle_closest(p0, p1, &a, &b, &c);
            if r.distance < bound {
                bound = r.distance;
                best = Some(r);
                if r.distance == 0.0 {
                    return TraversalAction::EarlyExit;
                }
            }
        }
        TraversalAction::Continue
    });
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_segment_parallel_to_a_face_is_its_height_away() {
        let (a, b, c) = (
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.0, 1.0, 0.0),
        );
        let r = segment_triangle_closest(
            &Vector3::new(0.1, 0.1, 0.004),
            &Vector3::new(0.6, 0.2, 0.004),
            &a,
            &b,
            &c,
        );
        assert!((r.distance - 0.004).abs() < 1e-15, "{r:?}");
        // Crossing the face.
        let r = segment_triangle_closest(
            &Vector3::new(0.2, 0.2, 0.5),
            &Vector3::new(0.2, 0.2, -0.5),
            &a,
            &b,
            &c,
        );
        assert_eq!(r.distance, 0.0);
        assert!((r.on_mesh - Vector3::new(0.2, 0.2, 0.0)).norm() < 1e-15);
        // Edge against edge: the segment passes 0.1 beyond the hypotenuse.
        let s = 0.1 / 2f64.sqrt();
        let r = segment_triangle_closest(
            &Vector3::new(0.5 + s, 0.5 + s, -1.0),
            &Vector3::new(0.5 + s, 0.5 + s, 1.0),
            &a,
            &b,
            &c,
        );
        assert!((r.distance - 0.1).abs() < 1e-12, "{r:?}");
    }
}
