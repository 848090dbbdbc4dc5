//! The volume type: a regular 3D grid of values in patient coordinates (LPS, mm).
//!
//! Voxel `(i, j, k)` (i fastest in memory, then j, then k) has its centre at
//!
//! ```text
//! p_LPS = origin + D * diag(spacing) * [i, j, k]^T        (mm)
//! [i, j, k]^T = diag(spacing)^-1 * D^T * (p_LPS - origin)  (D orthonormal)
//! ```
//!
//! where the columns of `D` (the direction cosines) are the unit LPS directions of the
//! i, j and k axes. LPS: +x toward the patient's left, +y posterior, +z toward the head
//! (DICOM's patient coordinate system).

use nalgebra::{Matrix3, Matrix4, Vector3};

/// Where the voxels of a volume are in patient space.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    /// Number of voxels along i, j, k.
    pub dims: [usize; 3],
    /// Voxel spacing along i, j, k (mm, > 0).
    pub spacing: [f64; 3],
    /// LPS position of the centre of voxel (0, 0, 0) (mm).
    pub origin: Vector3<f64>,
    /// Columns: unit LPS directions of the i, j, k axes (orthonormal).
    pub direction: Matrix3<f64>,
}

impl Grid {
    /// An axis-aligned grid (identity direction cosines).
    pub fn axis_aligned(dims: [usize; 3], spacing: [f64; 3], origin: [f64; 3]) -> Grid {
        Grid {
            dims,
            spacing,
            origin: Vector3::from(origin),
            direction: Matrix3::identity(),
        }
    }

    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// Whether the grid has no voxel.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Linear index of voxel `(i, j, k)`.
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }

    /// Voxel coordinates of a linear index.
    #[inline]
    pub fn ijk(&self, idx: usize) -> [usize; 3] {
        let i = idx % self.dims[0];
        let j = (idx / self.dims[0]) % self.dims[1];
        [i, j, idx / (self.dims[0] * self.dims[1])]
    }

    /// The 4x4 voxel-to-patient transform (homogeneous; maps `[i, j, k, 1]` to LPS mm).
    pub fn affine(&self) -> Matrix4<f64> {
        let m = self.direction * Matrix3::from_diagonal(&Vector3::from(self.spacing));
        let mut a = Matrix4::identity();
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&m);
        a.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.origin);
        a
    }

    /// LPS position (mm) of continuous voxel coordinates.
    #[inline]
    pub fn to_lps(&self, ijk: &Vector3<f64>) -> Vector3<f64> {
        self.origin + self.direction * ijk.component_mul(&Vector3::from(self.spacing))
    }

    /// Continuous voxel coordinates of an LPS position (mm).
    #[inline]
    pub fn to_ijk(&self, p: &Vector3<f64>) -> Vector3<f64> {
        (self.direction.transpose() * (p - self.origin)).component_div(&Vector3::from(self.spacing))
    }

    /// The voxel nearest to an LPS position, if inside the grid.
    pub fn nearest(&self, p: &Vector3<f64>) -> Option<[usize; 3]> {
        let c = self.to_ijk(p);
        let mut out = [0usize; 3];
        for a in 0..3 {
            let r = c[a].round();
            if !(r >= 0.0 && r < self.dims[a] as f64) {
                return None;
            }
            out[a] = r as usize;
        }
        Some(out)
    }

    /// The voxel index ranges (per axis, clipped to the grid) of the voxels whose
    /// centres may lie in the box between the LPS corners `a` and `b` (mm).
    pub fn index_ranges(&self, a: &Vector3<f64>, b: &Vector3<f64>) -> [std::ops::Range<usize>; 3] {
        let (lo, hi) = (self.to_ijk(a), self.to_ijk(b));
        std::array::from_fn(|ax| {
            let (l, h) = (lo[ax].min(hi[ax]).floor(), lo[ax].max(hi[ax]).ceil());
            (l.max(0.0) as usize)..((h + 1.0).max(0.0) as usize).min(self.dims[ax])
        })
    }

    /// Smallest and largest LPS corner of the voxel centres' bounding box (mm).
    pub fn lps_bounds(&self) -> (Vector3<f64>, Vector3<f64>) {
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for c in 0..8 {
            let v = Vector3::new(
                if c & 1 == 0 {
                    0.0
                } else {
                    self.dims[0] as f64 - 1.0
                },
                if c & 2 == 0 {
                    0.0
                } else {
                    self.dims[1] as f64 - 1.0
                },
                if c & 4 == 0 {
                    0.0
                } else {
                    self.dims[2] as f64 - 1.0
                },
            );
            let p = self.to_lps(&v);
            lo = lo.inf(&p);
            hi = hi.sup(&p);
        }
        (lo, hi)
    }

    /// Checks that dims, spacing and direction cosines make a valid grid.
    pub fn validate(&self) -> Result<(), String> {
        if self.dims.contains(&0) {
            return Err(format!("empty grid {:?}", self.dims));
        }
        if !self.spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(format!(
                "spacing {:?} must be finite and positive",
                self.spacing
            ));
        }
        if !self.origin.iter().all(|v| v.is_finite()) {
            return Err("origin is not finite".into());
        }
        let e = (self.direction.transpose() * self.direction - Matrix3::identity()).amax();
        if e.is_nan() || e >= 1e-3 {
            return Err(format!(
                "direction cosines are not orthonormal (|D^T D - I| = {e:.2e})"
            ));
        }
        Ok(())
    }
}

/// A CT (or label) volume: values on a [`Grid`], in HU for a CT.
#[derive(Clone, Debug, PartialEq)]
pub struct Volume {
    /// The grid.
    pub grid: Grid,
    /// One value per voxel, `grid.index(i, j, k)` order (HU for a CT, label ids for a
    /// label map).
    pub data: Vec<f32>,
}

impl Volume {
    /// A volume filled with `value`.
    pub fn filled(grid: Grid, value: f32) -> Volume {
        let n = grid.len();
        Volume {
            grid,
            data: vec![value; n],
        }
    }

    /// Value at voxel `(i, j, k)`.
    #[inline]
    pub fn at(&self, i: usize, j: usize, k: usize) -> f32 {
        self.data[self.grid.index(i, j, k)]
    }

    /// Trilinear sample at an LPS position (mm); `outside` beyond the grid.
    pub fn sample(&self, p: &Vector3<f64>, outside: f32) -> f32 {
        trilinear(&self.grid, &self.data, &self.grid.to_ijk(p), outside)
    }
}

/// Trilinear interpolation of `data` on `grid` at continuous voxel coordinates `c`
/// (`outside` when `c` is beyond the voxel centres).
pub fn trilinear(grid: &Grid, data: &[f32], c: &Vector3<f64>, outside: f32) -> f32 {
    let d = grid.dims;
    let mut i0 = [0usize; 3];
    let mut f = [0f32; 3];
    for a in 0..3 {
        let x = c[a];
        if !(x >= 0.0 && x <= (d[a] - 1) as f64) {
            return outside;
        }
        let b = (x.floor() as usize).min(d[a].saturating_sub(2));
        i0[a] = b;
        f[a] = (x - b as f64) as f32;
    }
    let step = [
        usize::from(d[0] > 1),
        if d[1] > 1 { d[0] } else { 0 },
        if d[2] > 1 { d[0] * d[1] } else { 0 },
    ];
    let base = grid.index(i0[0], i0[1], i0[2]);
    let mut acc = 0.0;
    for c in 0..8 {
        let mut w = 1.0;
        let mut idx = base;
        for a in 0..3 {
            if c >> a & 1 == 1 {
                w *= f[a];
                idx += step[a];
            } else {
                w *= 1.0 - f[a];
            }
        }
        if w != 0.0 {
            acc += w * data[idx];
        }
    }
    acc
}

/// A binary mask on a [`Grid`] (one byte per voxel: 0 or 1).
#[derive(Clone, Debug, PartialEq)]
pub struct Mask {
    /// The grid.
    pub grid: Grid,
    /// 0 or 1 per voxel.
    pub data: Vec<u8>,
}

impl Mask {
    /// An empty mask.
    pub fn empty(grid: Grid) -> Mask {
        let n = grid.len();
        Mask {
            grid,
            data: vec![0; n],
        }
    }

    /// Number of set voxels.
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&v| v != 0).count()
    }

    /// Volume of the set voxels (mm^3).
    pub fn volume_mm3(&self) -> f64 {
        self.count() as f64 * self.grid.spacing.iter().product::<f64>()
    }

    /// Whether the voxel nearest to `p` (LPS mm) is set (false outside the grid).
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        self.grid
            .nearest(p)
            .is_some_and(|[i, j, k]| self.data[self.grid.index(i, j, k)] != 0)
    }

    /// The smallest distance (mm) from the segment `a`-`b` (LPS mm) to the set voxels'
    /// centres, by visiting every set voxel (infinite for an empty mask): the reference
    /// the planner's distance fields are checked against.
    pub fn distance_to_segment(&self, a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
        let ab = b - a;
        let len2 = ab.norm_squared().max(1e-300);
        (0..self.data.len())
            .filter(|&i| self.data[i] != 0)
            .map(|i| {
                let [x, y, z] = self.grid.ijk(i);
                let p = self
                    .grid
                    .to_lps(&Vector3::new(x as f64, y as f64, z as f64));
                let s = ((p - a).dot(&ab) / len2).clamp(0.0, 1.0);
                (p - (a + ab * s)).norm()
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// Centroid of the set voxels (LPS mm), if any.
    pub fn centroid(&self) -> Option<Vector3<f64>> {
        let mut s = Vector3::zeros();
        let mut n = 0usize;
        for (idx, &v) in self.data.iter().enumerate() {
            if v != 0 {
                let [i, j, k] = self.grid.ijk(idx);
                s += Vector3::new(i as f64, j as f64, k as f64);
                n += 1;
            }
        }
        (n > 0).then(|| self.grid.to_lps(&(s / n as f64)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn affine_and_inverse_agree() {
        let r = nalgebra::Rotation3::from_euler_angles(0.1, -0.2, 0.3);
        let g = Grid {
            dims: [4, 5, 6],
            spacing: [0.7, 0.8, 2.5],
            origin: Vector3::new(-10.0, 20.0, 30.0),
            direction: *r.matrix(),
        };
        g.validate().expect("valid");
        let ijk = Vector3::new(1.5, 2.0, 3.25);
        let p = g.to_lps(&ijk);
        let h = g.affine() * nalgebra::Vector4::new(ijk.x, ijk.y, ijk.z, 1.0);
        assert!((h.xyz() - p).norm() < 1e-12);
        assert!((g.to_ijk(&p) - ijk).norm() < 1e-12);
    }

    #[test]
    fn trilinear_reproduces_a_linear_field() {
        let g = Grid::axis_aligned([5, 4, 3], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]);
        let mut v = Volume::filled(g.clone(), 0.0);
        for idx in 0..g.len() {
            let [i, j, k] = g.ijk(idx);
            v.data[idx] = (i + 10 * j + 100 * k) as f32;
        }
        let p = Vector3::new(1.5, 3.0, 4.5); // ijk (1.5, 1.5, 1.5)
        assert!((v.sample(&p, -1.0) - (1.5 + 15.0 + 150.0)).abs() < 1e-4);
        assert_eq!(v.sample(&Vector3::new(-1.0, 0.0, 0.0), -1.0), -1.0);
    }
}
