//! Hessian filters: Gaussian scale space, closed-form eigenvalues, Frangi's vesselness
//! and a plate-ness, and the vessels and fissures found with them.

use super::grid::{Axial, bbox, in_box};
use super::options::{AnatomyOptions, DIAMETER_PER_SIGMA};
use crate::morph::{box_filter, keep_components};
use crate::volume::Volume;
use rayon::prelude::*;

/// Separable Gaussian smoothing of a sub-volume (sigma in voxels per axis; the edges
/// are clamped). Each pass adds whole rows or planes, which vectorises.
pub(super) fn gaussian(data: &[f32], dims: [usize; 3], sigma: [f64; 3]) -> Vec<f32> {
    let [nx, ny, nz] = dims;
    let plane = nx * ny;
    let kernel = |s: f64| -> Vec<f32> {
        let r = (3.0 * s).ceil() as i64;
        let k: Vec<f32> = (-r..=r)
            .map(|t| (-(t * t) as f64 / (2.0 * s * s)).exp() as f32)
            .collect();
        let sum: f32 = k.iter().sum();
        k.iter().map(|v| v / sum).collect()
    };
    let mut cur = data.to_vec();
    if sigma[0] >= 0.3 && nx > 1 {
        let k = kernel(sigma[0]);
        let r = (k.len() / 2) as i64;
        cur.par_chunks_mut(nx).for_each(|row| {
            let src = row.to_vec();
            for (i, v) in row.iter_mut().enumerate() {
                let mut acc = 0.0;
                for (q, &w) in k.iter().enumerate() {
                    acc += w * src[(i as i64 + q as i64 - r).clamp(0, nx as i64 - 1) as usize];
                }
                *v = acc;
            }
        });
    }
    if sigma[1] >= 0.3 && ny > 1 {
        let k = kernel(sigma[1]);
        let r = (k.len() / 2) as i64;
        cur.par_chunks_mut(plane).for_each(|sl| {
            let src = sl.to_vec();
            for j in 0..ny {
                let out = &mut sl[j * nx..(j + 1) * nx];
                out.fill(0.0);
                for (q, &w) in k.iter().enumerate() {
                    let jj = (j as i64 + q as i64 - r).clamp(0, ny as i64 - 1) as usize;
                    for (o, s) in out.iter_mut().zip(&src[jj * nx..(jj + 1) * nx]) {
                        *o += w * s;
                    }
                }
            }
        });
    }
    if sigma[2] >= 0.3 && nz > 1 {
        let k = kernel(sigma[2]);
        let r = (k.len() / 2) as i64;
        let src = cur.clone();
        cur.par_chunks_mut(plane).enumerate().for_each(|(kk, out)| {
            out.fill(0.0);
            for (q, &w) in k.iter().enumerate() {
                let z = (kk as i64 + q as i64 - r).clamp(0, nz as i64 - 1) as usize;
                for (o, s) in out.iter_mut().zip(&src[z * plane..(z + 1) * plane]) {
                    *o += w * s;
                }
            }
        });
    }
    cur
}

/// Eigenvalues of a symmetric 3 x 3 matrix (closed form), sorted by absolute value.
pub(super) fn eigen_sym(a: [f64; 6]) -> [f64; 3] {
    let [xx, yy, zz, xy, xz, yz] = a;
    let p1 = xy * xy + xz * xz + yz * yz;
    let mut e = if p1 < 1e-18 {
        [xx, yy, zz]
    } else {
        let q = (xx + yy + zz) / 3.0;
        let p2 = (xx - q).powi(2) + (yy - q).powi(2) + (zz - q).powi(2) + 2.0 * p1;
        let p = (p2 / 6.0).sqrt();
        let b = [
            (xx - q) / p,
            (yy - q) / p,
            (zz - q) / p,
            xy / p,
            xz / p,
            yz / p,
        ];
        let det = b[0] * (b[1] * b[2] - b[5] * b[5]) - b[3] * (b[3] * b[2] - b[5] * b[4])
            + b[4] * (b[3] * b[5] - b[1] * b[4]);
        let r = (det / 2.0).clamp(-1.0, 1.0);
        let phi = r.acos() / 3.0;
        let e1 = q + 2.0 * p * phi.cos();
        let e3 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
        [e1, 3.0 * q - e1 - e3, e3]
    };
    e.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
    e
}

/// The scale-normalised Hessian eigenvalues of a smoothed volume `s` (dims `d`, spacing
/// `sp` mm) at interior voxel `q`, by central differences.
pub(super) fn hessian_at(
    s: &[f32],
    d: [usize; 3],
    sp: [f64; 3],
    q: [usize; 3],
    sigma: f64,
) -> [f64; 3] {
    let at = |a: i64, b: i64, c: i64| {
        let i = (q[0] as i64 + a).clamp(0, d[0] as i64 - 1) as usize;
        let j = (q[1] as i64 + b).clamp(0, d[1] as i64 - 1) as usize;
        let k = (q[2] as i64 + c).clamp(0, d[2] as i64 - 1) as usize;
        s[(k * d[1] + j) * d[0] + i] as f64
    };
    let [hx, hy, hz] = sp;
    let c0 = at(0, 0, 0);
    let xx = (at(1, 0, 0) - 2.0 * c0 + at(-1, 0, 0)) / (hx * hx);
    let yy = (at(0, 1, 0) - 2.0 * c0 + at(0, -1, 0)) / (hy * hy);
    let zz = (at(0, 0, 1) - 2.0 * c0 + at(0, 0, -1)) / (hz * hz);
    let xy = (at(1, 1, 0) - at(1, -1, 0) - at(-1, 1, 0) + at(-1, -1, 0)) / (4.0 * hx * hy);
    let xz = (at(1, 0, 1) - at(1, 0, -1) - at(-1, 0, 1) + at(-1, 0, -1)) / (4.0 * hx * hz);
    let yz = (at(0, 1, 1) - at(0, 1, -1) - at(0, -1, 1) + at(0, -1, -1)) / (4.0 * hy * hz);
    let s2 = sigma * sigma;
    eigen_sym([xx * s2, yy * s2, zz * s2, xy * s2, xz * s2, yz * s2])
}

/// Frangi's vesselness of bright tubes and a plate-ness of bright sheets.
pub(super) fn tube_and_plate(l: [f64; 3], c_tube: f64, c_plate: f64) -> (f64, f64) {
    let [l1, l2, l3] = l;
    let s2 = l1 * l1 + l2 * l2 + l3 * l3;
    let tube = if l2 < 0.0 && l3 < 0.0 {
        let ra = l2.abs() / l3.abs();
        let rb = l1.abs() / (l2 * l3).abs().sqrt();
        (1.0 - (-ra * ra / 0.5).exp())
            * (-rb * rb / 0.5).exp()
            * (1.0 - (-s2 / (2.0 * c_tube * c_tube)).exp())
    } else {
        0.0
    };
    let plate = if l3 < 0.0 {
        let r = l2.abs() / l3.abs();
        (-r * r / (2.0 * 0.3 * 0.3)).exp() * (1.0 - (-l3 * l3 / (2.0 * c_plate * c_plate)).exp())
    } else {
        0.0
    };
    (tube, plate)
}

pub(super) fn vessels_and_fissures(
    ct: &Volume,
    ax: &Axial,
    field: &[u8],
    airways: &[u8],
    o: &AnatomyOptions,
) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
    let n = ct.data.len();
    let (mut large, mut small, mut fiss) = (vec![0u8; n], vec![0u8; n], vec![0u8; n]);
    let pad = [
        (4.0 / ax.sp[0]).ceil() as usize,
        (4.0 / ax.sp[1]).ceil() as usize,
        (4.0 / ax.sp[2]).ceil() as usize,
    ];
    let Some(b) = bbox(field, ax.dims, pad) else {
        return (large, small, fiss);
    };
    let sd = [b[0].len(), b[1].len(), b[2].len()];
    let [nx, ny, _] = ax.dims;
    let sub_index = |i: usize, j: usize, k: usize| (k * sd[1] + j) * sd[0] + i;
    let full_index = |i: usize, j: usize, k: usize| {
        ((k + b[2].start) * ny + j + b[1].start) * nx + i + b[0].start
    };
    let mut sub = vec![0f32; sd[0] * sd[1] * sd[2]];
    sub.par_chunks_mut(sd[0] * sd[1])
        .enumerate()
        .for_each(|(k, s)| {
            for j in 0..sd[1] {
                for i in 0..sd[0] {
                    s[j * sd[0] + i] = ct.data[full_index(i, j, k)].max(-1024.0);
                }
            }
        });
    // The lung's median HU (for the fissure candidates).
    let mut lung_hu: Vec<f32> = ct
        .data
        .iter()
        .zip(field)
        .step_by(7)
        .filter(|(v, f)| **f == 1 && **v < -400.0)
        .map(|(v, _)| *v)
        .collect();
    let median = if lung_hu.is_empty() {
        -850.0
    } else {
        let m = lung_hu.len() / 2;
        *lung_hu.select_nth_unstable_by(m, f32::total_cmp).1
    };
    // Vessels are looked for 3 mm inside the lung fields: at the pleura the chest wall
    // and the ribs, bright beside dark lung, answer the tube filter too.
    let inner = box_filter(
        field,
        ax.dims,
        [
            (3.0 / ax.sp[0]).ceil() as usize,
            (3.0 / ax.sp[1]).ceil() as usize,
            (3.0 / ax.sp[2]).ceil() as usize,
        ],
        true,
    );
    let cand: Vec<(usize, usize, usize, bool)> = (0..sd[2])
        .into_par_iter()
        .flat_map_iter(|k| {
            let mut v = Vec::new();
            for j in 1..sd[1].saturating_sub(1) {
                for i in 1..sd[0].saturating_sub(1) {
                    if k == 0 || k + 1 >= sd[2] {
                        continue;
                    }
                    let f = full_index(i, j, k);
                    if field[f] == 1 && airways[f] == 0 {
                        let hu = sub[sub_index(i, j, k)];
                        let vessel = hu > o.vessel_min_hu && inner[f] == 1;
                        let fissure = hu > median + 40.0 && hu < -300.0 && inner[f] == 1;
                        if vessel || fissure {
                            v.push((i, j, k, vessel));
                        }
                    }
                }
            }
            v
        })
        .collect();
    let hessian = |s: &[f32], i: usize, j: usize, k: usize, sigma: f64| -> [f64; 3] {
        hessian_at(s, sd, ax.sp, [i, j, k], sigma)
    };
    // Best vesselness and its scale per candidate.
    // A scale finer than the voxels sees the sampling (a sheet cut by thick slices is a
    // stack of lines): no scale below 0.6 x the coarsest spacing.
    let finest = 0.6 * ax.sp.iter().cloned().fold(0.0, f64::max);
    let mut scales: Vec<f64> = o.vessel_scales_mm.iter().map(|s| s.max(finest)).collect();
    scales.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    let mut best = vec![(0f32, 0f32); cand.len()];
    let fissure_sigma = o.fissure_sigma_mm.max(finest);
    let mut reuse: Option<Vec<f32>> = None;
    // Scales of 2 voxels or more along an axis run on the volume halved along it (2-voxel
    // block means): a quarter to an eighth of the work, the same response.
    let halved = |f: [usize; 3]| -> (Vec<f32>, [usize; 3]) {
        let hd: [usize; 3] = std::array::from_fn(|a| sd[a].div_ceil(f[a]));
        let mut out = vec![0f32; hd[0] * hd[1] * hd[2]];
        out.par_chunks_mut(hd[0] * hd[1])
            .enumerate()
            .for_each(|(k, pl)| {
                for j in 0..hd[1] {
                    for i in 0..hd[0] {
                        let (mut acc, mut n) = (0.0f32, 0.0f32);
                        for c in k * f[2]..((k + 1) * f[2]).min(sd[2]) {
                            for b in j * f[1]..((j + 1) * f[1]).min(sd[1]) {
                                for a in i * f[0]..((i + 1) * f[0]).min(sd[0]) {
                                    acc += sub[sub_index(a, b, c)];
                                    n += 1.0;
                                }
                            }
                        }
                        pl[j * hd[0] + i] = acc / n;
                    }
                }
            });
        (out, hd)
    };
    for &sigma in &scales {
        let f: [usize; 3] = std::array::from_fn(|a| if sigma >= 2.0 * ax.sp[a] { 2 } else { 1 });
        let (vol, vd) = if f == [1, 1, 1] {
            (sub.clone(), sd)
        } else {
            halved(f)
        };
        let vsp: [f64; 3] = std::array::from_fn(|a| ax.sp[a] * f[a] as f64);
        let s = gaussian(&vol, vd, [sigma / vsp[0], sigma / vsp[1], sigma / vsp[2]]);
        if f == [1, 1, 1] && (sigma - fissure_sigma).abs() < 1e-9 {
            reuse = Some(s.clone());
        }
        best.par_iter_mut()
            .zip(&cand)
            .for_each(|(bst, &(i, j, k, vessel))| {
                if vessel {
                    let q: [usize; 3] = std::array::from_fn(|a| {
                        ([i, j, k][a] / f[a]).clamp(1, vd[a].saturating_sub(2).max(1))
                    });
                    let (t, p) = tube_and_plate(
                        hessian_at(&s, vd, vsp, q, sigma),
                        o.vessel_c as f64,
                        o.vessel_c as f64,
                    );
                    // A sheet (fissure) is not a vessel.
                    if t > p && t as f32 > bst.0 {
                        *bst = (t as f32, sigma as f32);
                    }
                }
            });
    }
    for (&(i, j, k, _), &(v, sigma)) in cand.iter().zip(&best) {
        if v > o.vessel_threshold {
            let d = DIAMETER_PER_SIGMA * sigma as f64;
            let f = full_index(i, j, k);
            if d >= 3.0 {
                large[f] = 1;
            } else {
                small[f] = 1;
            }
        }
    }
    // Specks of fewer than 4 voxels are noise (on the lungs' box).
    let min_vox = 4;
    large = in_box(&large, ax.dims, &b, |m, d| keep_components(m, d, min_vox));
    small = in_box(&small, ax.dims, &b, |m, d| keep_components(m, d, min_vox));
    // Fissures: bright sheets away from the vessels.
    let r2: [usize; 3] = std::array::from_fn(|a| (2.0 / ax.sp[a]).ceil() as usize);
    let both: Vec<u8> = large.iter().zip(&small).map(|(a, b)| a | b).collect();
    let vessels_near = in_box(&both, ax.dims, &b, |m, d| box_filter(m, d, r2, false));
    let sigma = fissure_sigma;
    let s = reuse.unwrap_or_else(|| {
        gaussian(
            &sub,
            sd,
            [sigma / ax.sp[0], sigma / ax.sp[1], sigma / ax.sp[2]],
        )
    });
    let plates: Vec<bool> = cand
        .par_iter()
        .map(|&(i, j, k, _)| {
            let f = full_index(i, j, k);
            let hu = sub[sub_index(i, j, k)];
            if vessels_near[f] == 1 || !(hu > median + 40.0 && hu < -300.0) {
                return false;
            }
            let (_, p) = tube_and_plate(hessian(&s, i, j, k, sigma), 1.0, 40.0);
            p as f32 > o.fissure_threshold
        })
        .collect();
    for (&(i, j, k, _), &p) in cand.iter().zip(&plates) {
        if p {
            fiss[full_index(i, j, k)] = 1;
        }
    }
    let min_fiss = (o.fissure_min_ml / ax.vox_ml()).ceil() as usize;
    // Sheets are thin: join 26-neighbours by one dilation before sizing, keep the
    // original voxels of the large sheets.
    let keep = in_box(&fiss, ax.dims, &b, |m, d| {
        keep_components(&box_filter(m, d, [1, 1, 1], false), d, min_fiss * 3)
    });
    let fiss = fiss.iter().zip(&keep).map(|(a, b)| a & b).collect();
    (large, small, fiss)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_form_eigenvalues_match_nalgebra() {
        let m = nalgebra::Matrix3::new(4.0, 1.0, -2.0, 1.0, -3.0, 0.5, -2.0, 0.5, 1.0);
        let mut want: Vec<f64> = m.symmetric_eigen().eigenvalues.iter().copied().collect();
        want.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
        let got = eigen_sym([4.0, -3.0, 1.0, 1.0, -2.0, 0.5]);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-9, "{got:?} {want:?}");
        }
        assert_eq!(eigen_sym([1.0, -2.0, 3.0, 0.0, 0.0, 0.0]), [1.0, -2.0, 3.0]);
    }

    #[test]
    fn tubes_and_plates_are_told_apart() {
        let (t, p) = tube_and_plate([0.0, -100.0, -100.0], 60.0, 40.0);
        assert!(t > 0.7 && p < 0.01, "{t} {p}");
        let (t, p) = tube_and_plate([0.0, 0.0, -100.0], 60.0, 40.0);
        assert!(t < 0.01 && p > 0.9, "{t} {p}");
        let (t, _) = tube_and_plate([-100.0, -100.0, -100.0], 60.0, 40.0);
        assert!(t < 0.2, "a blob is not a tube: {t}");
    }
}
