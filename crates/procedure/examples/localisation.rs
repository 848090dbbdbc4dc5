//! Localisation figures over many simulated check scans, per slice thickness:
//! `cargo run --release -p procedure --example localisation -- [CASES]` (docs/BENCHMARKS.md).

use procedure::eval::cases;
use procedure::scanner::{Anatomy, ScannerSettings};

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    for slice_mm in [0.625, 1.25, 2.5, 5.0] {
        let s = ScannerSettings {
            slice_mm,
            ..ScannerSettings::default()
        };
        let an = Anatomy::new(&s, [520.0, 620.0]);
        let c = cases(&an, &s, n, 2026);
        let needles: Vec<_> = c.iter().filter(|x| x.needle).collect();
        let missed = needles.iter().filter(|x| !x.found).count();
        let false_pos = c.iter().filter(|x| !x.needle && x.found).count();
        let metal_only = c.iter().filter(|x| !x.needle && x.other_metal).count();
        let mut tip: Vec<f64> = needles
            .iter()
            .filter(|x| x.found)
            .map(|x| x.tip_error_mm)
            .collect();
        let mut ax: Vec<f64> = needles
            .iter()
            .filter(|x| x.found)
            .map(|x| x.axis_error_deg)
            .collect();
        tip.sort_by(f64::total_cmp);
        ax.sort_by(f64::total_cmp);
        let q = |v: &[f64], f: f64| v[((f * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        let t: f64 = c.iter().map(|x| x.elapsed_s).sum::<f64>() / c.len() as f64;
        println!(
            "{slice_mm} mm slices: {} needles ({missed} missed), tip error median {:.2} / p90 {:.2} / max {:.2} mm, axis error median {:.2} / p90 {:.2} / max {:.2} deg; {} scans without a needle ({metal_only} with a clip and a lead): {false_pos} false positive(s); mean {:.1} ms per scan",
            needles.len(),
            q(&tip, 0.5),
            q(&tip, 0.9),
            tip[tip.len() - 1],
            q(&ax, 0.5),
            q(&ax, 0.9),
            ax[ax.len() - 1],
            c.len() - needles.len(),
            t * 1e3
        );
    }
}
