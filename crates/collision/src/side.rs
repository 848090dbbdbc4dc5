//! Which side of a closed mesh a point lies on, from a voxel grid where the surface is
//! far: the fast path of [`Scene::contains`](crate::Scene::contains).
//!
//! The exact inside test (parry's point projection with pseudo-normals) must find the
//! nearest triangle; from a point far from the surface that search visits much of the
//! mesh's hierarchy. In the 400 Hz loop such a search at a new configuration, with the
//! mesh's data out of the caches, took 150-500 us (the ribs' box holds the lungs, so a
//! needle tip in a lung is far from every rib yet inside their box).
//!
//! [`SideGrid`] labels the voxels of the mesh's padded bounding box:
//!
//! - **near**: the voxel's closed box meets a triangle's bounding box (grown by a small
//!   slack), so the surface may pass through it;
//! - every other voxel belongs to a 6-connected component of voxels that the surface
//!   does not meet. The union of such a component's closed boxes is connected and holds
//!   no surface point, so all of it lies on one side: **outside** when the component
//!   reaches the grid's boundary (beyond the mesh's box), otherwise the side the exact
//!   test gives at one voxel centre of the component (inner cavities come out right).
//!
//! A query reads one byte: inside and outside are exact answers; near leaves the
//! question to the exact test, which is cheap there (the nearest triangle is close).

use crate::math::{Vector3, bbox_of, face_neighbours};
use crate::mesh::TriMesh;

/// How many voxels the grid has along the mesh's longest side, at most.
const MAX_CELLS: f64 = 96.0;
/// The smallest voxel (m).
const MIN_STEP: f64 = 0.002;
/// Slack (m) added around each triangle's box: covers the f32 rounding of the exact
/// test's vertices (about 1e-7 m at these sizes).
const SLACK: f64 = 1e-6;

/// The side of the surface a point lies on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// Inside the closed mesh.
    Inside,
    /// Outside it.
    Outside,
    /// In a voxel the surface may cross: ask the exact test.
    Near,
}

const OUTSIDE: u8 = 0;
const INSIDE: u8 = 1;
const NEAR: u8 = 2;
const UNSET: u8 = 3;

/// Voxel side labels of one closed mesh (one byte per voxel).
#[derive(Clone, Debug)]
pub struct SideGrid {
    lo: Vector3,
    h: f64,
    n: [usize; 3],
    label: Vec<u8>,
}

impl SideGrid {
    /// Labels the voxels of `mesh` (closed, outward). `exact_inside` is the exact inside
    /// test, called once per enclosed component of surface-free voxels.
    pub fn build(mesh: &TriMesh, exact_inside: impl Fn(&Vector3) -> bool) -> SideGrid {
        let (mlo, mhi) = bbox_of(mesh.vertices.iter());
        let extent = (mhi - mlo).max();
        let h = (extent / MAX_CELLS).max(MIN_STEP);
        // At least one voxel of padding beyond the triangles' boxes on every side: the
        // boundary voxels are surface-free and outside the mesh's box.
        let lo = mlo - Vector3::repeat(h + 2.0 * SLACK);
        let nv = ((mhi - lo) / h).map(|v| v.floor() as usize + 3);
        let n = [nv.x, nv.y, nv.z];
        let idx = |i: usize, j: usize, k: usize| (k * n[1] + j) * n[0] + i;
        let mut label = vec![UNSET; n[0] * n[1] * n[2]];
        let cell = |v: f64, a: usize| (((v - lo[a]) / h).floor().max(0.0) as usize).min(n[a] - 1);
        for t in 0..mesh.len() {
            let [a, b, c] = mesh.corners(t);
            let tlo = a.inf(&b).inf(&c) - Vector3::repeat(SLACK);
            let thi = a.sup(&b).sup(&c) + Vector3::repeat(SLACK);
            for k in cell(tlo.z, 2)..=cell(thi.z, 2) {
                for j in cell(tlo.y, 1)..=cell(thi.y, 1) {
                    for i in cell(tlo.x, 0)..=cell(thi.x, 0) {
                        label[idx(i, j, k)] = NEAR;
                    }
                }
            }
        }
        // The components of surface-free voxels, each given its side.
        let mut stack = Vec::new();
        for start in 0..label.len() {
            if label[start] != UNSET {
                continue;
            }
            let (si, sj, sk) = (start % n[0], (start / n[0]) % n[1], start / (n[0] * n[1]));
            let on_boundary = |i: usize, j: usize, k: usize| {
                i == 0 || j == 0 || k == 0 || i == n[0] - 1 || j == n[1] - 1 || k == n[2] - 1
            };
            // Scanning in index order, the outer component is met first, at voxel 0.
            let side = if on_boundary(si, sj, sk) {
                OUTSIDE
            } else {
                let centre =
                    lo + Vector3::new(si as f64 + 0.5, sj as f64 + 0.5, sk as f64 + 0.5) * h;
                if exact_inside(&centre) {
                    INSIDE
                } else {
                    OUTSIDE
                }
            };
            label[start] = side;
            stack.push((si, sj, sk));
            while let Some((i, j, k)) = stack.pop() {
                face_neighbours(n, [i, j, k], |i, j, k| {
                    let id = idx(i, j, k);
                    if label[id] == UNSET {
                        label[id] = side;
                        stack.push((i, j, k));
                    }
                });
            }
        }
        SideGrid { lo, h, n, label }
    }

    /// The side of `p`: exact for [`Side::Inside`] and [`Side::Outside`]; points beyond
    /// the grid are outside; a non-finite point is [`Side::Near`].
    pub fn side(&self, p: &Vector3) -> Side {
        let mut i = [0usize; 3];
        for a in 0..3 {
            let v = (p[a] - self.lo[a]) / self.h;
            if !v.is_finite() {
                return Side::Near;
            }
            if v < 0.0 || v >= self.n[a] as f64 {
                return Side::Outside;
            }
            i[a] = v as usize;
        }
        match self.label[(i[2] * self.n[1] + i[1]) * self.n[0] + i[0]] {
            INSIDE => Side::Inside,
            OUTSIDE => Side::Outside,
            _ => Side::Near,
        }
    }

    /// How many voxels are inside, outside and near the surface.
    pub fn counts(&self) -> [usize; 3] {
        let mut c = [0; 3];
        for &l in &self.label {
            c[usize::from(l.min(NEAR))] += 1;
        }
        [c[1], c[0], c[2]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed, outward box `[lo, lo] - [hi, hi]`.
    fn cube(lo: f64, hi: f64) -> TriMesh {
        let raw = crate::mesh::RawMesh::cuboid([lo; 3], [hi; 3]);
        TriMesh::from_raw(&raw, &Default::default()).expect("box").0
    }

    fn in_box(p: &Vector3, lo: f64, hi: f64) -> bool {
        (0..3).all(|a| p[a] > lo && p[a] < hi)
    }

    #[test]
    fn a_hollow_box_has_its_cavity_outside() {
        // A 0.2 m box with a 0.1 m cavity (inner faces inward).
        let mut m = cube(-0.1, 0.1);
        let mut inner = cube(-0.05, 0.05);
        inner.flip();
        m.append(&inner);
        let truth = |p: &Vector3| in_box(p, -0.1, 0.1) && !in_box(p, -0.05, 0.05);
        let calls = std::cell::Cell::new(0);
        let g = SideGrid::build(&m, |p| {
            calls.set(calls.get() + 1);
            truth(p)
        });
        // One exact call per enclosed component: the shell's wall and the cavity.
        assert_eq!(calls.get(), 2);
        let [inside, outside, near] = g.counts();
        assert!(inside > 0 && outside > 0 && near > 0, "{:?}", g.counts());
        let mut decided = 0;
        for k in 0..4000 {
            let f = |s: u32| ((k * 7919 + s * 104_729) % 1000) as f64 / 1000.0 * 0.3 - 0.15;
            let p = Vector3::new(f(1), f(2), f(3));
            match g.side(&p) {
                Side::Inside => assert!(truth(&p), "{p:?}"),
                Side::Outside => assert!(!truth(&p), "{p:?}"),
                Side::Near => continue,
            }
            decided += 1;
        }
        assert!(decided > 3000, "{decided}");
        assert_eq!(g.side(&Vector3::zeros()), Side::Outside);
        assert_eq!(g.side(&Vector3::new(0.075, 0.0, 0.0)), Side::Inside);
        assert_eq!(g.side(&Vector3::repeat(1.0)), Side::Outside);
        assert_eq!(g.side(&Vector3::new(f64::NAN, 0.0, 0.0)), Side::Near);
    }
}
