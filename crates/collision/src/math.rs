//! The numeric types of the crate and small geometric helpers.
//!
//! The crate computes in `f64` with the kinematics' nalgebra types ([`Vector3`],
//! [`Pose`]). parry3d 0.31 is built in `f32` and speaks glam types
//! (`parry3d::math::Vector` = `glam::Vec3`); [`to_parry`] and [`from_parry`] convert
//! component-wise (metres in `f32` resolve 0.1 um over a 2 m scene, far below any margin).

pub use kinematics::{Pose, Vector3};

/// parry's vector type (glam `Vec3`, f32).
pub type PVec = parry3d::math::Vector;

/// nalgebra f64 -> parry f32.
#[inline]
pub fn to_parry(v: &Vector3) -> PVec {
    PVec::new(v.x as f32, v.y as f32, v.z as f32)
}

/// parry f32 -> nalgebra f64.
#[inline]
pub fn from_parry(v: PVec) -> Vector3 {
    Vector3::new(v.x as f64, v.y as f64, v.z as f64)
}

/// Bounding box (min, max) of points; (+inf, -inf) for none.
pub fn bbox_of<'a>(pts: impl Iterator<Item = &'a Vector3>) -> (Vector3, Vector3) {
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for p in pts {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    (lo, hi)
}

/// Euclidean distance from `p` to the box `[lo, hi]` (0 inside).
#[inline]
pub fn dist_to_box(p: &Vector3, lo: &Vector3, hi: &Vector3) -> f64 {
    let d = (lo - p).sup(&(p - hi)).sup(&Vector3::zeros());
    d.norm()
}

/// Closest points between segments `p0 p1` and `q0 q1`: returns (s, t) in [0, 1]
/// (Ericson, Real-Time Collision Detection 5.1.9).
pub fn closest_segment_segment(
    p0: &Vector3,
    p1: &Vector3,
    q0: &Vector3,
    q1: &Vector3,
) -> (f64, f64) {
    let d1 = p1 - p0;
    let d2 = q1 - q0;
    let r = p0 - q0;
    let a = d1.dot(&d1);
    let e = d2.dot(&d2);
    let f = d2.dot(&r);
    const EPS: f64 = 1e-18;
    if a <= EPS && e <= EPS {
        return (0.0, 0.0);
    }
    if a <= EPS {
        return (0.0, (f / e).clamp(0.0, 1.0));
    }
    let c = d1.dot(&r);
    if e <= EPS {
        return ((-c / a).clamp(0.0, 1.0), 0.0);
    }
    let b = d1.dot(&d2);
    let denom = a * e - b * b;
    let mut s = if denom > EPS {
        ((b * f - c * e) / denom).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let mut t = (b * s + f) / e;
    if t < 0.0 {
        t = 0.0;
        s = (-c / a).clamp(0.0, 1.0);
    } else if t > 1.0 {
        t = 1.0;
        s = ((b - c) / a).clamp(0.0, 1.0);
    }
    (s, t)
}

/// Where the closest point of a triangle lies (for the angle-weighted pseudo-normal).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TriFeature {
    /// Vertex 0, 1 or 2.
    Vertex(u8),
    /// Edge (0,1), (1,2) or (2,0), numbered by its first corner.
    Edge(u8),
    /// The interior of the face.
    Face,
}

/// Closest point on triangle `abc` to `p` and the feature it lies on (Ericson 5.1.5).
pub fn closest_on_triangle(
    p: &Vector3,
    a: &Vector3,
    b: &Vector3,
    c: &Vector3,
) -> (Vector3, TriFeature) {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return (*a, TriFeature::Vertex(0));
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return (*b, TriFeature::Vertex(1));
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (a + ab * v, TriFeature::Edge(0));
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return (*c, TriFeature::Vertex(2));
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (a + ac * w, TriFeature::Edge(2));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (b + (c - b) * w, TriFeature::Edge(1));
    }
    let denom = 1.0 / (va + vb + vc);
    let v = vb * denom;
    let w = vc * denom;
    (a + ab * v + ac * w, TriFeature::Face)
}

/// Segment–triangle intersection (Möller–Trumbore): the parameter `t` in [0, 1] along
/// `p0 -> p1` where it crosses triangle `abc`, and whether it enters (the segment
/// direction is against the outward normal).
pub fn segment_triangle(
    p0: &Vector3,
    p1: &Vector3,
    a: &Vector3,
    b: &Vector3,
    c: &Vector3,
) -> Option<(f64, bool)> {
    let d = p1 - p0;
    let e1 = b - a;
    let e2 = c - a;
    let h = d.cross(&e2);
    let det = e1.dot(&h);
    if det.abs() < 1e-300 {
        return None;
    }
    let inv = 1.0 / det;
    let s = p0 - a;
    let u = inv * s.dot(&h);
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let qv = s.cross(&e1);
    let v = inv * d.dot(&qv);
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let t = inv * e2.dot(&qv);
    if !(0.0..=1.0).contains(&t) {
        return None;
    }
    let n = e1.cross(&e2);
    Some((t, d.dot(&n) < 0.0))
}

/// Calls `f` with each face neighbour (up to six) of voxel `(i, j, k)` in a grid of `n`
/// voxels per axis: the step of the grids' flood fills.
pub fn face_neighbours(
    n: [usize; 3],
    [i, j, k]: [usize; 3],
    mut f: impl FnMut(usize, usize, usize),
) {
    if i > 0 {
        f(i - 1, j, k);
    }
    if i + 1 < n[0] {
        f(i + 1, j, k);
    }
    if j > 0 {
        f(i, j - 1, k);
    }
    if j + 1 < n[1] {
        f(i, j + 1, k);
    }
    if k > 0 {
        f(i, j, k - 1);
    }
    if k + 1 < n[2] {
        f(i, j, k + 1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_segment_crossing() {
        let (s, t) = closest_segment_segment(
            &Vector3::new(-1.0, 0.0, 0.0),
            &Vector3::new(1.0, 0.0, 0.0),
            &Vector3::new(0.0, -1.0, 1.0),
            &Vector3::new(0.0, 1.0, 1.0),
        );
        assert!((s - 0.5).abs() < 1e-12 && (t - 0.5).abs() < 1e-12);
    }

    #[test]
    fn triangle_closest_regions() {
        let a = Vector3::new(0.0, 0.0, 0.0);
        let b = Vector3::new(1.0, 0.0, 0.0);
        let c = Vector3::new(0.0, 1.0, 0.0);
        let (p, f) = closest_on_triangle(&Vector3::new(0.2, 0.2, 1.0), &a, &b, &c);
        assert_eq!(f, TriFeature::Face);
        assert!((p - Vector3::new(0.2, 0.2, 0.0)).norm() < 1e-12);
        let (_, f) = closest_on_triangle(&Vector3::new(-1.0, -1.0, 0.0), &a, &b, &c);
        assert_eq!(f, TriFeature::Vertex(0));
        let (p, f) = closest_on_triangle(&Vector3::new(1.0, 1.0, 0.0), &a, &b, &c);
        assert_eq!(f, TriFeature::Edge(1));
        assert!((p - Vector3::new(0.5, 0.5, 0.0)).norm() < 1e-12);
        let hit = segment_triangle(
            &Vector3::new(0.2, 0.2, 1.0),
            &Vector3::new(0.2, 0.2, -1.0),
            &a,
            &b,
            &c,
        );
        assert_eq!(hit, Some((0.5, true)));
    }
}
