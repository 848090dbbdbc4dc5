//! A segment's coverage of the CT's voxels, by physical extent (see the parent module).

use super::types::{LabelError, Occupancy, malformed};
use crate::volume::Grid;
use nalgebra::Vector3;
use rayon::prelude::*;
use std::path::Path;

/// Notes for a source grid coarser than the CT's along an axis.
pub(super) fn coarser_notes(src: &Grid, ct: &Grid) -> Vec<String> {
    let mut out = Vec::new();
    for a in 0..3 {
        let d = ct.direction.column(a);
        // The source's step along the CT axis `a`: its spacing along its most parallel axis.
        let (b, _) = (0..3)
            .map(|b| (b, src.direction.column(b).dot(&d).abs()))
            .fold((0, -1.0), |m, x| if x.1 > m.1 { x } else { m });
        if src.spacing[b] > 1.5 * ct.spacing[a] {
            out.push(format!(
                "its grid is coarser than the CT's along {} ({:.2} mm vs {:.2} mm): its edges are known to {:.1} mm",
                ["i", "j", "k"][a],
                src.spacing[b],
                ct.spacing[a],
                src.spacing[b]
            ));
        }
    }
    out
}

/// The signed permutation mapping CT axes to source axes when the grids share their
/// axes: `perm[a] = b` with `|D_src[:, b] . D_ct[:, a]| = 1`.
fn shared_axes(src: &Grid, ct: &Grid) -> Option<[usize; 3]> {
    let m = src.direction.transpose() * ct.direction;
    let mut perm = [0; 3];
    for a in 0..3 {
        let b = (0..3).find(|&b| (m[(b, a)].abs() - 1.0).abs() < 1e-6)?;
        perm[a] = b;
    }
    (perm[0] != perm[1] && perm[1] != perm[2] && perm[0] != perm[2]).then_some(perm)
}

/// Overlap weights of the interval `[u - hw, u + hw]` with the unit cells `[m - 0.5, m +
/// 0.5]`, `m` in `0..n`, normalised by the interval's length.
fn weights_1d(u: f64, hw: f64, n: usize) -> Vec<(usize, f64)> {
    let (lo, hi) = (u - hw, u + hw);
    let m0 = (lo + 0.5).floor().max(0.0) as i64;
    let m1 = ((hi + 0.5).floor() as i64).min(n as i64 - 1);
    (m0..=m1)
        .filter_map(|m| {
            let o = (hi.min(m as f64 + 0.5) - lo.max(m as f64 - 0.5)).max(0.0) / (hi - lo);
            (o > 0.0).then_some((m as usize, o))
        })
        .collect()
}

/// The coverage of every CT voxel by an occupancy (see the module documentation).
pub(super) fn coverage(o: &Occupancy, ct: &Grid) -> Vec<f32> {
    let mut out = vec![0f32; ct.len()];
    // Only the CT voxels near the occupied source box.
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    for (idx, &v) in o.data.iter().enumerate() {
        if v > 0 {
            let ijk = o.grid.ijk(idx);
            for a in 0..3 {
                lo[a] = lo[a].min(ijk[a]);
                hi[a] = hi[a].max(ijk[a]);
            }
        }
    }
    if lo[0] == usize::MAX {
        return out;
    }
    let (mut clo, mut chi) = (
        Vector3::repeat(f64::INFINITY),
        Vector3::repeat(f64::NEG_INFINITY),
    );
    for c in 0..8 {
        let corner = Vector3::from_fn(|a, _| {
            if c >> a & 1 == 0 {
                lo[a] as f64 - 0.5
            } else {
                hi[a] as f64 + 0.5
            }
        });
        let q = ct.to_ijk(&o.grid.to_lps(&corner));
        clo = clo.inf(&q);
        chi = chi.sup(&q);
    }
    let range = |a: usize| {
        let l = (clo[a] - 1.0).floor().max(0.0) as usize;
        let h = ((chi[a] + 1.0).ceil().max(0.0) as usize).min(ct.dims[a].saturating_sub(1));
        l..=h
    };
    let (ri, rj, rk) = (range(0), range(1), range(2));
    if ri.is_empty() || rj.is_empty() || rk.is_empty() {
        return out;
    }
    let axes = shared_axes(&o.grid, ct);
    let plane = ct.dims[0] * ct.dims[1];
    out.par_chunks_mut(plane)
        .enumerate()
        .filter(|(k, _)| rk.contains(k))
        .for_each(|(k, slice)| {
            for j in rj.clone() {
                for i in ri.clone() {
                    let centre = ct.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
                    slice[j * ct.dims[0] + i] = match axes {
                        Some(perm) => exact_cover(o, ct, &perm, &centre),
                        None => sampled_cover(o, ct, [i, j, k]),
                    };
                }
            }
        });
    out
}

fn exact_cover(o: &Occupancy, ct: &Grid, perm: &[usize; 3], centre: &Vector3<f64>) -> f32 {
    let u = o.grid.to_ijk(centre);
    let mut hw = [0.0; 3];
    for a in 0..3 {
        hw[perm[a]] = 0.5 * ct.spacing[a] / o.grid.spacing[perm[a]];
    }
    let w: Vec<Vec<(usize, f64)>> = (0..3)
        .map(|b| weights_1d(u[b], hw[b], o.grid.dims[b]))
        .collect();
    let mut s = 0.0;
    for &(c, wc) in &w[2] {
        for &(b, wb) in &w[1] {
            for &(a, wa) in &w[0] {
                let v = o.data[o.grid.index(a, b, c)];
                if v > 0 {
                    s += wa * wb * wc * v as f64 / 255.0;
                }
            }
        }
    }
    s as f32
}

fn sampled_cover(o: &Occupancy, ct: &Grid, ijk: [usize; 3]) -> f32 {
    let mut s = 0.0;
    for n in 0..64 {
        let f = |x: usize| (x as f64 + 0.5) / 4.0 - 0.5;
        let q = Vector3::new(
            ijk[0] as f64 + f(n % 4),
            ijk[1] as f64 + f(n / 4 % 4),
            ijk[2] as f64 + f(n / 16),
        );
        if let Some([a, b, c]) = o.grid.nearest(&ct.to_lps(&q)) {
            s += o.data[o.grid.index(a, b, c)] as f64 / 255.0;
        }
    }
    (s / 64.0) as f32
}

/// An RTSTRUCT ROI's coverage of the CT: each contour plane is a slab as thick as the
/// spacing between the ROI's planes (the CT's slice spacing for a single plane); in the
/// plane a voxel is inside when its centre is, even-odd over the plane's contours (so a
/// contour inside another is a hole), the usual rasterisation of contours.
pub(super) fn contour_coverage(
    contours: &[Vec<Vector3<f64>>],
    ct: &Grid,
    path: &Path,
) -> Result<(Vec<f32>, Vec<String>), LabelError> {
    let mut out = vec![0f32; ct.len()];
    if contours.is_empty() {
        return Ok((out, Vec::new()));
    }
    // Contours in CT voxel coordinates; each must lie in one plane of constant k.
    let mut planes: Vec<(f64, Vec<Vec<[f64; 2]>>)> = Vec::new();
    for c in contours {
        let q: Vec<Vector3<f64>> = c.iter().map(|p| ct.to_ijk(p)).collect();
        let (kmin, kmax) = q.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |m, p| {
            (m.0.min(p.z), m.1.max(p.z))
        });
        if kmax - kmin > 0.1 {
            return Err(malformed(
                path,
                "a contour that is not in one of the CT's slice planes (oblique contours are not supported)",
            ));
        }
        let k = (kmin + kmax) / 2.0;
        let poly = q.iter().map(|p| [p.x, p.y]).collect();
        match planes.iter_mut().find(|(pk, _)| (pk - k).abs() < 1e-3) {
            Some((_, v)) => v.push(poly),
            None => planes.push((k, vec![poly])),
        }
    }
    planes.sort_by(|a, b| a.0.total_cmp(&b.0));
    let gap = planes
        .windows(2)
        .map(|w| w[1].0 - w[0].0)
        .fold(f64::INFINITY, f64::min);
    let thick = if gap.is_finite() { gap } else { 1.0 };
    let mut notes = Vec::new();
    if thick > 1.5 {
        notes.push(format!(
            "its contours are {:.2} mm apart, coarser than the CT's {:.2} mm slices: its edges are known to {:.1} mm",
            thick * ct.spacing[2],
            ct.spacing[2],
            thick * ct.spacing[2]
        ));
    }
    let [nx, ny, nz] = ct.dims;
    for (kc, polys) in &planes {
        let inplane = polygon_fraction(polys, nx, ny, 1);
        for (k, wk) in weights_1d(*kc, thick / 2.0, nz) {
            // weights_1d normalises by the slab; the CT voxel's share is the overlap
            // over its own unit length.
            let share = (wk * thick).min(1.0) as f32;
            let base = k * nx * ny;
            for (p, &f) in inplane.iter().enumerate() {
                if f > 0.0 {
                    out[base + p] = (out[base + p] + f * share).min(1.0);
                }
            }
        }
    }
    Ok((out, notes))
}

/// Fraction of each in-plane voxel inside the polygons (even-odd), from `n x n`
/// samples (`n = 1`: whether the voxel's centre is inside).
fn polygon_fraction(polys: &[Vec<[f64; 2]>], nx: usize, ny: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; nx * ny];
    let ymin = polys
        .iter()
        .flatten()
        .map(|p| p[1])
        .fold(f64::INFINITY, f64::min);
    let ymax = polys
        .iter()
        .flatten()
        .map(|p| p[1])
        .fold(f64::NEG_INFINITY, f64::max);
    let j0 = (ymin - 1.0).floor().max(0.0) as usize;
    let j1 = ((ymax + 1.0).ceil().max(0.0) as usize).min(ny.saturating_sub(1));
    let nf = n as f64;
    let w = 1.0 / (n * n) as f32;
    for j in j0..=j1 {
        for sy in 0..n {
            let y = j as f64 + (sy as f64 + 0.5) / nf - 0.5;
            let mut xs: Vec<f64> = Vec::new();
            for poly in polys {
                let n = poly.len();
                for e in 0..n {
                    let (a, b) = (poly[e], poly[(e + 1) % n]);
                    if (a[1] <= y) != (b[1] <= y) {
                        xs.push(a[0] + (y - a[1]) / (b[1] - a[1]) * (b[0] - a[0]));
                    }
                }
            }
            xs.sort_by(f64::total_cmp);
            for pair in xs.chunks_exact(2) {
                // Sub-samples at x = i + (sx + 0.5) / n - 0.5 inside [pair[0], pair[1]).
                let s0 = ((pair[0] + 0.5) * nf - 0.5).ceil().max(0.0) as i64;
                let s1 = ((pair[1] + 0.5) * nf - 0.5).ceil() as i64;
                for s in s0..s1.min((n * nx) as i64) {
                    out[j * nx + (s / n as i64) as usize] += w;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Volume;

    fn sphere(grid: &Grid, c: Vector3<f64>, r: f64) -> Volume {
        let mut v = Volume::filled(grid.clone(), 0.0);
        for idx in 0..grid.len() {
            let [i, j, k] = grid.ijk(idx);
            let p = grid.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
            if (p - c).norm() <= r {
                v.data[idx] = 1.0;
            }
        }
        v
    }

    #[test]
    fn a_coarse_label_maps_by_extent_not_by_rounding() {
        // A 5 mm label on a 1.25 mm CT whose slice centres fall on the label's slice
        // boundaries: moving the CT by 2e-7 mm must not move the target by a slice.
        let label_grid = Grid::axis_aligned([20, 20, 8], [2.0, 2.0, 5.0], [0.0, 0.0, 0.0]);
        let labels = sphere(&label_grid, Vector3::new(19.0, 19.0, 17.5), 8.0);
        let o = Occupancy {
            grid: label_grid.clone(),
            data: labels.data.iter().map(|&v| (v * 255.0) as u8).collect(),
        };
        let centroid = |dz: f64| {
            let ct = Grid::axis_aligned([40, 40, 32], [1.0, 1.0, 1.25], [0.0, 0.0, -2.5 + dz]);
            let cov = coverage(&o, &ct);
            let (mut s, mut w) = (Vector3::zeros(), 0.0);
            for (idx, &c) in cov.iter().enumerate() {
                let [i, j, k] = ct.ijk(idx);
                s += ct.to_lps(&Vector3::new(i as f64, j as f64, k as f64)) * c as f64;
                w += c as f64;
            }
            (s / w, cov.iter().filter(|&&c| c > 1e-3).count())
        };
        let (a, na) = centroid(0.0);
        let (b, nb) = centroid(2e-7);
        let (c, nc) = centroid(-2e-7);
        assert!(
            (a - b).norm() < 1e-5 && (a - c).norm() < 1e-5,
            "{a} {b} {c}"
        );
        assert_eq!(na, nb);
        assert_eq!(na, nc);
        assert!(
            !coarser_notes(
                &label_grid,
                &Grid::axis_aligned([1; 3], [1.0, 1.0, 1.25], [0.0; 3])
            )
            .is_empty()
        );
    }

    #[test]
    fn same_grid_coverage_is_the_label() {
        let g = Grid::axis_aligned([10, 10, 10], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]);
        let v = sphere(&g, Vector3::new(5.0, 5.0, 5.0), 3.0);
        let o = Occupancy {
            grid: g.clone(),
            data: v.data.iter().map(|&x| (x * 255.0) as u8).collect(),
        };
        let cov = coverage(&o, &g);
        for (a, b) in cov.iter().zip(&v.data) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn polygons_fill_with_holes() {
        let outer = vec![[1.5, 1.5], [8.5, 1.5], [8.5, 8.5], [1.5, 8.5]];
        let inner = vec![[3.5, 3.5], [6.5, 3.5], [6.5, 6.5], [3.5, 6.5]];
        let f = polygon_fraction(&[outer, inner], 10, 10, 4);
        assert!((f[5 * 10 + 2] - 1.0).abs() < 1e-6);
        assert_eq!(f[5 * 10 + 5], 0.0);
        assert_eq!(f[0], 0.0);
        let total: f32 = f.iter().sum();
        assert!((total - (49.0 - 9.0)).abs() < 1e-3, "{total}");
    }
}
