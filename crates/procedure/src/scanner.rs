//! The simulated CT scanner: check scans of the MIRD phantom with the needle (and any other
//! metal) rendered in, as a scanner's reconstruction shows them.
//!
//! Physics, in order (docs/PROCEDURE.md has the limits):
//!
//! 1. **Anatomy**: the analytic MIRD phantom (`imaging::synth`) sampled once per
//!    procedure on the check-scan grid (in-plane `pixel_mm`, slices `slice_mm` apart and
//!    as thick), without the nodule; the nodule is painted per scan where the needle has
//!    pushed it.
//! 2. **Metal with partial volume**: each voxel near a metal segment averages 3 x 3 x 7
//!    point samples across its in-plane size and its slice thickness; a voxel a fraction
//!    f filled by steel reads `(1 - f) anatomy + f steel_hu` (steel's attenuation is
//!    ~20 times the scale's top, so even a small fraction saturates).
//! 3. **Beam hardening and streaks**: per slice with metal, the metal's line integrals
//!    (parallel beam, `angles` views over 180 deg) on a coarse grid are compressed by the
//!    polychromatic beam, `p' = p0 ln(1 + p / p0)`; the share of the error `p' - p` the
//!    scanner's own correction leaves is filtered (Ram-Lak) and back-projected into a
//!    streak image (dark along the metal's long axis, bright beside it) added to the slice.
//! 4. **Noise and the scale**: Gaussian quantum noise, then the 12-bit range of CT
//!    numbers [-1024, 3071]; outside the reconstruction field of view the padding value.

use imaging::synth::{PADDING_HU, SynthCt, mird_ct, phantom_hu};
use imaging::volume::{Grid, Volume};
use kinematics::rng::SplitMix64;
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The top of the 12-bit scale of CT numbers.
pub const MAX_HU: f32 = 3071.0;
/// The bottom of the scale inside the field of view.
pub const MIN_HU: f32 = -1024.0;

/// Settings of the simulated scanner.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ScannerSettings {
    /// In-plane pixel size (mm).
    pub pixel_mm: f64,
    /// Image matrix (pixels per row and column).
    pub matrix: usize,
    /// Slice thickness and spacing of check scans (mm).
    pub slice_mm: f64,
    /// Reconstruction field of view (mm).
    pub fov_mm: f64,
    /// Quantum noise (HU, standard deviation).
    pub noise_hu: f64,
    /// The CT number steel would have on an unlimited scale (HU).
    pub steel_hu: f64,
    /// Whether beam hardening streaks are simulated.
    pub streaks: bool,
    /// The coarse grid of the streak simulation (pixels per side).
    pub streak_grid: usize,
    /// Views of the streak simulation over 180 degrees.
    pub angles: usize,
    /// Beam hardening: the line integral (HU mm) at which the polychromatic compression
    /// `p0 ln(1 + p / p0)` halves the slope of the measured integral.
    pub hardening_p0: f64,
    /// The share of the compression error left after the scanner's own beam-hardening
    /// correction (calibrated so that a 100 mm in-plane needle streaks by a few hundred HU,
    /// as clinical check scans show).
    pub hardening_residual: f64,
    /// CTDIvol of a check scan (mGy).
    pub check_ctdi_mgy: f64,
    /// CTDIvol of the planning scan (mGy).
    pub planning_ctdi_mgy: f64,
}

impl Default for ScannerSettings {
    fn default() -> Self {
        Self {
            pixel_mm: 0.9,
            matrix: 512,
            slice_mm: 1.25,
            fov_mm: 460.0,
            noise_hu: 12.0,
            steel_hu: 20_000.0,
            streaks: true,
            streak_grid: 128,
            angles: 180,
            hardening_p0: 60_000.0,
            hardening_residual: 0.3,
            // The paper's phantom biopsy protocol (GE 750HD, 120 kVp, 40 mAs).
            check_ctdi_mgy: 0.89,
            planning_ctdi_mgy: 6.0,
        }
    }
}

/// A straight piece of metal: a cylinder from `a` to `b` (LPS mm) of radius `r` (mm).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct MetalSegment {
    /// One end (LPS mm).
    pub a: [f64; 3],
    /// The other end (LPS mm).
    pub b: [f64; 3],
    /// Radius (mm).
    pub radius_mm: f64,
}

impl MetalSegment {
    fn dist(&self, p: &Vector3<f64>) -> f64 {
        let (a, b) = (Vector3::from(self.a), Vector3::from(self.b));
        let d = b - a;
        let t = ((p - a).dot(&d) / d.norm_squared().max(1e-12)).clamp(0.0, 1.0);
        (p - (a + d * t)).norm()
    }
}

/// Metal as a chain of segments: a bent needle, a wire, a clip.
pub fn polyline(points: &[Vector3<f64>], radius_mm: f64) -> Vec<MetalSegment> {
    points
        .windows(2)
        .map(|w| MetalSegment {
            a: w[0].into(),
            b: w[1].into(),
            radius_mm,
        })
        .collect()
}

/// The anatomy of a procedure on the check-scan grid, over a z range, without the nodule.
#[derive(Clone, Debug)]
pub struct Anatomy {
    /// The phantom's CT numbers (no noise, no nodule).
    pub volume: Volume,
    /// The phantom's settings (for the nodule's CT number and the field of view).
    synth: SynthCt,
}

impl Anatomy {
    /// Samples the phantom on the check grid of `s` for slice centres in `z_range_mm`.
    pub fn new(s: &ScannerSettings, z_range_mm: [f64; 2]) -> Self {
        let synth = SynthCt {
            spacing_mm: [s.pixel_mm, s.pixel_mm, s.slice_mm],
            half_width_mm: s.pixel_mm * s.matrix as f64 / 2.0,
            z_range_mm,
            fov_diameter_mm: s.fov_mm,
            noise_hu: 0.0,
            couch: true,
            nodule: None,
            supersample: 1,
            seed: 0,
            thorax: None,
        };
        let (volume, _) = mird_ct(&synth);
        Self { volume, synth }
    }

    /// A CT resampled (trilinear) onto the check grid of `s`, centred on the CT in-plane,
    /// for slice centres in `z_range_mm`; the nodule is the CT's own.
    pub fn from_volume(ct: &Volume, s: &ScannerSettings, z_range_mm: [f64; 2]) -> Self {
        let (lo, hi) = ct.grid.lps_bounds();
        let c = (lo + hi) / 2.0;
        let half = s.pixel_mm * s.matrix as f64 / 2.0;
        let nz = ((z_range_mm[1] - z_range_mm[0]) / s.slice_mm)
            .round()
            .max(0.0) as usize
            + 1;
        let grid = Grid::axis_aligned(
            [s.matrix, s.matrix, nz],
            [s.pixel_mm, s.pixel_mm, s.slice_mm],
            [
                c.x - half + s.pixel_mm / 2.0,
                c.y - half + s.pixel_mm / 2.0,
                z_range_mm[0],
            ],
        );
        let mut volume = Volume::filled(grid.clone(), MIN_HU);
        let plane = s.matrix * s.matrix;
        volume
            .data
            .par_chunks_mut(plane)
            .enumerate()
            .for_each(|(k, sl)| {
                for (idx, v) in sl.iter_mut().enumerate() {
                    let p = grid.to_lps(&Vector3::new(
                        (idx % s.matrix) as f64,
                        (idx / s.matrix) as f64,
                        k as f64,
                    ));
                    *v = ct.sample(&p, MIN_HU).max(MIN_HU);
                }
            });
        let synth = SynthCt {
            spacing_mm: [s.pixel_mm, s.pixel_mm, s.slice_mm],
            half_width_mm: half,
            z_range_mm,
            fov_diameter_mm: s.fov_mm,
            noise_hu: 0.0,
            couch: false,
            nodule: None,
            supersample: 1,
            seed: 0,
            thorax: None,
        };
        Self { volume, synth }
    }

    /// The z range of slice centres held (mm).
    pub fn z_range(&self) -> [f64; 2] {
        let g = &self.volume.grid;
        [
            g.origin.z,
            g.origin.z + g.spacing[2] * (g.dims[2] - 1) as f64,
        ]
    }
}

/// What a check scan shows: the nodule where it is now and the metal in the patient.
#[derive(Clone, Debug, Default)]
pub struct ScanContents {
    /// The nodule (centre LPS mm, radius mm), if any.
    pub nodule: Option<([f64; 3], f64)>,
    /// Metal segments (the needle, clips, wires).
    pub metal: Vec<MetalSegment>,
    /// The nodule's centres over the X-ray time of a scan across a breath (LPS mm): the
    /// nodule is rendered as their average (blurred); empty: at `nodule`'s centre.
    pub nodule_path: Vec<[f64; 3]>,
}

/// Renders a check scan of slices `k0..k1` of `anatomy`'s grid.
pub fn check_scan(
    anatomy: &Anatomy,
    s: &ScannerSettings,
    contents: &ScanContents,
    slices: std::ops::Range<usize>,
    seed: u64,
) -> Volume {
    let ag = &anatomy.volume.grid;
    let k1 = slices.end.min(ag.dims[2]);
    let k0 = slices.start.min(k1.saturating_sub(1));
    let plane = ag.dims[0] * ag.dims[1];
    let mut grid = ag.clone();
    grid.dims[2] = k1 - k0;
    grid.origin = ag.to_lps(&Vector3::new(0.0, 0.0, k0 as f64));
    let mut out = Volume {
        grid: grid.clone(),
        data: anatomy.volume.data[k0 * plane..k1 * plane].to_vec(),
    };
    if let Some((c, r)) = contents.nodule {
        let path = if contents.nodule_path.is_empty() {
            vec![c]
        } else {
            contents.nodule_path.clone()
        };
        paint_nodule(&mut out, &anatomy.synth, &path, r);
    }
    let steel = s.steel_hu as f32;
    let r_fov = s.fov_mm / 2.0;
    out.data
        .par_chunks_mut(plane)
        .enumerate()
        .for_each(|(k, slice)| {
            let z = grid.to_lps(&Vector3::new(0.0, 0.0, k as f64)).z;
            let segs: Vec<&MetalSegment> = contents
                .metal
                .iter()
                .filter(|m| {
                    let (lo, hi) = (m.a[2].min(m.b[2]), m.a[2].max(m.b[2]));
                    lo - m.radius_mm <= z + s.slice_mm && hi + m.radius_mm >= z - s.slice_mm
                })
                .collect();
            let mut metal = vec![0f32; plane];
            if !segs.is_empty() {
                metal_fraction(&grid, k, &segs, &mut metal);
                for (v, f) in slice.iter_mut().zip(&metal) {
                    if *f > 0.0 {
                        *v = (1.0 - f) * *v + f * steel;
                    }
                }
                if s.streaks {
                    let st = streaks(&grid, &metal, s);
                    for (v, d) in slice.iter_mut().zip(&st) {
                        *v += d;
                    }
                }
            }
            let mut rng =
                SplitMix64::new(seed ^ ((k0 + k) as u64).wrapping_mul(0xA076_1D64_78BD_642F));
            for (idx, v) in slice.iter_mut().enumerate() {
                let (i, j) = (idx % grid.dims[0], idx / grid.dims[0]);
                let c = grid.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
                if c.x.hypot(c.y) > r_fov {
                    *v = PADDING_HU;
                } else {
                    *v = (*v + (rng.normal() * s.noise_hu) as f32).clamp(MIN_HU, MAX_HU);
                }
            }
        });
    out
}

/// Paints the nodule (supersampled at its boundary) into `vol`: the average of the
/// nodule at each centre of `path` (one centre: a still nodule).
fn paint_nodule(vol: &mut Volume, synth: &SynthCt, path: &[[f64; 3]], r: f64) {
    let g = vol.grid.clone();
    let Some(first) = path.first() else {
        return;
    };
    let (mut lo, mut hi) = (Vector3::from(*first), Vector3::from(*first));
    for c in path {
        lo = lo.inf(&Vector3::from(*c));
        hi = hi.sup(&Vector3::from(*c));
    }
    let withs: Vec<SynthCt> = path
        .iter()
        .map(|c| SynthCt {
            nodule: Some((*c, r)),
            ..synth.clone()
        })
        .collect();
    let range = g.index_ranges(
        &(lo - Vector3::repeat(r + 2.0)),
        &(hi + Vector3::repeat(r + 2.0)),
    );
    let n = 3;
    for k in range[2].clone() {
        for j in range[1].clone() {
            for i in range[0].clone() {
                let p = g.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
                let mut acc = 0.0;
                for a in 0..n {
                    for b in 0..n {
                        for d in 0..n {
                            let off = |t: usize, sp: f64| ((t as f64 + 0.5) / n as f64 - 0.5) * sp;
                            let q = p + Vector3::new(
                                off(a, g.spacing[0]),
                                off(b, g.spacing[1]),
                                off(d, g.spacing[2]),
                            );
                            for with in &withs {
                                acc += phantom_hu(&q, with);
                            }
                        }
                    }
                }
                vol.data[g.index(i, j, k)] = acc / (n * n * n * withs.len()) as f32;
            }
        }
    }
}

/// The fraction of each pixel of slice `k` filled by metal (point samples over the pixel
/// and the slice thickness).
fn metal_fraction(g: &Grid, k: usize, segs: &[&MetalSegment], out: &mut [f32]) {
    let (ns, nz) = (3usize, 7usize);
    for m in segs {
        let (a, b) = (Vector3::from(m.a), Vector3::from(m.b));
        let zc = g.to_lps(&Vector3::new(0.0, 0.0, k as f64)).z;
        // The segment's part within this slab, to bound the pixels examined.
        let d = b - a;
        let (za, zb) = (zc - g.spacing[2], zc + g.spacing[2]);
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        if d.z.abs() > 1e-9 {
            let (ta, tb) = ((za - a.z) / d.z, (zb - a.z) / d.z);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        } else if a.z < za - m.radius_mm || a.z > zb + m.radius_mm {
            continue;
        }
        if t0 > t1 {
            continue;
        }
        let (p0, p1) = (a + d * t0, a + d * t1);
        let pad = m.radius_mm + g.spacing[0].max(g.spacing[1]);
        let (lo, hi) = (p0.inf(&p1), p0.sup(&p1));
        let r = g.index_ranges(
            &Vector3::new(lo.x - pad, lo.y - pad, zc),
            &Vector3::new(hi.x + pad, hi.y + pad, zc),
        );
        for j in r[1].clone() {
            for i in r[0].clone() {
                let c = g.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
                // Pixels whose centre is far from the axis are skipped.
                if m.dist(&c)
                    > m.radius_mm + 0.5 * (g.spacing[0].hypot(g.spacing[1]) + g.spacing[2])
                {
                    continue;
                }
                let mut hit = 0usize;
                for sa in 0..ns {
                    for sb in 0..ns {
                        for sz in 0..nz {
                            let off = |t: usize, n: usize, sp: f64| {
                                ((t as f64 + 0.5) / n as f64 - 0.5) * sp
                            };
                            let q = c + Vector3::new(
                                off(sa, ns, g.spacing[0]),
                                off(sb, ns, g.spacing[1]),
                                off(sz, nz, g.spacing[2]),
                            );
                            if m.dist(&q) <= m.radius_mm {
                                hit += 1;
                            }
                        }
                    }
                }
                let idx = i + g.dims[0] * j;
                out[idx] = (out[idx] + hit as f32 / (ns * ns * nz) as f32).min(1.0);
            }
        }
    }
}

/// The streak image (HU) of one slice's metal (`metal`: fraction per pixel).
fn streaks(g: &Grid, metal: &[f32], s: &ScannerSettings) -> Vec<f32> {
    let (nx, ny) = (g.dims[0], g.dims[1]);
    let n = s.streak_grid.max(8);
    // Metal on the coarse grid: steel HU x fraction, averaged over the coarse pixel.
    let (fx, fy) = (nx as f64 / n as f64, ny as f64 / n as f64);
    let cp = g.spacing[0] * fx; // coarse pixel (mm)
    let mut coarse = vec![0f64; n * n];
    for j in 0..ny {
        for i in 0..nx {
            let f = metal[i + nx * j];
            if f > 0.0 {
                let (ci, cj) = (((i as f64) / fx) as usize, ((j as f64) / fy) as usize);
                coarse[ci.min(n - 1) + n * cj.min(n - 1)] += f64::from(f) * s.steel_hu / (fx * fy);
            }
        }
    }
    // Forward projection: for each view, the line integrals (HU mm) over detector bins of
    // one coarse pixel, by splatting each metal pixel onto its bin (linear weights).
    let bins = 2 * n;
    let half = bins as f64 / 2.0;
    let c0 = (n as f64 - 1.0) / 2.0;
    let metal_px: Vec<(f64, f64, f64)> = (0..n * n)
        .filter(|&q| coarse[q] != 0.0)
        .map(|q| ((q % n) as f64 - c0, (q / n) as f64 - c0, coarse[q] * cp))
        .collect();
    let mut filtered = vec![0f64; s.angles * bins];
    // Ram-Lak kernel in units of coarse pixels.
    let kernel = |m: i64| -> f64 {
        if m == 0 {
            0.25
        } else if m % 2 == 0 {
            0.0
        } else {
            -1.0 / ((m * m) as f64 * std::f64::consts::PI.powi(2))
        }
    };
    let kern: Vec<f64> = (-(bins as i64)..=bins as i64).map(kernel).collect();
    for a in 0..s.angles {
        let th = std::f64::consts::PI * a as f64 / s.angles as f64;
        let (c, sn) = (th.cos(), th.sin());
        let mut p = vec![0f64; bins];
        for &(x, y, v) in &metal_px {
            let t = x * c + y * sn + half;
            let b = t.floor();
            let w = t - b;
            let b = b as i64;
            if b >= 0 && (b as usize) < bins {
                p[b as usize] += v * (1.0 - w);
            }
            if b + 1 >= 0 && ((b + 1) as usize) < bins {
                p[(b + 1) as usize] += v * w;
            }
        }
        // The polychromatic beam measures less than the linear integral.
        let err: Vec<f64> = p
            .iter()
            .map(|&x| s.hardening_residual * (s.hardening_p0 * (1.0 + x / s.hardening_p0).ln() - x))
            .collect();
        let row = &mut filtered[a * bins..(a + 1) * bins];
        for (b, e) in err.iter().enumerate() {
            if *e == 0.0 {
                continue;
            }
            for (o, r) in row.iter_mut().enumerate() {
                *r += e * kern[(o as i64 - b as i64 + bins as i64) as usize];
            }
        }
    }
    // Back-projection onto the coarse grid (HU mm / mm per coarse pixel -> HU).
    let scale = std::f64::consts::PI / s.angles as f64 / cp;
    let mut img = vec![0f64; n * n];
    for a in 0..s.angles {
        let th = std::f64::consts::PI * a as f64 / s.angles as f64;
        let (c, sn) = (th.cos(), th.sin());
        let row = &filtered[a * bins..(a + 1) * bins];
        for j in 0..n {
            for i in 0..n {
                let t = (i as f64 - c0) * c + (j as f64 - c0) * sn + half;
                let b = t.floor();
                let w = t - b;
                let b = b as usize;
                if b + 1 < bins {
                    img[i + n * j] += row[b] * (1.0 - w) + row[b + 1] * w;
                }
            }
        }
    }
    // Bilinear up-sampling to the slice.
    let mut out = vec![0f32; nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            let (x, y) = (
                ((i as f64 + 0.5) / fx - 0.5).clamp(0.0, n as f64 - 1.0),
                ((j as f64 + 0.5) / fy - 0.5).clamp(0.0, n as f64 - 1.0),
            );
            let (x0, y0) = ((x as usize).min(n - 2), (y as usize).min(n - 2));
            let (wx, wy) = (x - x0 as f64, y - y0 as f64);
            let v = img[x0 + n * y0] * (1.0 - wx) * (1.0 - wy)
                + img[x0 + 1 + n * y0] * wx * (1.0 - wy)
                + img[x0 + n * (y0 + 1)] * (1.0 - wx) * wy
                + img[x0 + 1 + n * (y0 + 1)] * wx * wy;
            out[i + nx * j] = (v * scale) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> ScannerSettings {
        ScannerSettings {
            pixel_mm: 1.0,
            matrix: 160,
            fov_mm: 500.0,
            noise_hu: 0.0,
            ..ScannerSettings::default()
        }
    }

    #[test]
    fn a_needle_saturates_and_streaks_darken_along_it() {
        let s = small();
        let an = Anatomy::new(&s, [560.0, 580.0]);
        let c = ScanContents {
            nodule: None,
            metal: polyline(
                &[
                    Vector3::new(-60.0, -60.0, 570.0),
                    Vector3::new(20.0, 0.0, 570.0),
                ],
                0.635,
            ),
            ..ScanContents::default()
        };
        let v = check_scan(&an, &s, &c, 0..an.volume.grid.dims[2], 1);
        let g = &v.grid;
        // On the needle: the top of the scale.
        assert_eq!(v.sample(&Vector3::new(-20.0, -30.0, 570.0), 0.0), MAX_HU);
        // The streak image is dark beyond the needle's ends along its axis and the
        // slices away from the needle are untouched by metal.
        let plain = check_scan(
            &an,
            &ScannerSettings {
                streaks: false,
                ..small()
            },
            &c,
            0..g.dims[2],
            1,
        );
        let beyond = Vector3::new(44.0, 18.0, 570.0);
        assert!(v.sample(&beyond, 0.0) < plain.sample(&beyond, 0.0) - 20.0);
        // Bright beside it.
        let beside = Vector3::new(-23.0, -26.0, 570.0);
        assert!(v.sample(&beside, 0.0) > plain.sample(&beside, 0.0) + 20.0);
        let far = Vector3::new(0.0, 0.0, 560.0);
        assert_eq!(v.sample(&far, 0.0), plain.sample(&far, 0.0));
    }
}
