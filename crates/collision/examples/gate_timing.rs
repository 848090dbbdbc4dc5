//! Times [`Scene::gate_query`] (the 400 Hz loop's collision query) on the default MIRD
//! scene over a joint trajectory, each call after evicting the caches, the way the loop
//! meets a new configuration; then again at once (warm), and the slowest cold calls once
//! more to tell a slow configuration from a stall of the machine.
//!
//! ```text
//! cargo run --release -p collision --example gate_timing -- trajectory.csv [evict_mb]
//! ```
//!
//! `trajectory.csv` holds one configuration per line (7 joint values, rad and m), for
//! example a demo recording's commanded joints (docs/BENCHMARKS.md, "the live loop").

use collision::{Scene, SceneConfig};
use kinematics::JointVector;
use std::hint::black_box;
use std::time::Instant;

/// Summary line of a sample of call times (us).
fn summary(name: &str, v: &mut [f64]) {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let mean = v.iter().sum::<f64>() / n as f64;
    println!(
        "{name:12} n {n} mean {mean:6.1} p50 {:6.1} p99 {:6.1} max {:6.1} us; over 500 us {}, over 1 ms {}",
        v[n / 2],
        v[n * 99 / 100],
        v[n - 1],
        v.iter().filter(|x| **x > 500.0).count(),
        v.iter().filter(|x| **x > 1000.0).count()
    );
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or("usage: gate_timing trajectory.csv [evict_mb]")?;
    let evict_mb: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(16);
    let mut qs = Vec::new();
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{path}: {e}"))?;
    for (i, line) in text.lines().enumerate() {
        let v: Vec<f64> = line
            .split(',')
            .map(|x| x.trim().parse())
            .collect::<Result<_, _>>()
            .map_err(|e| format!("{path}:{}: {e}", i + 1))?;
        if v.len() != 7 {
            return Err(format!("{path}:{}: {} values, expected 7", i + 1, v.len()).into());
        }
        qs.push(JointVector::from_column_slice(&v));
    }
    qs.dedup();
    if qs.is_empty() {
        return Err(format!("{path}: no configurations").into());
    }
    let scene = Scene::new(&SceneConfig::default())?;
    let mut junk = vec![0u8; evict_mb << 20];
    let mut evict = || {
        for (k, b) in junk.iter_mut().enumerate().step_by(64) {
            *b = b.wrapping_add(k as u8);
        }
        black_box(&junk);
    };
    let time = |f: &dyn Fn()| {
        let t0 = Instant::now();
        f();
        t0.elapsed().as_secs_f64() * 1e6
    };
    let gate = |q: &JointVector| {
        black_box(scene.gate_query(q, 0.002));
    };
    let (mut cold, mut warm) = (Vec::new(), Vec::new());
    for q in &qs {
        evict();
        cold.push(time(&|| gate(q)));
        warm.push(time(&|| gate(q)));
    }
    let mut slowest: Vec<(f64, usize)> = cold.iter().copied().zip(0..).collect();
    slowest.sort_by(|a, b| b.0.total_cmp(&a.0));
    summary("cold", &mut cold);
    summary("warm", &mut warm);
    for &(t, i) in slowest.iter().take(5) {
        let mut again: Vec<f64> = (0..7)
            .map(|_| {
                evict();
                time(&|| gate(&qs[i]))
            })
            .collect();
        again.sort_by(f64::total_cmp);
        println!(
            "slowest: configuration {i} cold {t:.0} us; cold again, median of 7: {:.0} us",
            again[3]
        );
    }
    Ok(())
}
