//! Needle localisation against known truth: needles inserted from random skin points of
//! the phantom's chest toward random lung targets, bent by the drawn curvature, rendered
//! by the scanner (partial volume, streaks, noise), optionally with other metal (a clip in
//! the lung, an ECG lead on the skin), then found; the errors are measured against the
//! simulator's needle. Used by the tests and by `ctbot procedure --bench-localisation`.

use crate::scanner::{Anatomy, MetalSegment, ScanContents, ScannerSettings, check_scan, polyline};
use crate::sim::NeedleTruth;
use imaging::needle::{NeedleDetection, NeedleOptions, NeedlePrior, locate_needle};
use kinematics::rng::SplitMix64;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// One localisation case and its errors.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Case {
    /// Whether a needle was in the scan.
    pub needle: bool,
    /// Whether other metal was in the scan.
    pub other_metal: bool,
    /// Whether a needle was found.
    pub found: bool,
    /// Tip error (mm), when a needle was in the scan and found.
    pub tip_error_mm: f64,
    /// Tip error along the needle (mm, positive: beyond the real tip).
    pub tip_error_along_mm: f64,
    /// Axis error (deg).
    pub axis_error_deg: f64,
    /// Seconds of the localisation.
    pub elapsed_s: f64,
    /// Components rejected, by reason.
    pub rejected: imaging::needle::NeedleRejections,
}

/// A clip (8 mm, 1 mm thick) in the lung and an ECG lead lying on the anterior chest.
pub fn other_metal(rng: &mut SplitMix64) -> Vec<MetalSegment> {
    let c = Vector3::new(
        60.0 + 20.0 * rng.next_f64(),
        -20.0,
        560.0 + 20.0 * rng.next_f64(),
    );
    let mut v = polyline(&[c, c + Vector3::new(8.0, 0.0, 0.0)], 0.5);
    // The lead on the skin of the anterior chest (the trunk's surface near y = -100 mm).
    let lead: Vec<Vector3<f64>> = (0..12)
        .map(|i| {
            let x = -60.0 + 10.0 * i as f64;
            let y = -100.0 * (1.0 - (x / 200.0).powi(2)).sqrt() - 1.2;
            Vector3::new(x, y, 555.0 + 2.0 * i as f64)
        })
        .collect();
    v.extend(polyline(&lead, 0.6));
    v
}

/// Runs `n` cases (every third without a needle, every second with other metal).
pub fn cases(anatomy: &Anatomy, s: &ScannerSettings, n: usize, seed: u64) -> Vec<Case> {
    let mut rng = SplitMix64::new(seed);
    let zr = anatomy.z_range();
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let needle = i % 3 != 2;
        let other = i % 2 == 1;
        // A lung target and an anterior-lateral entry; 8-20 deg of craniocaudal tilt.
        let side = if rng.next_f64() < 0.5 { -1.0 } else { 1.0 };
        let zc = 0.5 * (zr[0] + zr[1]);
        let target = Vector3::new(
            side * (60.0 + 30.0 * rng.next_f64()),
            -20.0 - 20.0 * rng.next_f64(),
            zc + 6.0 * (rng.next_f64() - 0.5),
        );
        let ang = (-60.0 - 50.0 * rng.next_f64()).to_radians();
        let tilt = (8.0 + 12.0 * rng.next_f64()).to_radians()
            * if rng.next_f64() < 0.5 { -1.0 } else { 1.0 };
        let out_dir = Vector3::new(side * ang.cos().abs(), ang.sin(), tilt.tan()).normalize();
        // The skin along out_dir from the target: the first air voxel.
        let mut skin = target;
        for step in 0..400 {
            let p = target + out_dir * (step as f64 * 0.5);
            if anatomy.volume.sample(&p, -1000.0) < -900.0
                && p.y < 0.0
                && (p - target).norm() > 30.0
            {
                skin = p;
                break;
            }
        }
        let dir = (target - skin).normalize();
        let mut truth = NeedleTruth::at_skin(skin, dir, rng.next_f64() * std::f64::consts::TAU);
        let depth = (target - skin).norm() * (0.5 + 0.5 * rng.next_f64());
        truth.insert(depth, (0.3 + 0.5 * rng.next_f64()) * 1e-3);
        let mut metal = if needle { truth.metal() } else { Vec::new() };
        if other {
            metal.extend(other_metal(&mut rng));
        }
        let (tip, tip_dir) = (truth.tip(), truth.tip_dir);
        let zs = [skin.z.min(tip.z) - 8.0, skin.z.max(tip.z) + 8.0];
        let g = &anatomy.volume.grid;
        let k = |z: f64| {
            ((z - g.origin.z) / g.spacing[2])
                .round()
                .clamp(0.0, (g.dims[2] - 1) as f64) as usize
        };
        let vol = check_scan(
            anatomy,
            s,
            &ScanContents {
                nodule: None,
                metal,
                ..ScanContents::default()
            },
            k(zs[0])..k(zs[1]) + 1,
            seed ^ i as u64,
        );
        let prior = NeedlePrior {
            entry_lps_mm: skin.into(),
            target_lps_mm: target.into(),
        };
        let d: NeedleDetection = locate_needle(&vol, Some(&prior), &NeedleOptions::default());
        let err = Vector3::from(d.tip_lps_mm) - tip;
        out.push(Case {
            needle,
            other_metal: other,
            found: d.found,
            tip_error_mm: if needle && d.found { err.norm() } else { 0.0 },
            tip_error_along_mm: if needle && d.found {
                err.dot(&tip_dir)
            } else {
                0.0
            },
            axis_error_deg: if needle && d.found {
                Vector3::from(d.axis)
                    .dot(&tip_dir)
                    .clamp(-1.0, 1.0)
                    .acos()
                    .to_degrees()
            } else {
                0.0
            },
            elapsed_s: d.elapsed_s,
            rejected: d.rejected,
        });
    }
    out
}
