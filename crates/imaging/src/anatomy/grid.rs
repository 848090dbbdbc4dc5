//! The voxel geometry of an axial scan and the box helpers the structures share.

use crate::morph::components;
use crate::volume::Grid;
use rayon::prelude::*;

/// Voxel geometry of an axial scan: LPS x of column i, y of row j, z of slice k.
pub(super) struct Axial {
    pub(super) dims: [usize; 3],
    pub(super) sp: [f64; 3],
    pub(super) x0: f64,
    pub(super) dx: f64,
    pub(super) y0: f64,
    pub(super) dy: f64,
    /// +1 when k increases toward the head.
    pub(super) kz: f64,
}

impl Axial {
    pub(super) fn of(g: &Grid) -> Option<Axial> {
        let d = &g.direction;
        if d[(0, 0)].abs() < 0.99 || d[(1, 1)].abs() < 0.99 || d[(2, 2)].abs() < 0.99 {
            return None;
        }
        Some(Axial {
            dims: g.dims,
            sp: g.spacing,
            x0: g.origin.x,
            dx: d[(0, 0)].signum() * g.spacing[0],
            y0: g.origin.y,
            dy: d[(1, 1)].signum() * g.spacing[1],
            kz: d[(2, 2)].signum(),
        })
    }
    pub(super) fn x(&self, i: usize) -> f64 {
        self.x0 + self.dx * i as f64
    }
    pub(super) fn y(&self, j: usize) -> f64 {
        self.y0 + self.dy * j as f64
    }
    pub(super) fn plane(&self) -> usize {
        self.dims[0] * self.dims[1]
    }
    pub(super) fn vox_ml(&self) -> f64 {
        self.sp.iter().product::<f64>() * 1e-3
    }
    /// In-plane box radius (voxels) of `mm`.
    pub(super) fn r(&self, mm: f64) -> [usize; 3] {
        [
            (mm / self.sp[0]).round() as usize,
            (mm / self.sp[1]).round() as usize,
            0,
        ]
    }
}

/// The body's midline x per slice (midpoint of its x extent; NaN without body).
pub(super) fn midlines(ax: &Axial, body: &[u8]) -> Vec<f64> {
    body.par_chunks(ax.plane())
        .map(|s| {
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for (p, &v) in s.iter().enumerate() {
                if v != 0 {
                    let x = ax.x(p % ax.dims[0]);
                    lo = lo.min(x);
                    hi = hi.max(x);
                }
            }
            (lo + hi) / 2.0
        })
        .collect()
}

/// 4-connected components of one slice: labels (0 = none) and sizes.
pub(super) fn components_2d(mask: &[u8], nx: usize, ny: usize) -> (Vec<u32>, Vec<usize>) {
    let (l, s) = components(mask, [nx, ny, 1]);
    (l, s)
}

/// `f` applied to the part of `mask` inside the box `b` (the rest stays 0): morphology and
/// components on the lungs' box instead of the whole scan.
pub(super) fn in_box(
    mask: &[u8],
    dims: [usize; 3],
    b: &[std::ops::Range<usize>; 3],
    f: impl Fn(&[u8], [usize; 3]) -> Vec<u8>,
) -> Vec<u8> {
    let sd = [b[0].len(), b[1].len(), b[2].len()];
    let plane = dims[0] * dims[1];
    let mut sub = vec![0u8; sd[0] * sd[1] * sd[2]];
    sub.par_chunks_mut(sd[0] * sd[1])
        .enumerate()
        .for_each(|(k, pl)| {
            for j in 0..sd[1] {
                let src = (k + b[2].start) * plane + (j + b[1].start) * dims[0] + b[0].start;
                pl[j * sd[0]..(j + 1) * sd[0]].copy_from_slice(&mask[src..src + sd[0]]);
            }
        });
    let r = f(&sub, sd);
    let mut out = vec![0u8; mask.len()];
    out.par_chunks_mut(plane).enumerate().for_each(|(k, pl)| {
        if !b[2].contains(&k) {
            return;
        }
        let kk = k - b[2].start;
        for j in 0..sd[1] {
            let dst = (j + b[1].start) * dims[0] + b[0].start;
            let src = (kk * sd[1] + j) * sd[0];
            pl[dst..dst + sd[0]].copy_from_slice(&r[src..src + sd[0]]);
        }
    });
    out
}

/// The bounding box (voxel ranges) of a mask, grown by `pad` voxels per axis.
pub(super) fn bbox(
    mask: &[u8],
    dims: [usize; 3],
    pad: [usize; 3],
) -> Option<[std::ops::Range<usize>; 3]> {
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    let plane = dims[0] * dims[1];
    for (idx, &v) in mask.iter().enumerate() {
        if v != 0 {
            let ijk = [idx % dims[0], idx / dims[0] % dims[1], idx / plane];
            for a in 0..3 {
                lo[a] = lo[a].min(ijk[a]);
                hi[a] = hi[a].max(ijk[a]);
            }
        }
    }
    (lo[0] != usize::MAX).then(|| {
        std::array::from_fn(|a| lo[a].saturating_sub(pad[a])..(hi[a] + pad[a] + 1).min(dims[a]))
    })
}
