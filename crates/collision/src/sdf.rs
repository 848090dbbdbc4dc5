//! A conservative signed distance field of a group of closed meshes, sampled on a
//! regular grid and read by trilinear interpolation.
//!
//! Let `F(x) = min_i f_i(x)` be the minimum of the signed distances (negative inside)
//! of the group's meshes; `F` is 1-Lipschitz. Each grid node stores `g(node) <= F(node)`:
//!
//! - in the narrow band `|f_i| <= beta` (`beta = 1.5 h`) the exact distance to the
//!   nearest triangle, signed by the angle-weighted pseudo-normal of the nearest feature
//!   (Baerentzen & Aanaes), so `g = F` there;
//! - elsewhere the sign comes from a flood fill from the grid boundary (the band is a
//!   wall no 6-connected path crosses, since `beta >= h / 2`) and the magnitude from an
//!   exact Euclidean distance transform `e` to the band nodes:
//!   outside `g = max(beta, e - h sqrt(3) / 2)`, inside `g = -(e + beta)`; both are
//!   proven lower bounds (the grid node nearest to a surface point is a band node).
//!
//! [`SdfGrid::lower_bound`] returns `trilinear(g)(x) - h sqrt(3) / 2 <= F(x)` (a convex
//! combination of corner values, each within `|x - corner|` of `F(x)`), and beyond the
//! grid the distance to the bounding box of the meshes. [`SdfGrid::estimate`] is the
//! plain trilinear value (for velocity scaling; error about `h^2` curvature terms near
//! the surface, an underestimate far away).

use crate::math::{
    TriFeature, Vector3, bbox_of, closest_on_triangle, dist_to_box, face_neighbours,
};
use crate::mesh::TriMesh;
use parry3d::query::PointQuery;
use std::collections::{HashMap, VecDeque};

/// A signed distance field of the union of some closed meshes.
#[derive(Clone, Debug)]
pub struct SdfGrid {
    lo: Vector3,
    h: f64,
    n: [usize; 3],
    vals: Vec<[f32; 2]>,
    content_lo: Vector3,
    content_hi: Vector3,
    delta: f64,
}

impl SdfGrid {
    /// Builds the field of the union of `meshes` (closed, outward) with grid step `h`
    /// (m) over their bounding box padded by `pad` (m, at least `2 h`).
    ///
    /// Nodes outside the meshes within `exact_band` (m) of them get the exact distance
    /// (parry point projection, pseudo-normal sign), so [`Self::upper_bound`] is finite
    /// there: set it to the largest part radius + margin checked against this field plus
    /// `2 * delta`.
    pub fn build(meshes: &[&TriMesh], h: f64, pad: f64, exact_band: f64) -> SdfGrid {
        let (clo, chi) = bbox_of(meshes.iter().flat_map(|m| m.vertices.iter()));
        let pad = pad.max(3.0 * h);
        let lo = clo - Vector3::repeat(pad);
        let hi = chi + Vector3::repeat(pad);
        let nv = ((hi - lo) / h).map(|v| v.ceil() as usize + 1);
        let n = [nv.x, nv.y, nv.z];
        let total = n[0] * n[1] * n[2];
        let per_mesh: Vec<Vec<[f32; 2]>> = {
            use rayon::prelude::*;
            meshes
                .par_iter()
                .map(|m| mesh_field(m, lo, h, n, exact_band))
                .collect()
        };
        let mut vals = vec![[f32::INFINITY; 2]; total];
        for f in per_mesh {
            for (v, w) in vals.iter_mut().zip(f) {
                v[0] = v[0].min(w[0]);
                v[1] = v[1].min(w[1]);
            }
        }
        SdfGrid {
            lo,
            h,
            n,
            vals,
            content_lo: clo,
            content_hi: chi,
            delta: h * 3f64.sqrt() / 2.0,
        }
    }

    /// Grid step (m).
    pub fn step(&self) -> f64 {
        self.h
    }

    /// The conservatism of [`Self::lower_bound`] inside the grid: `h sqrt(3) / 2` (m).
    pub fn delta(&self) -> f64 {
        self.delta
    }

    /// Number of nodes per axis.
    pub fn dims(&self) -> [usize; 3] {
        self.n
    }

    /// Bounding box of the meshes.
    pub fn content_box(&self) -> (Vector3, Vector3) {
        (self.content_lo, self.content_hi)
    }

    #[inline(always)]
    fn cell(&self, p: &Vector3) -> Option<([usize; 3], [f64; 3])> {
        let g = (p - self.lo) / self.h;
        let mut i = [0usize; 3];
        let mut t = [0f64; 3];
        for a in 0..3 {
            let v = g[a];
            if !(v >= 0.0 && v < (self.n[a] - 1) as f64) {
                return None;
            }
            let f = v.floor();
            i[a] = f as usize;
            t[a] = v - f;
        }
        Some((i, t))
    }

    /// `sum_i w_i |x - c_i| <= sqrt(sum_i w_i |x - c_i|^2) = h sqrt(sum_a t_a (1 - t_a))`
    /// (Jensen): the trilinear interpolation error bound at fractions `t`, at most
    /// [`Self::delta`] (cell centre), 0 at nodes.
    #[inline(always)]
    fn spread(&self, t: &[f64; 3]) -> f64 {
        self.h * (t[0] * (1.0 - t[0]) + t[1] * (1.0 - t[1]) + t[2] * (1.0 - t[2])).sqrt()
    }

    #[inline(always)]
    fn trilinear(&self, i: [usize; 3], t: [f64; 3]) -> f64 {
        let sx = 1;
        let sy = self.n[0];
        let sz = self.n[0] * self.n[1];
        let base = i[0] + i[1] * sy + i[2] * sz;
        let v = |o: usize| self.vals[base + o][0] as f64;
        let c00 = v(0) + (v(sx) - v(0)) * t[0];
        let c10 = v(sy) + (v(sy + sx) - v(sy)) * t[0];
        let c01 = v(sz) + (v(sz + sx) - v(sz)) * t[0];
        let c11 = v(sz + sy) + (v(sz + sy + sx) - v(sz + sy)) * t[0];
        let c0 = c00 + (c10 - c00) * t[1];
        let c1 = c01 + (c11 - c01) * t[1];
        c0 + (c1 - c0) * t[2]
    }

    /// A proven lower bound of the group's signed distance at `p` (m).
    #[inline]
    pub fn lower_bound(&self, p: &Vector3) -> f64 {
        match self.cell(p) {
            Some((i, t)) => self.trilinear(i, t) - self.spread(&t),
            None => dist_to_box(p, &self.content_lo, &self.content_hi),
        }
    }

    /// A proven upper bound of the group's signed distance at `p` (m), `+inf` where the
    /// grid holds only lower bounds (far outside) or beyond the grid. Nodes in the band
    /// (`|g| < beta`) are exact; nodes deep inside are at most `-beta`.
    #[inline]
    pub fn upper_bound(&self, p: &Vector3) -> f64 {
        match self.cell(p) {
            Some((i, t)) => {
                let sy = self.n[0];
                let sz = self.n[0] * self.n[1];
                let base = i[0] + i[1] * sy + i[2] * sz;
                let u = |o: usize| self.vals[base + o][1] as f64;
                let c00 = u(0) + (u(1) - u(0)) * t[0];
                let c10 = u(sy) + (u(sy + 1) - u(sy)) * t[0];
                let c01 = u(sz) + (u(sz + 1) - u(sz)) * t[0];
                let c11 = u(sz + sy) + (u(sz + sy + 1) - u(sz + sy)) * t[0];
                let c0 = c00 + (c10 - c00) * t[1];
                let c1 = c01 + (c11 - c01) * t[1];
                let v = c0 + (c1 - c0) * t[2] + self.spread(&t);
                if v.is_nan() { f64::INFINITY } else { v }
            }
            None => f64::INFINITY,
        }
    }

    /// The interpolated signed distance at `p` (m): the best estimate, not a bound.
    #[inline]
    pub fn estimate(&self, p: &Vector3) -> f64 {
        match self.cell(p) {
            Some((i, t)) => self.trilinear(i, t),
            None => dist_to_box(p, &self.content_lo, &self.content_hi),
        }
    }

    /// Unit gradient of the estimate at `p` (outward direction), by central differences.
    pub fn gradient(&self, p: &Vector3) -> Vector3 {
        let e = 0.5 * self.h;
        let g = Vector3::new(
            self.estimate(&(p + Vector3::x() * e)) - self.estimate(&(p - Vector3::x() * e)),
            self.estimate(&(p + Vector3::y() * e)) - self.estimate(&(p - Vector3::y() * e)),
            self.estimate(&(p + Vector3::z() * e)) - self.estimate(&(p - Vector3::z() * e)),
        );
        let l = g.norm();
        if l > 0.0 { g / l } else { Vector3::z() }
    }
}

/// The (lower bound, upper bound) node values of one closed mesh.
fn mesh_field(
    mesh: &TriMesh,
    lo: Vector3,
    h: f64,
    n: [usize; 3],
    exact_band: f64,
) -> Vec<[f32; 2]> {
    let total = n[0] * n[1] * n[2];
    let idx = |i: usize, j: usize, k: usize| (k * n[1] + j) * n[0] + i;
    let beta = 1.5 * h;
    // Pseudo-normals: faces, edges (sum of the two faces), vertices (angle-weighted).
    let nt = mesh.triangles.len();
    let mut face_n = Vec::with_capacity(nt);
    let mut vert_n = vec![Vector3::zeros(); mesh.vertices.len()];
    let mut edge_n: HashMap<(u32, u32), Vector3> = HashMap::new();
    for t in 0..nt {
        let [a, b, c] = mesh.corners(t);
        let f = (b - a).cross(&(c - a));
        let fl = f.norm();
        let f = if fl > 0.0 { f / fl } else { f };
        face_n.push(f);
        let tri = mesh.triangles[t];
        let p = [a, b, c];
        for k in 0..3 {
            let e1 = p[(k + 1) % 3] - p[k];
            let e2 = p[(k + 2) % 3] - p[k];
            let cosang = (e1.dot(&e2) / (e1.norm() * e2.norm())).clamp(-1.0, 1.0);
            vert_n[tri[k] as usize] += f * cosang.acos();
            let (u, v) = (tri[k], tri[(k + 1) % 3]);
            *edge_n
                .entry((u.min(v), u.max(v)))
                .or_insert_with(Vector3::zeros) += f;
        }
    }
    // Narrow band: exact unsigned distance and pseudo-normal sign.
    let mut band = vec![f64::INFINITY; total];
    for (t, fnormal) in face_n.iter().enumerate() {
        let [a, b, c] = mesh.corners(t);
        let tlo = a.inf(&b).inf(&c) - Vector3::repeat(beta);
        let thi = a.sup(&b).sup(&c) + Vector3::repeat(beta);
        let i0 = ((tlo - lo) / h).map(|v| v.ceil().max(0.0) as usize);
        let i1 = ((thi - lo) / h).map(|v| v.floor().max(0.0) as usize);
        let tri = mesh.triangles[t];
        for k in i0.z..=i1.z.min(n[2] - 1) {
            for j in i0.y..=i1.y.min(n[1] - 1) {
                for i in i0.x..=i1.x.min(n[0] - 1) {
                    let p = lo + Vector3::new(i as f64, j as f64, k as f64) * h;
                    let (cp, feat) = closest_on_triangle(&p, &a, &b, &c);
                    let d = (p - cp).norm();
                    let slot = &mut band[idx(i, j, k)];
                    if d < slot.abs() && d <= beta {
                        let pn = match feat {
                            TriFeature::Face => *fnormal,
                            TriFeature::Vertex(v) => vert_n[tri[v as usize] as usize],
                            TriFeature::Edge(e) => {
                                let (u, v) = (tri[e as usize], tri[(e as usize + 1) % 3]);
                                edge_n[&(u.min(v), u.max(v))]
                            }
                        };
                        *slot = if (p - cp).dot(&pn) < 0.0 { -d } else { d };
                    }
                }
            }
        }
    }
    // Flood fill the outside from the grid boundary through non-band nodes.
    let mut outside = vec![false; total];
    let mut queue = VecDeque::new();
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                let on_boundary =
                    i == 0 || j == 0 || k == 0 || i == n[0] - 1 || j == n[1] - 1 || k == n[2] - 1;
                let id = idx(i, j, k);
                if on_boundary && band[id].is_infinite() {
                    outside[id] = true;
                    queue.push_back((i, j, k));
                }
            }
        }
    }
    while let Some((i, j, k)) = queue.pop_front() {
        face_neighbours(n, [i, j, k], |i, j, k| {
            let id = idx(i, j, k);
            if !outside[id] && band[id].is_infinite() {
                outside[id] = true;
                queue.push_back((i, j, k));
            }
        });
    }
    // Exact EDT (squared, node units) to the band nodes, separable (Felzenszwalb).
    let mut d2: Vec<f64> = band
        .iter()
        .map(|b| if b.is_finite() { 0.0 } else { 1e20 })
        .collect();
    let mut line = Vec::new();
    let mut out = Vec::new();
    for axis in 0..3 {
        let (a1, a2) = match axis {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        for u in 0..n[a1] {
            for v in 0..n[a2] {
                let at = |w: usize| {
                    let mut c = [0usize; 3];
                    c[axis] = w;
                    c[a1] = u;
                    c[a2] = v;
                    idx(c[0], c[1], c[2])
                };
                line.clear();
                line.extend((0..n[axis]).map(|w| d2[at(w)]));
                edt_1d(&line, &mut out);
                for (w, &val) in out.iter().enumerate() {
                    d2[at(w)] = val;
                }
            }
        }
    }
    let half_diag = h * 3f64.sqrt() / 2.0;
    // Exact values (parry, pseudo-normal sign) for the outside nodes within the wide band.
    let pm = parry3d::shape::TriMesh::with_flags(
        mesh.vertices.iter().map(crate::math::to_parry).collect(),
        mesh.triangles.clone(),
        parry3d::shape::TriMeshFlags::ORIENTED,
    )
    .ok();
    let slice = n[0] * n[1];
    let mut out: Vec<[f32; 2]> = vec![[0.0; 2]; total];
    {
        use rayon::prelude::*;
        out.par_chunks_mut(slice)
            .enumerate()
            .for_each(|(k, chunk)| {
                let id = parry3d::math::Pose::IDENTITY;
                for (o, slot) in chunk.iter_mut().enumerate() {
                    let node = k * slice + o;
                    if band[node].is_finite() {
                        let b = band[node] as f32;
                        *slot = [b, b];
                        continue;
                    }
                    let e = d2[node].sqrt() * h;
                    if !outside[node] {
                        // Deep inside: F <= -(e - half_diag) and F >= -(e + beta).
                        *slot = [-(e + beta) as f32, (-(e - half_diag)).min(-beta) as f32];
                        continue;
                    }
                    if let Some(pm) = &pm
                        && e - half_diag <= exact_band
                    {
                        let i = o % n[0];
                        let j = o / n[0];
                        let p = lo + Vector3::new(i as f64, j as f64, k as f64) * h;
                        let proj = pm.project_point(&id, crate::math::to_parry(&p), false);
                        let d = (crate::math::from_parry(proj.point) - p).norm();
                        let d = if proj.is_inside { -d } else { d };
                        *slot = [d as f32, d as f32];
                        continue;
                    }
                    *slot = [beta.max(e - half_diag) as f32, (e + beta) as f32];
                }
            });
    }
    out
}

/// 1-D squared distance transform of a sampled function (Felzenszwalb & Huttenlocher).
fn edt_1d(f: &[f64], out: &mut Vec<f64>) {
    let n = f.len();
    out.clear();
    out.resize(n, 0.0);
    let mut v = vec![0usize; n];
    let mut z = vec![0f64; n + 1];
    let mut k = 0usize;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    let sect = |q: usize, p: usize| {
        ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * q as f64 - 2.0 * p as f64)
    };
    for q in 1..n {
        let mut s = sect(q, v[k]);
        while s <= z[k] {
            k -= 1;
            s = sect(q, v[k]);
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f64::INFINITY;
    }
    k = 0;
    for (q, o) in out.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        let d = q as f64 - p as f64;
        *o = d * d + f[p];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edt_matches_brute_force() {
        let f: Vec<f64> = [1e20, 0.0, 1e20, 1e20, 1e20, 0.0, 1e20, 1e20].to_vec();
        let mut out = Vec::new();
        edt_1d(&f, &mut out);
        let brute: Vec<f64> = (0..f.len())
            .map(|q| {
                (0..f.len())
                    .map(|p| ((q as f64 - p as f64).powi(2)) + f[p])
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        assert_eq!(out, brute);
    }

    #[test]
    fn box_field_is_a_lower_bound_and_tight_near_the_surface() {
        let raw = crate::mesh::RawMesh::cuboid([0.0; 3], [0.2; 3]);
        let (m, _) = TriMesh::from_raw(&raw, &Default::default()).expect("cube");
        let g = SdfGrid::build(&[&m], 0.01, 0.05, 0.03);
        let exact = |p: &Vector3| {
            let c = Vector3::repeat(0.1);
            let q = (p - c).abs() - Vector3::repeat(0.1);
            q.sup(&Vector3::zeros()).norm() + q.max().min(0.0)
        };
        for i in 0..40 {
            let p = Vector3::new(
                -0.1 + 0.01 * i as f64,
                0.05 + 0.003 * i as f64,
                0.13 - 0.002 * i as f64,
            );
            let lb = g.lower_bound(&p);
            assert!(lb <= exact(&p) + 1e-6, "{p:?}: {lb} > {}", exact(&p));
            assert!(
                lb >= exact(&p) - 0.03,
                "{p:?}: {lb} far below {}",
                exact(&p)
            );
        }
        assert!(g.estimate(&Vector3::repeat(0.1)) < -0.05);
        assert!((g.estimate(&Vector3::new(0.25, 0.1, 0.1)) - 0.05).abs() < 0.01);
    }
}
