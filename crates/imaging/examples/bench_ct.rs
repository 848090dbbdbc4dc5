//! The imaging speed benchmark (results in docs/BENCHMARKS.md).
//!
//! ```text
//! cargo run --release -p imaging --example bench_ct -- write /tmp/ct512   # 512x512x300 DICOM
//! /usr/bin/time -v target/release/examples/bench_ct run /tmp/ct512        # timings + peak RSS
//! ```
//!
//! `run` times: reading the series, the segmentation, the surfaces of the CT patient,
//! the scene's distance fields, and the plan for the right-upper-lobe target.

use collision::scene::{Scene, SceneConfig};
use imaging::io::dicom::{WriteOptions, read_series, write_series};
use imaging::patient::{Placement, SurfaceOptions, ct_structures};
use imaging::plan::{PlanImage, PlanOptions, plan};
use imaging::synth::{SynthCt, mird_ct};
use indicatif::ProgressBar;
use nalgebra::Vector3;
use std::path::PathBuf;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(cmd), Some(dir)) = (args.get(1), args.get(2)) else {
        anyhow::bail!("usage: bench_ct write|run DIR");
    };
    let dir = PathBuf::from(dir);
    let target = Vector3::new(-85.0, -30.0, 570.0);
    match cmd.as_str() {
        "write" => {
            // 512 x 512 pixels of 0.8 mm (41 cm), 300 slices of 1.25 mm (z 300..673.75).
            let o = SynthCt {
                spacing_mm: [0.8, 0.8, 1.25],
                half_width_mm: 204.8,
                z_range_mm: [300.0, 300.0 + 299.0 * 1.25],
                supersample: 1,
                ..SynthCt::default()
            };
            let (v, _) = mird_ct(&o);
            let files = write_series(&v, &dir, &WriteOptions::default())?;
            println!("wrote {} slices of {:?}", files.len(), v.grid.dims);
        }
        "run" => {
            let t = Instant::now();
            let s = read_series(&dir, None, &ProgressBar::hidden())?;
            let t_read = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let seg = imaging::segment(&s.volume, &Default::default())?;
            let t_seg = t.elapsed().as_secs_f64();
            println!(
                "dims {:?}: read {t_read:.2} s, segment {t_seg:.2} s, load+segment {:.2} s",
                s.volume.grid.dims,
                t_read + t_seg
            );
            let cfg = SceneConfig::default();
            let pl = Placement::nominal(&seg, Some(&target), &cfg.table);
            let t = Instant::now();
            let (st, _) = ct_structures(&seg, &pl, &SurfaceOptions::default())?;
            println!(
                "surfaces {:.2} s ({} triangles)",
                t.elapsed().as_secs_f64(),
                st.iter().map(|s| s.mesh.len()).sum::<usize>()
            );
            let t = Instant::now();
            let scene = Scene::from_structures(&cfg, st)?;
            println!("scene {:.2} s", t.elapsed().as_secs_f64());
            let model = kinematics::RobotModel::new(cfg.robot.model)
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let t = Instant::now();
            let image = PlanImage {
                ct: &s.volume,
                seg: &seg,
                placement: &pl,
                padding_below_hu: -1500.0,
            };
            let r = plan(&image, &scene, &model, &target, &PlanOptions::default())?;
            println!(
                "plan {:.2} s: {} plans of {} directions, rejected {}",
                t.elapsed().as_secs_f64(),
                r.plans.len(),
                r.candidates,
                r.rejected
            );
        }
        other => anyhow::bail!("unknown command {other}"),
    }
    Ok(())
}
