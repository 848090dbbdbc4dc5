//! The reports of `workspace` (the paper's sampled protocol and the regular grid, the
//! coverage by side) and `cones` (the exact approach map beside the sampled analysis).

use super::cones::{self, ExactConfig};
use super::plot::heat_map;
use super::workspace::{self as ws, Side, classify, coverage, coverage_markdown};
use super::{ExperimentError, Options, png};
use collision::workspace::{N_DIR_BINS, WorkspaceResult};
use std::fmt::Write as _;
use std::path::Path;

/// The paper's number of sampled configurations.
pub const PAPER_SAMPLES: u64 = 1_770_000;
/// The paper's conclusion.
pub const PAPER_CLAIM: &str = "full access to the lungs from multiple orientations";

fn err(dir: &Path, msg: impl ToString) -> ExperimentError {
    ExperimentError::Write {
        path: dir.to_path_buf(),
        msg: msg.to_string(),
    }
}

/// `workspace`: both protocols with `opts.size` samples (default the paper's 1.77e6).
pub fn run_workspace(
    dir: &Path,
    opts: &Options,
) -> Result<(serde_json::Value, String), ExperimentError> {
    let scene = ws::default_scene().map_err(|e| err(dir, e))?;
    let samples = opts.size.map_or(PAPER_SAMPLES, |s| s as u64);
    let mut md = String::from("# Workspace over the skin (the paper's protocol)\n\n");
    let _ = writeln!(
        md,
        "The collision crate's analysis on the MIRD scene: a configuration counts for a skin vertex when it is collision-free, its tip lies within 5 mm of the vertex and the needle points into the body; its direction sets one of {N_DIR_BINS} bins. Paper: {PAPER_SAMPLES} samples, \"{PAPER_CLAIM}\".\n\nSides by the outward normal in the transverse plane: within 45 deg of anterior (-y) or posterior (+y), otherwise lateral.\n"
    );
    let mut runs = Vec::new();
    for grid in [false, true] {
        let (r, run) = ws::run_protocol(&scene, samples, grid).map_err(|e| err(dir, e))?;
        let sub = dir.join(&run.protocol);
        let cfg = collision::WorkspaceConfig {
            samples,
            grid,
            ..Default::default()
        };
        collision::report::write_outputs(&r, &cfg, &sub).map_err(|e| err(&sub, e))?;
        let over: Vec<usize> = (0..r.over_lung.len()).filter(|&v| r.over_lung[v]).collect();
        trunk_map(
            &dir.join(format!("{}_map.png", run.protocol)),
            &format!("{}: reached bins", run.protocol),
            &r,
            &r.directions,
            &over,
        )?;
        let _ = writeln!(
            md,
            "## {} ({} configurations, {:.1} % colliding, {} free within 5 mm of the skin)\n",
            if grid {
                "Regular grid"
            } else {
                "Halton sequence (the paper's sampling)"
            },
            run.summary.samples,
            100.0 * run.summary.colliding_share,
            run.summary.free_near_skin
        );
        md.push_str(&coverage_markdown(&run.coverage));
        let _ = writeln!(
            md,
            "\nHeat map `{0}_map.png`: x the angle of the outward normal around the body axis (deg; 0 anterior, +90 the patient's left, +-180 posterior), y the height z (m); colour the mean reached bins per vertex over the lungs (grey: no vertex). Heat maps and cones as PLY in `{0}/` (the collision crate's outputs).\n",
            run.protocol
        );
        runs.push(run);
    }
    let json = serde_json::json!({
        "paper_samples": PAPER_SAMPLES,
        "paper_claim": PAPER_CLAIM,
        "runs": runs,
    });
    Ok((json, md))
}

/// Every `n`-th of `items` so that about `keep` remain (all when `keep` is `None` or
/// not smaller).
pub fn spread<T: Copy>(items: &[T], keep: Option<usize>) -> Vec<T> {
    match keep {
        Some(k) if k > 0 && k < items.len() => (0..k).map(|i| items[i * items.len() / k]).collect(),
        _ => items.to_vec(),
    }
}

/// Heat map over the trunk (x: angle around the body axis from anterior, deg, +: the
/// patient's left; y: height z, m) of the mean reached bins per vertex of `vertices`.
fn trunk_map(
    path: &Path,
    title: &str,
    r: &WorkspaceResult,
    dirs: &[u128],
    vertices: &[usize],
) -> Result<(), ExperimentError> {
    const COLS: usize = 36;
    const ROWS: usize = 24;
    let (z0, z1) = vertices
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            let z = r.skin.vertices[v].z;
            (a.min(z), b.max(z))
        });
    let mut sum = vec![0.0; ROWS * COLS];
    let mut n = vec![0u32; ROWS * COLS];
    for &v in vertices {
        let nrm = r.normals[v];
        let ang = nrm.x.atan2(-nrm.y).to_degrees();
        let c = (((ang + 180.0) / 360.0 * COLS as f64) as usize).min(COLS - 1);
        let z = r.skin.vertices[v].z;
        let row = (((z - z0) / (z1 - z0).max(1e-9) * ROWS as f64) as usize).min(ROWS - 1);
        sum[row * COLS + c] += dirs[v].count_ones() as f64;
        n[row * COLS + c] += 1;
    }
    let cells: Vec<Option<f64>> = sum
        .iter()
        .zip(&n)
        .map(|(s, &k)| (k > 0).then(|| s / k as f64))
        .collect();
    let hi = cells.iter().flatten().fold(1.0f64, |a, &b| a.max(b));
    png(
        path.to_path_buf(),
        heat_map(
            path,
            title,
            ("angle (deg)", (-180.0, 180.0)),
            ("z (m)", (z0, z1)),
            ROWS,
            COLS,
            &cells,
            (0.0, hi),
        ),
    )
}

/// `cones`: the exact map over `opts.vertices` vertices over the lungs (default all) and
/// `opts.bins` bins (default all 71), beside the sampled analysis of `opts.size` samples
/// (default 1.77e6).
pub fn run_cones(
    dir: &Path,
    opts: &Options,
) -> Result<(serde_json::Value, String), ExperimentError> {
    let scene = ws::default_scene().map_err(|e| err(dir, e))?;
    let samples = opts.size.map_or(PAPER_SAMPLES, |s| s as u64);
    let (r, sampled) = ws::run_protocol(&scene, samples, false).map_err(|e| err(dir, e))?;
    let over: Vec<usize> = (0..r.over_lung.len()).filter(|&v| r.over_lung[v]).collect();
    let vertices = spread(&over, opts.vertices);
    let all_bins: Vec<usize> = (0..N_DIR_BINS).collect();
    let bins = spread(&all_bins, opts.bins);
    let mask = bins.iter().fold(0u128, |m, &k| m | 1u128 << k);
    let t0 = std::time::Instant::now();
    let exact = cones::exact_map(&scene, &r, &vertices, Some(&bins), &ExactConfig::default());
    let seconds = t0.elapsed().as_secs_f64();
    let masked: Vec<u128> = r.directions.iter().map(|d| d & mask).collect();
    let cov_exact = coverage(&r, &exact, Some(&vertices));
    let cov_sampled = coverage(&r, &masked, Some(&vertices));
    let mut dis = Vec::new();
    for s in Side::ALL {
        let vs: Vec<usize> = vertices
            .iter()
            .copied()
            .filter(|&v| classify(&r.normals[v]) == s)
            .collect();
        let (only_s, only_e) = cones::disagreement(&r.directions, &exact, &vs, mask);
        dis.push(
            serde_json::json!({"side": s.name(), "sampled_only": only_s, "exact_only": only_e}),
        );
    }
    let (only_s, only_e) = cones::disagreement(&r.directions, &exact, &vertices, mask);
    trunk_map(
        &dir.join("exact_map.png"),
        "exact: reached bins",
        &r,
        &exact,
        &vertices,
    )?;
    trunk_map(
        &dir.join("sampled_map.png"),
        "sampled: reached bins",
        &r,
        &masked,
        &vertices,
    )?;
    let mut md = String::from("# Exact approach map of the skin over the lungs\n\n");
    let _ = writeln!(
        md,
        "For {} of the {} skin vertices over the lungs and {} of the {N_DIR_BINS} direction bins, a deterministic search asks what the sampled analysis asks of a sample: a collision-free configuration (q7 = 0) with the tip within {} mm of the vertex and the needle in the bin. The needle-task IK aims at the bin's centre and four directions halfway to its corners ({} IK seeds each); when that comes near, at a 5 x 5 grid of directions over the bin, edges included, with the tip on the vertex, lifted off the skin or backed off along the needle. Every configuration found is tested against the criterion by FK and the scene's collision check. Beside it, the sampled analysis ({} Halton samples) on the same vertices and bins. Paper: \"{PAPER_CLAIM}\". Run time of the exact map: {seconds:.1} s.\n",
        vertices.len(),
        over.len(),
        bins.len(),
        ExactConfig::default().tip_tolerance * 1e3,
        ExactConfig::default().attempts,
        samples
    );
    let _ = writeln!(md, "## Exact map\n\n{}", coverage_markdown(&cov_exact));
    let _ = writeln!(
        md,
        "## Sampled analysis, same vertices and bins\n\n{}",
        coverage_markdown(&cov_sampled)
    );
    let _ = writeln!(
        md,
        "## Disagreement\n\n(vertex, bin) pairs the sampled analysis reached and the exact map did not: {only_s}; the exact map reached and the sampled analysis did not: {only_e}.\n\n| side | sampled only | exact only |\n|---|---|---|"
    );
    for d in &dis {
        let _ = writeln!(
            md,
            "| {} | {} | {} |",
            d["side"].as_str().unwrap_or(""),
            d["sampled_only"],
            d["exact_only"]
        );
    }
    let _ = writeln!(
        md,
        "\nHeat maps `exact_map.png` and `sampled_map.png`: x the angle of the outward normal around the body axis (deg; 0 anterior, +90 the patient's left, +-180 posterior), y the height z (m); colour the mean reached bins per vertex (grey: no vertex)."
    );
    let json = serde_json::json!({
        "paper_claim": PAPER_CLAIM,
        "samples": samples,
        "vertices": vertices.len(),
        "vertices_over_lungs": over.len(),
        "bins": bins.len(),
        "seconds": seconds,
        "exact": cov_exact,
        "sampled": cov_sampled,
        "sampled_only": only_s,
        "exact_only": only_e,
        "disagreement": dis,
        "sampled_summary": sampled.summary,
    });
    Ok((json, md))
}
