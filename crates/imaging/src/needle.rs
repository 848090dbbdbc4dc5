//! Finding an inserted steel needle in a CT: its tip, its axis and where it crosses the skin.
//!
//! Steel attenuates far beyond the scanner's 12-bit range, so a needle's voxels sit at or
//! near the top of the scale (3071 HU) even where it fills a fraction of a thick slice,
//! while bone stays below ~1500 HU. The method:
//!
//! 1. **Candidates**: voxels at or above [`NeedleOptions::threshold_hu`] (parallel over
//!    slices; the set is sparse), grouped into 26-connected components.
//! 2. **Shape**: each component's intensity-weighted principal axis, its extent along it
//!    (length), its thickness and a quadratic fit of its centre line (a needle bends a
//!    little in tissue). Compact components (clips, electrode snaps) are shorter than
//!    [`NeedleOptions::min_length_mm`]; curved ones (wire loops) leave a large residual.
//! 3. **Body**: a point's depth is the smallest in-plane distance to the body's outer
//!    surface over eight directions (the last tissue voxel along each ray; lungs count as
//!    inside). Wires and ECG leads lie outside or on the skin and have no deep part; a
//!    needle has its tip at depth. The tip is the deeper end.
//! 4. **Tip**: the half-maximum of the intensity profile along the fitted centre line, past
//!    the deep end (partial volume spreads the end over a voxel or a slice).
//! 5. **Entry**: where the centre line, followed from the tip outward, leaves the body
//!    (bisected on the depth test); when the skin is outside the scan, the outermost point
//!    seen is reported and `entry_seen` is false.
//!
//! A plan, when given, is a prior: a candidate far from the planned line or at a steep
//! angle to it scores lower; it is never required, and a scan without a needle-shaped
//! component gives `found: false`.

use crate::volume::Volume;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// HU at or above which tissue ends: soft tissue and lung sit below, bone and metal above.
const TISSUE_HU: f32 = -400.0;
/// Rays of the depth test (in-plane directions).
const RAYS: usize = 8;

/// Settings of [`locate_needle`].
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NeedleOptions {
    /// Candidate voxels: HU at or above this (bone stays below, steel reaches the top of the scale).
    pub threshold_hu: f32,
    /// Shortest component taken for a needle (mm); clips and snaps are shorter.
    pub min_length_mm: f64,
    /// Depth below the skin the tip must reach (mm); wires on the skin never do.
    pub min_tip_depth_mm: f64,
    /// Largest RMS distance of the component's voxels from its fitted centre line (mm;
    /// at least 0.45 of the coarsest voxel size).
    pub max_residual_mm: f64,
    /// Components examined at most (largest first).
    pub max_components: usize,
    /// CT number of steel on an unlimited scale (HU): where the scanner's scale clips the
    /// needle, the half-maximum of the clipped profile lies past the tip, by an amount
    /// this and the voxel size give.
    pub steel_hu: f32,
}

impl Default for NeedleOptions {
    fn default() -> Self {
        Self {
            threshold_hu: 2000.0,
            min_length_mm: 15.0,
            min_tip_depth_mm: 4.0,
            max_residual_mm: 1.5,
            max_components: 64,
            steel_hu: 20_000.0,
        }
    }
}

/// The planned needle path, used as a prior.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct NeedlePrior {
    /// Planned skin entry (LPS mm).
    pub entry_lps_mm: [f64; 3],
    /// Planned target (LPS mm).
    pub target_lps_mm: [f64; 3],
}

/// Why a candidate component was not taken (counts per reason).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct NeedleRejections {
    /// Shorter than the minimum length (clips, electrode snaps, noise).
    pub too_short: usize,
    /// Curved or thick: its voxels are far from any smooth centre line (wire loops).
    pub not_straight: usize,
    /// No deep end: outside the body or on the skin (wires, leads).
    pub not_in_body: usize,
}

/// A needle found in a scan (or not).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NeedleDetection {
    /// Whether a needle was found; when false the geometry fields are zero.
    pub found: bool,
    /// Tip (LPS mm).
    pub tip_lps_mm: [f64; 3],
    /// Unit axis at the tip, from the entry toward the tip.
    pub axis: [f64; 3],
    /// Where the needle crosses the skin (LPS mm); the outermost point seen when
    /// `entry_seen` is false.
    pub entry_lps_mm: [f64; 3],
    /// Whether the skin crossing is inside the scan.
    pub entry_seen: bool,
    /// Confidence in 0..=1 (length in the body, straightness, agreement with a prior).
    pub confidence: f64,
    /// Length of the needle seen in the scan (mm).
    pub length_mm: f64,
    /// Unit axis of the needle where it enters (at the skin, or the outermost point seen),
    /// toward the tip: the guide's line.
    pub shaft_axis: [f64; 3],
    /// Curvature of the fitted centre line (1/mm): perpendicular to the axis, toward the
    /// side the needle bends to.
    pub curvature_per_mm: [f64; 3],
    /// Largest distance of the fitted centre line from its chord (mm): the bend.
    pub bend_mm: f64,
    /// RMS distance of the voxels from the centre line (mm).
    pub residual_mm: f64,
    /// Candidate voxels above the threshold.
    pub candidate_voxels: usize,
    /// Components examined.
    pub components: usize,
    /// Components rejected, by reason.
    pub rejected: NeedleRejections,
    /// Seconds spent.
    pub elapsed_s: f64,
}

impl NeedleDetection {
    fn none(candidate_voxels: usize, components: usize, rejected: NeedleRejections) -> Self {
        Self {
            found: false,
            tip_lps_mm: [0.0; 3],
            axis: [0.0; 3],
            entry_lps_mm: [0.0; 3],
            entry_seen: false,
            confidence: 0.0,
            length_mm: 0.0,
            shaft_axis: [0.0; 3],
            curvature_per_mm: [0.0; 3],
            bend_mm: 0.0,
            residual_mm: 0.0,
            candidate_voxels,
            components,
            rejected,
            elapsed_s: 0.0,
        }
    }
}

/// A centre line `c + t a + (q1 t^2 + l1 t) b1 + (q2 t^2 + l2 t) b2` (t in mm along `a`).
#[derive(Clone, Copy, Debug)]
struct CentreLine {
    c: Vector3<f64>,
    a: Vector3<f64>,
    b1: Vector3<f64>,
    b2: Vector3<f64>,
    /// Coefficients (constant, linear, quadratic) of the offsets along b1 and b2.
    k1: [f64; 3],
    k2: [f64; 3],
    t_min: f64,
    t_max: f64,
}

impl CentreLine {
    fn at(&self, t: f64) -> Vector3<f64> {
        let o1 = self.k1[0] + self.k1[1] * t + self.k1[2] * t * t;
        let o2 = self.k2[0] + self.k2[1] * t + self.k2[2] * t * t;
        self.c + self.a * t + self.b1 * o1 + self.b2 * o2
    }

    /// Unit tangent at `t`, toward increasing t.
    fn tangent(&self, t: f64) -> Vector3<f64> {
        let d1 = self.k1[1] + 2.0 * self.k1[2] * t;
        let d2 = self.k2[1] + 2.0 * self.k2[2] * t;
        (self.a + self.b1 * d1 + self.b2 * d2).normalize()
    }

    /// Curvature vector (1/mm), perpendicular to `a` (small slopes).
    fn curvature(&self) -> Vector3<f64> {
        (self.b1 * self.k1[2] + self.b2 * self.k2[2]) * 2.0
    }

    /// Largest distance of the curve from its chord between t_min and t_max.
    fn bend(&self) -> f64 {
        let (p0, p1) = (self.at(self.t_min), self.at(self.t_max));
        let chord = (p1 - p0).normalize();
        (0..=20)
            .map(|i| {
                let t = self.t_min + (self.t_max - self.t_min) * i as f64 / 20.0;
                let v = self.at(t) - p0;
                (v - chord * v.dot(&chord)).norm()
            })
            .fold(0.0, f64::max)
    }
}

/// Least squares of `y = k0 + k1 t + k2 t^2` with weights.
fn quadratic_fit(ts: &[f64], ys: &[f64], ws: &[f64]) -> [f64; 3] {
    let mut m = Matrix3::zeros();
    let mut r = Vector3::zeros();
    for ((&t, &y), &w) in ts.iter().zip(ys).zip(ws) {
        let v = Vector3::new(1.0, t, t * t);
        m += v * v.transpose() * w;
        r += v * (y * w);
    }
    // A component too short for a curvature keeps a straight line.
    match m.try_inverse() {
        Some(inv) => {
            let k = inv * r;
            [k[0], k[1], k[2]]
        }
        None => [0.0; 3],
    }
}

/// Depth of a point below the body's outer surface (mm): over eight in-plane directions,
/// the smallest distance to the last tissue voxel along the ray; 0 when a ray meets no
/// tissue (the point is outside the body).
pub fn body_depth_mm(ct: &Volume, p: &Vector3<f64>) -> f64 {
    let g = &ct.grid;
    let c = g.to_ijk(p);
    let k = c.z.round();
    if !(k >= 0.0 && k < g.dims[2] as f64) {
        return 0.0;
    }
    let k = k as usize;
    let step = g.spacing[0].min(g.spacing[1]);
    let mut depth = f64::INFINITY;
    for r in 0..RAYS {
        let ang = r as f64 * std::f64::consts::TAU / RAYS as f64;
        // Direction in voxel units with a step of `step` mm.
        let (di, dj) = (
            ang.cos() * step / g.spacing[0],
            ang.sin() * step / g.spacing[1],
        );
        let (mut i, mut j) = (c.x, c.y);
        let mut s = 0.0;
        let mut last_tissue = None;
        loop {
            let (ii, jj) = (i.round(), j.round());
            if !(ii >= 0.0 && jj >= 0.0 && ii < g.dims[0] as f64 && jj < g.dims[1] as f64) {
                break;
            }
            let v = ct.at(ii as usize, jj as usize, k);
            // Metal counts: a needle inside the body is inside, one outside meets air
            // on the other rays.
            if v > TISSUE_HU {
                last_tissue = Some(s);
            }
            i += di;
            j += dj;
            s += step;
        }
        match last_tissue {
            Some(d) => depth = depth.min(d),
            None => return 0.0,
        }
    }
    depth
}

/// Candidate voxel indices (HU >= threshold), in ascending order.
fn candidates(ct: &Volume, thr: f32) -> Vec<usize> {
    let plane = ct.grid.dims[0] * ct.grid.dims[1];
    ct.data
        .par_chunks(plane)
        .enumerate()
        .flat_map_iter(|(k, s)| {
            s.iter()
                .enumerate()
                .filter(move |(_, v)| **v >= thr)
                .map(move |(i, _)| k * plane + i)
        })
        .collect()
}

/// 26-connected components of a sparse voxel set: lists of indices, largest first.
fn sparse_components(idx: &[usize], dims: [usize; 3]) -> Vec<Vec<usize>> {
    let pos: HashMap<usize, usize> = idx.iter().enumerate().map(|(n, &v)| (v, n)).collect();
    let mut parent: Vec<usize> = (0..idx.len()).collect();
    fn find(p: &mut [usize], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    let (nx, ny) = (dims[0], dims[1]);
    for (n, &v) in idx.iter().enumerate() {
        let (i, j, k) = (v % nx, (v / nx) % ny, v / (nx * ny));
        for dk in -1i64..=1 {
            for dj in -1i64..=1 {
                for di in -1i64..=1 {
                    let (a, b, c) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
                    if (di, dj, dk) == (0, 0, 0)
                        || a < 0
                        || b < 0
                        || c < 0
                        || a >= nx as i64
                        || b >= ny as i64
                        || c >= dims[2] as i64
                    {
                        continue;
                    }
                    let w = a as usize + nx * (b as usize + ny * c as usize);
                    if let Some(&m) = pos.get(&w) {
                        let (ra, rb) = (find(&mut parent, n), find(&mut parent, m));
                        if ra != rb {
                            parent[ra.max(rb)] = ra.min(rb);
                        }
                    }
                }
            }
        }
    }
    let mut groups: HashMap<usize, Vec<usize>> = HashMap::new();
    for (n, &v) in idx.iter().enumerate() {
        let r = find(&mut parent, n);
        groups.entry(r).or_default().push(v);
    }
    let mut out: Vec<Vec<usize>> = groups.into_values().collect();
    out.sort_by_key(|g| std::cmp::Reverse(g.len()));
    out
}

/// The component's voxels as weighted points (LPS mm; weight: HU above the threshold).
fn component_points(ct: &Volume, comp: &[usize], thr: f32) -> Vec<(Vector3<f64>, f64)> {
    let g = &ct.grid;
    comp.iter()
        .map(|&v| {
            let [i, j, k] = g.ijk(v);
            let p = g.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
            (p, f64::from(ct.data[v] - thr) + 1.0)
        })
        .collect()
}

/// Straight pieces of a component that is not one straight piece (a needle touching a
/// lead or a clip): RANSAC lines through pairs of its points, the one with the most
/// weight within `band` mm taken and its points removed, up to three times.
fn straight_pieces(
    pts: &[(Vector3<f64>, f64)],
    min_length: f64,
    band: f64,
) -> Vec<Vec<(Vector3<f64>, f64)>> {
    let mut rest: Vec<(Vector3<f64>, f64)> = pts.to_vec();
    let mut out = Vec::new();
    let mut rng = kinematics::rng::SplitMix64::new(0x4E45_4544_4C45);
    for _ in 0..3 {
        if rest.len() < 4 {
            break;
        }
        let mut best: Option<(f64, Vector3<f64>, Vector3<f64>)> = None;
        for _ in 0..300 {
            let a = rest[(rng.next_u64() % rest.len() as u64) as usize].0;
            let b = rest[(rng.next_u64() % rest.len() as u64) as usize].0;
            let Some(d) = (b - a).try_normalize(1e-9) else {
                continue;
            };
            if (b - a).norm() < 0.5 * min_length {
                continue;
            }
            let score: f64 = rest
                .iter()
                .filter(|(p, _)| {
                    let v = p - a;
                    (v - d * v.dot(&d)).norm() <= band
                })
                .map(|(_, w)| w)
                .sum();
            if best.as_ref().is_none_or(|(s, _, _)| score > *s) {
                best = Some((score, a, d));
            }
        }
        let Some((_, a, d)) = best else {
            break;
        };
        let (inl, out_pts): (Vec<_>, Vec<_>) = rest.iter().partition(|(p, _)| {
            let v = p - a;
            (v - d * v.dot(&d)).norm() <= band
        });
        if inl.len() < 4 {
            break;
        }
        out.push(inl);
        rest = out_pts;
    }
    out
}

/// A piece's centre, axis and extent along the axis.
type PieceFit = (Vector3<f64>, Vector3<f64>, f64, f64);

/// Joins pieces that continue one another: axes within 8 deg (when both are long enough
/// for their axes to mean something: 10 mm and 4 voxels), the centre of one within max(2 mm, half a voxel) of the other's line, and at
/// most 15 mm apart along it (a needle broken where its partial volume dips under the
/// threshold).
fn join_collinear(
    g: &crate::volume::Grid,
    mut pieces: Vec<Vec<(Vector3<f64>, f64)>>,
    voxel_mm: f64,
) -> Vec<Vec<(Vector3<f64>, f64)>> {
    let tol = (0.5 * voxel_mm).max(2.0);
    loop {
        let fits: Vec<Option<PieceFit>> = pieces
            .iter()
            .map(|p| {
                if p.len() < 3 {
                    return None;
                }
                let (l, _) = fit_points(g, p)?;
                Some((l.c, l.a, l.t_min, l.t_max))
            })
            .collect();
        let mut join = None;
        'search: for i in 0..pieces.len() {
            for j in i + 1..pieces.len() {
                let (Some((ci, ai, lo_i, hi_i)), Some((cj, aj, lo_j0, hi_j0))) = (fits[i], fits[j])
                else {
                    continue;
                };
                // A short piece's own axis means little (one thick slice): only long
                // pieces must agree in direction.
                let reliable = (4.0 * voxel_mm).max(10.0);
                let long = hi_i - lo_i >= reliable && hi_j0 - lo_j0 >= reliable;
                if long && ai.dot(&aj).abs() < 8f64.to_radians().cos() {
                    continue;
                }
                let off = |c: Vector3<f64>, p: Vector3<f64>, a: Vector3<f64>| {
                    let v = p - c;
                    (v - a * v.dot(&a)).norm()
                };
                if off(ci, cj, ai) > tol || (long && off(cj, ci, aj) > tol) {
                    continue;
                }
                // The gap between the extents along i's axis.
                let (mut lo_j, mut hi_j) = (f64::INFINITY, f64::NEG_INFINITY);
                for (p, _) in &pieces[j] {
                    let t = (p - ci).dot(&ai);
                    lo_j = lo_j.min(t);
                    hi_j = hi_j.max(t);
                }
                let gap = (lo_j - hi_i).max(lo_i - hi_j);
                if gap <= 15.0 {
                    join = Some((i, j));
                    break 'search;
                }
            }
        }
        match join {
            Some((i, j)) => {
                let pj = pieces.swap_remove(j);
                pieces[i].extend(pj);
            }
            None => return pieces,
        }
    }
}

/// Shape of a set of weighted points: its centre line and residual.
fn fit_points(g: &crate::volume::Grid, pts: &[(Vector3<f64>, f64)]) -> Option<(CentreLine, f64)> {
    let wsum: f64 = pts.iter().map(|p| p.1).sum();
    let c = pts.iter().map(|(p, w)| p * *w).sum::<Vector3<f64>>() / wsum;
    let cov = pts
        .iter()
        .map(|(p, w)| (p - c) * (p - c).transpose() * *w)
        .sum::<Matrix3<f64>>()
        / wsum;
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&x, &y| eig.eigenvalues[y].total_cmp(&eig.eigenvalues[x]));
    let a: Vector3<f64> = eig.eigenvectors.column(order[0]).into();
    let b1: Vector3<f64> = eig.eigenvectors.column(order[1]).into();
    let b2 = a.cross(&b1);
    let ts: Vec<f64> = pts.iter().map(|(p, _)| (p - c).dot(&a)).collect();
    let (t_min, t_max) = ts
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &t| {
            (lo.min(t), hi.max(t))
        });
    let ws: Vec<f64> = pts.iter().map(|p| p.1).collect();
    let y1: Vec<f64> = pts.iter().map(|(p, _)| (p - c).dot(&b1)).collect();
    let y2: Vec<f64> = pts.iter().map(|(p, _)| (p - c).dot(&b2)).collect();
    let line = CentreLine {
        c,
        a,
        b1,
        b2,
        k1: quadratic_fit(&ts, &y1, &ws),
        k2: quadratic_fit(&ts, &y2, &ws),
        t_min,
        t_max,
    };
    // A bend smaller than half the coarsest voxel is not resolved (thick slices put the
    // voxels on a staircase a quadratic would follow): the straight principal axis then.
    let mut line = line;
    let coarse = g.spacing.iter().cloned().fold(0.0, f64::max);
    if line.bend() < 0.5 * coarse {
        line.k1 = [0.0; 3];
        line.k2 = [0.0; 3];
    }
    let ss: f64 = pts
        .iter()
        .zip(&ts)
        .map(|((p, w), &t)| (p - line.at(t)).norm_squared() * w)
        .sum();
    Some((line, (ss / wsum).sqrt()))
}

/// The axis at the tip (toward the tip): the fitted curve's tangent when it is curved;
/// for a straight fit on slices of 2.5 mm or thinner, the principal axis of the deepest
/// 40 mm of the piece when they span 20 mm or more (a slight bend, or metal near the skin
/// that joined the piece, does not tilt it); on thicker slices the whole piece's axis
/// (40 mm hold too few slices).
fn tip_axis(
    g: &crate::volume::Grid,
    pts: &[(Vector3<f64>, f64)],
    line: &CentreLine,
    t_end: f64,
    sign: f64,
) -> Vector3<f64> {
    let global = line.tangent(t_end) * sign;
    let coarse = g.spacing.iter().cloned().fold(0.0, f64::max);
    if line.k1[2] != 0.0 || line.k2[2] != 0.0 || coarse > 2.5 {
        return global;
    }
    let deep: Vec<(Vector3<f64>, f64)> = pts
        .iter()
        .filter(|(p, _)| (t_end - (p - line.c).dot(&line.a)) * sign <= 40.0)
        .copied()
        .collect();
    match fit_points(g, &deep) {
        Some((l, _)) if l.t_max - l.t_min >= 20.0 => {
            let a = l.a;
            if a.dot(&global) < 0.0 { -a } else { a }
        }
        _ => global,
    }
}

/// Tip position along the centre line: the half-maximum of the intensity profile, searched
/// from `t_end - 8 mm` to `t_end + 8 mm` in the direction `sign`.
///
/// A voxel averages the needle over its extent `w` along the axis, so the voxels' share
/// of steel falls linearly from 1 to 0 over `w` centred on the tip; the half-maximum of
/// the profile sits where that share is `f_h` = (half - background) / (steel -
/// background), i.e. `(0.5 - f_h) w` past the tip (0 when the scale does not clip).
fn tip_along(ct: &Volume, line: &CentreLine, t_end: f64, sign: f64, steel_hu: f32) -> f64 {
    let step = 0.1;
    let n = (16.0 / step) as usize;
    let ts: Vec<f64> = (0..=n)
        .map(|i| t_end + sign * (-8.0 + i as f64 * step))
        .collect();
    // Past the fitted span the centre line is continued straight along the end's tangent.
    let end = line.at(t_end);
    let tan = line.tangent(t_end) * sign;
    let at = |t: f64| {
        let d = (t - t_end) * sign;
        if d <= 0.0 { line.at(t) } else { end + tan * d }
    };
    let prof: Vec<f32> = ts.iter().map(|&t| ct.sample(&at(t), -1000.0)).collect();
    let plateau = median(&prof[(2.0 / step) as usize..(6.0 / step) as usize]);
    let bg = median(&prof[(12.0 / step) as usize..]);
    let half = 0.5 * (plateau + bg);
    let f_h = f64::from((half - bg) / (steel_hu.max(plateau) - bg).max(1.0));
    let sp = ct.grid.spacing;
    let u = ct.grid.direction.transpose() * tan;
    let w = u.x.abs() * sp[0] + u.y.abs() * sp[1] + u.z.abs() * sp[2];
    let bias = (0.5 - f_h).max(0.0) * w;
    // The first crossing below the half-maximum after the plateau.
    let start = (4.0 / step) as usize;
    for i in start..prof.len() - 1 {
        if prof[i] >= half && prof[i + 1] < half {
            let f = f64::from((prof[i] - half) / (prof[i] - prof[i + 1]));
            return ts[i] + sign * (f * step - bias);
        }
    }
    t_end
}

fn median(v: &[f32]) -> f32 {
    let mut s = v.to_vec();
    s.sort_by(f32::total_cmp);
    s[s.len() / 2]
}

/// Finds the needle in `ct` (HU), with an optional planned path as a prior.
pub fn locate_needle(
    ct: &Volume,
    prior: Option<&NeedlePrior>,
    o: &NeedleOptions,
) -> NeedleDetection {
    let t0 = std::time::Instant::now();
    let idx = candidates(ct, o.threshold_hu);
    let comps = sparse_components(&idx, ct.grid.dims);
    let voxel_mm = ct.grid.spacing.iter().cloned().fold(0.0, f64::max);
    let mut rejected = NeedleRejections::default();
    let mut best: Option<(f64, NeedleDetection)> = None;
    let n_comp = comps.len().min(o.max_components);
    // Thick slices put a needle's voxels on a staircase up to half a slice off its line.
    let max_residual = o.max_residual_mm.max(0.45 * voxel_mm);
    let mut pieces: Vec<Vec<(Vector3<f64>, f64)>> = Vec::new();
    for comp in comps.iter().take(o.max_components) {
        let pts = component_points(ct, comp, o.threshold_hu);
        // A component of a few voxels cannot reach the minimum length alone, but may be a
        // piece of a needle whose partial volume dipped below the threshold.
        if (comp.len() as f64) < o.min_length_mm / voxel_mm {
            pieces.push(pts);
            continue;
        }
        match fit_points(&ct.grid, &pts) {
            Some((_, res)) if res > max_residual => {
                // The band holds a needle's voxels on a thick slice's staircase.
                let split = straight_pieces(&pts, o.min_length_mm, (0.6 * voxel_mm).max(1.5));
                if split.is_empty() {
                    rejected.not_straight += 1;
                }
                pieces.extend(split);
            }
            Some(_) => pieces.push(pts),
            None => {}
        }
    }
    let pieces = join_collinear(&ct.grid, pieces, voxel_mm);
    for pts in &pieces {
        let Some((line, residual)) = fit_points(&ct.grid, pts) else {
            continue;
        };
        let length = line.t_max - line.t_min;
        if length < o.min_length_mm {
            rejected.too_short += 1;
            continue;
        }
        if residual > max_residual {
            rejected.not_straight += 1;
            continue;
        }
        let (d_lo, d_hi) = (
            body_depth_mm(ct, &line.at(line.t_min)),
            body_depth_mm(ct, &line.at(line.t_max)),
        );
        // The tip is the deeper end; with a prior, the end nearer the target when both
        // ends are in the body.
        let mut tip_at_max = d_hi >= d_lo;
        if let Some(pr) = prior {
            let tg = Vector3::from(pr.target_lps_mm);
            if d_lo >= o.min_tip_depth_mm && d_hi >= o.min_tip_depth_mm {
                tip_at_max = (line.at(line.t_max) - tg).norm() <= (line.at(line.t_min) - tg).norm();
            }
        }
        let (t_end, sign, depth) = if tip_at_max {
            (line.t_max, 1.0, d_hi)
        } else {
            (line.t_min, -1.0, d_lo)
        };
        if depth < o.min_tip_depth_mm {
            rejected.not_in_body += 1;
            continue;
        }
        let t_tip = tip_along(ct, &line, t_end, sign, o.steel_hu);
        let tip = if (t_tip - t_end) * sign > 0.0 {
            line.at(t_end) + line.tangent(t_end) * sign * (t_tip - t_end) * sign
        } else {
            line.at(t_tip)
        };
        let axis = tip_axis(&ct.grid, pts, &line, t_end, sign);
        // Entry: from the tip outward, the last point still in the body.
        let t_out = if tip_at_max { line.t_min } else { line.t_max };
        let inside = |t: f64| body_depth_mm(ct, &line.at(t)) > 0.5;
        let entry_seen = !inside(t_out);
        let t_entry = if entry_seen {
            let (mut a, mut b) = (t_end, t_out);
            for _ in 0..30 {
                let m = 0.5 * (a + b);
                if inside(m) { a = m } else { b = m }
            }
            0.5 * (a + b)
        } else {
            t_out
        };
        let entry = line.at(t_entry);
        let inside_mm = (t_end - t_entry).abs();
        let mut score = (inside_mm / 20.0).min(1.0)
            * (-(residual / max_residual).powi(2)).exp().max(0.2)
            * if entry_seen { 1.0 } else { 0.85 };
        if let Some(pr) = prior {
            let (e, t) = (
                Vector3::from(pr.entry_lps_mm),
                Vector3::from(pr.target_lps_mm),
            );
            let d = (t - e).normalize();
            let off = {
                let v = tip - e;
                (v - d * v.dot(&d)).norm()
            };
            let ang = axis.dot(&d).clamp(-1.0, 1.0).acos().to_degrees();
            score *= (-(off / 20.0).powi(2) - (ang / 25.0).powi(2))
                .exp()
                .max(0.05);
        }
        let det = NeedleDetection {
            found: true,
            tip_lps_mm: tip.into(),
            axis: axis.into(),
            entry_lps_mm: entry.into(),
            entry_seen,
            confidence: score.clamp(0.0, 1.0),
            length_mm: (t_tip - t_out).abs(),
            shaft_axis: (line.tangent(t_entry) * sign).into(),
            curvature_per_mm: line.curvature().into(),
            bend_mm: line.bend(),
            residual_mm: residual,
            candidate_voxels: idx.len(),
            components: n_comp,
            rejected: NeedleRejections::default(),
            elapsed_s: 0.0,
        };
        if best.as_ref().is_none_or(|(s, _)| score > *s) {
            best = Some((score, det));
        }
    }
    let mut out = match best {
        Some((_, mut d)) => {
            d.rejected = rejected;
            d
        }
        None => NeedleDetection::none(idx.len(), n_comp, rejected),
    };
    out.elapsed_s = t0.elapsed().as_secs_f64();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Grid;

    /// A water cylinder (r = 80 mm, axis z) in air, 1 mm voxels.
    fn body() -> Volume {
        let g = Grid::axis_aligned([200, 200, 60], [1.0, 1.0, 1.0], [-100.0, -100.0, 0.0]);
        let mut v = Volume::filled(g.clone(), -1000.0);
        for (n, x) in v.data.iter_mut().enumerate() {
            let [i, j, _] = g.ijk(n);
            let p = g.to_lps(&Vector3::new(i as f64, j as f64, 0.0));
            if p.x.hypot(p.y) <= 80.0 {
                *x = 40.0;
            }
        }
        v
    }

    /// Burns a segment of steel (3071 HU) of radius `r` into `v`.
    fn burn(v: &mut Volume, a: Vector3<f64>, b: Vector3<f64>, r: f64) {
        let g = v.grid.clone();
        for n in 0..v.data.len() {
            let [i, j, k] = g.ijk(n);
            let p = g.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
            let d = (b - a).normalize();
            let t = (p - a).dot(&d).clamp(0.0, (b - a).norm());
            if (p - (a + d * t)).norm() <= r {
                v.data[n] = 3071.0;
            }
        }
    }

    #[test]
    fn finds_a_straight_needle_and_its_entry() {
        let mut v = body();
        // From outside (y = -110 clipped to the grid) through the skin at y = -80 to a tip.
        let (a, tip) = (
            Vector3::new(0.0, -99.0, 30.0),
            Vector3::new(10.0, -20.0, 30.0),
        );
        burn(&mut v, a, tip, 0.8);
        let d = locate_needle(&v, None, &NeedleOptions::default());
        assert!(d.found, "{d:?}");
        let t = Vector3::from(d.tip_lps_mm);
        assert!((t - tip).norm() < 1.0, "tip {t:?}");
        let ax = Vector3::from(d.axis);
        assert!(ax.dot(&(tip - a).normalize()) > 0.999);
        assert!(d.entry_seen);
        // The skin is the circle r = 80 mm.
        let e = Vector3::from(d.entry_lps_mm);
        assert!((e.x.hypot(e.y) - 80.0).abs() < 1.5, "entry {e:?}");
    }

    #[test]
    fn clips_and_wires_are_not_needles() {
        let mut v = body();
        // A clip (6 mm) inside, a wire lying outside along the skin.
        burn(
            &mut v,
            Vector3::new(20.0, 0.0, 20.0),
            Vector3::new(26.0, 0.0, 20.0),
            0.8,
        );
        burn(
            &mut v,
            Vector3::new(-40.0, -85.0, 10.0),
            Vector3::new(40.0, -85.0, 50.0),
            0.6,
        );
        let d = locate_needle(&v, None, &NeedleOptions::default());
        assert!(!d.found, "{d:?}");
        assert_eq!(d.rejected.too_short, 1);
        assert_eq!(d.rejected.not_in_body, 1);
        // No metal at all.
        let d = locate_needle(&body(), None, &NeedleOptions::default());
        assert!(!d.found && d.candidate_voxels == 0);
    }
}
