//! The automatic thoracic structures on the synthetic thorax CT: time per step, and
//! the vesselness against the phantom's known vessel tree (docs/BENCHMARKS.md).
//!
//! ```text
//! cargo run --release -p imaging --example anatomy -- [SPACING_XY SPACING_Z [HALF_WIDTH]]
//! ```
//! Default 1.0 x 1.0 x 1.25 mm over 400 mm; `0.78 0.78 1.25 200` is a 512 x 512 x 313
//! scan.

use imaging::anatomy::{AnatomyOptions, DIAMETER_PER_SIGMA, names, thoracic_structures};
use imaging::segment::{SegmentOptions, segment};
use imaging::synth::{SynthCt, mird_ct};
use imaging::thorax_phantom::{Thorax, branch_found};
use std::sync::Arc;
use std::time::Instant;

fn main() {
    let args: Vec<f64> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("numbers"))
        .collect();
    let (sxy, sz) = (
        args.first().copied().unwrap_or(1.0),
        args.get(1).copied().unwrap_or(1.25),
    );
    let half = args.get(2).copied().unwrap_or(200.0);
    // A fourth argument 0: the plain MIRD phantom (no vessels: every vessel voxel is a
    // false positive).
    let plain = args.get(3) == Some(&0.0);
    let o = SynthCt {
        spacing_mm: [sxy, sxy, sz],
        half_width_mm: half,
        z_range_mm: [300.0, 300.0 + 312.0 * sz],
        supersample: 2,
        thorax: (!plain).then(|| Arc::new(Thorax::new(7, SynthCt::default().nodule))),
        ..SynthCt::default()
    };
    let t = Instant::now();
    let (ct, _) = mird_ct(&o);
    println!(
        "CT {:?} voxels of {:?} mm made in {:.1} s",
        ct.grid.dims,
        ct.grid.spacing,
        t.elapsed().as_secs_f64()
    );
    let t = Instant::now();
    let seg = segment(&ct, &SegmentOptions::default()).expect("segment");
    let t_seg = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let a = thoracic_structures(&ct, &seg, &AnatomyOptions::default());
    let t_all = t.elapsed().as_secs_f64();
    println!("segmentation {t_seg:.2} s; thoracic structures {t_all:.2} s:");
    for (n, s) in &a.timings {
        println!("  {n:<22} {s:.2} s");
    }
    println!("{}", a.summary());
    for n in &a.notes {
        println!("note: {n}");
    }
    let large = a.get(names::VESSELS_LARGE).expect("large");
    let small = a.get(names::VESSELS_SMALL).expect("small");
    let mut any = large.clone();
    for (d, s) in any.data.iter_mut().zip(&small.data) {
        *d |= *s;
    }
    for (name, m) in [("large", large), ("small", small)] {
        let n = m.count();
        if let Some(c) = m.centroid() {
            println!("{name} vessel voxels: {n}, centroid {c:?}");
        }
    }
    let Some(thorax) = o.thorax.as_ref() else {
        return;
    };
    for (lo, hi) in [(3.0, 100.0), (1.5, 3.0)] {
        let v: Vec<_> = thorax
            .vessels
            .iter()
            .filter(|b| b.diameter_mm >= lo && b.diameter_mm < hi)
            .collect();
        let found = v.iter().filter(|b| branch_found(b, &any) >= 0.7).count();
        if std::env::var_os("SHOW_MISSED").is_some() {
            for b in v.iter().filter(|b| branch_found(b, &any) < 0.7) {
                println!(
                    "  missed d {:.1} mm, {:?} -> {:?}, found {:.2}",
                    b.diameter_mm,
                    b.a.map(|v| v.round()),
                    b.b.map(|v| v.round()),
                    branch_found(b, &any)
                );
            }
        }
        let in_class = v
            .iter()
            .filter(|b| branch_found(b, if lo >= 3.0 { large } else { small }) >= 0.5)
            .count();
        println!(
            "vessels {lo}-{hi} mm: {found}/{} found ({:.0} %), {in_class} in their diameter class",
            v.len(),
            100.0 * found as f64 / v.len().max(1) as f64
        );
    }
    println!("diameter per sigma {DIAMETER_PER_SIGMA}");
}
