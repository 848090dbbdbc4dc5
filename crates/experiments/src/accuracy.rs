//! The paper's teleoperated accuracy test in the twin: 16 bull's-eyes on a 4 x 4 grid
//! (10 mm pitch, in the plane across the needle at a mid-range pose). A scripted
//! operator closes the loop through the endoscope view, not on the encoders: it commands
//! the IK solution (nominal model) for its aim, sees the tip's offset from the bull's-eye
//! in the target plane with the view's noise (`view_sd` per axis, Gaussian), moves its
//! aim by what it sees and repeats until it sees less than `tolerance` or
//! `max_corrections` are used. The error is the true tip's distance from the bull's-eye
//! centre in the target plane (where the needle punctures it).

use super::bench::{Bench, ErrorSources, MoveTiming};
use kinematics::ik::{SolveOptions, Target, solve};
use kinematics::{JointVector, RobotModel, Vector3, rng::SplitMix64};
use rayon::prelude::*;
use serde::Serialize;
use twin::{TwinError, TwinParams};

/// The paper's numbers: 0.73 +- 0.30 mm over 16 bull's-eyes.
pub const PAPER_MEAN_MM: f64 = 0.73;
/// The paper's sd (mm).
pub const PAPER_SD_MM: f64 = 0.30;

/// The operator's view noise per axis (mm) fitted to the paper's accuracy
/// (`ctbot experiments fit`, docs/TWIN.md "The fit").
pub const FITTED_VIEW_SD_MM: f64 = 0.67;

/// Settings of a run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AccuracyConfig {
    /// Grid side (4: the paper's 16 targets).
    pub side: usize,
    /// Grid pitch (m).
    pub pitch: f64,
    /// Error sources.
    pub sources: ErrorSources,
    /// Move timing.
    pub timing: MoveTiming,
    /// Stop correcting below this seen error (m).
    pub tolerance: f64,
    /// The operator's view noise per in-plane axis (m, sd): how well the tip's offset from
    /// the bull's-eye is judged through the endoscope.
    pub view_sd: f64,
    /// Corrections after the first move.
    pub max_corrections: usize,
    /// Seed.
    pub seed: u64,
}

impl Default for AccuracyConfig {
    fn default() -> Self {
        AccuracyConfig {
            side: 4,
            pitch: 0.010,
            sources: ErrorSources::ALL,
            timing: MoveTiming::default(),
            tolerance: 0.3e-3,
            view_sd: FITTED_VIEW_SD_MM * 1e-3,
            max_corrections: 5,
            seed: 0x5EED_0016,
        }
    }
}

/// One target.
#[derive(Clone, Debug, Serialize)]
pub struct TargetResult {
    /// Target (m, base frame).
    pub target: [f64; 3],
    /// True error at the end, in the target plane (mm).
    pub error_mm: f64,
    /// The error the operator saw at the end (mm).
    pub seen_error_mm: f64,
    /// In-plane error after the first move, before any correction (mm).
    pub first_error_mm: f64,
    /// Corrections used.
    pub corrections: usize,
}

/// The result.
#[derive(Clone, Debug, Serialize)]
pub struct AccuracyResult {
    /// Mean true error (mm).
    pub mean_mm: f64,
    /// Its sd (mm).
    pub sd_mm: f64,
    /// Mean error after the first move (open loop, mm).
    pub open_loop_mean_mm: f64,
    /// The paper's mean (mm).
    pub paper_mean_mm: f64,
    /// The paper's sd (mm).
    pub paper_sd_mm: f64,
    /// Per target.
    pub targets: Vec<TargetResult>,
}

/// Seeds the fit and the error budget average the protocol over: 16 targets are a small
/// sample (one run's mean scatters by about 15 %).
pub const SEEDS: usize = 8;

/// The protocol's figures averaged over several seeds.
#[derive(Clone, Debug, Serialize)]
pub struct SeedAverage {
    /// Mean of the runs' mean errors (mm).
    pub mean_mm: f64,
    /// Mean of the runs' sds (mm).
    pub sd_mm: f64,
    /// Mean of the runs' first-move errors (mm).
    pub open_loop_mean_mm: f64,
    /// Each run's mean error (mm).
    pub means_mm: Vec<f64>,
}

/// Runs the protocol `seeds` times (seeds `cfg.seed`, `cfg.seed + 1`, ..., in parallel)
/// and averages the figures.
pub fn over_seeds(
    params: &TwinParams,
    cfg: &AccuracyConfig,
    seeds: usize,
) -> Result<SeedAverage, TwinError> {
    let runs = (0..seeds.max(1) as u64)
        .into_par_iter()
        .map(|k| {
            run(
                params,
                &AccuracyConfig {
                    seed: cfg.seed.wrapping_add(k),
                    ..*cfg
                },
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let n = runs.len() as f64;
    let avg = |f: fn(&AccuracyResult) -> f64| runs.iter().map(f).sum::<f64>() / n;
    Ok(SeedAverage {
        mean_mm: avg(|r| r.mean_mm),
        sd_mm: avg(|r| r.sd_mm),
        open_loop_mean_mm: avg(|r| r.open_loop_mean_mm),
        means_mm: runs.iter().map(|r| r.mean_mm).collect(),
    })
}

/// Mean and sample sd.
pub fn mean_sd(x: &[f64]) -> (f64, f64) {
    let n = x.len().max(1) as f64;
    let m = x.iter().sum::<f64>() / n;
    let v = x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, v.sqrt())
}

/// The reference pose: the middle of every range, q7 at 20 mm.
pub fn reference(model: &RobotModel) -> JointVector {
    let mid = (model.lower_limits() + model.upper_limits()) * 0.5;
    JointVector::from_fn(|i, _| if i == 6 { 0.02 } else { mid[i] })
}

/// Runs the test.
pub fn run(params: &TwinParams, cfg: &AccuracyConfig) -> Result<AccuracyResult, TwinError> {
    if cfg.side == 0
        || !(cfg.pitch > 0.0
            && cfg.tolerance > 0.0
            && cfg.view_sd.is_finite()
            && cfg.view_sd >= 0.0)
    {
        return Err(TwinError::Param(
            "accuracy: side >= 1, pitch > 0, tolerance > 0 and view sd >= 0 required".into(),
        ));
    }
    let model = RobotModel::new(params.model).map_err(|e| TwinError::Model(format!("{e:?}")))?;
    let q_ref = reference(&model);
    let ref_pose = kinematics::fk_tip(&model, &q_ref);
    let centre = ref_pose.translation.vector;
    let axis: Vector3 = ref_pose.rotation.matrix().column(2).into_owned();
    let u: Vector3 = ref_pose.rotation.matrix().column(0).into_owned();
    let v: Vector3 = ref_pose.rotation.matrix().column(1).into_owned();
    let mut bench = Bench::new(params.clone(), cfg.sources, cfg.timing, &q_ref, cfg.seed)?;
    let opts = SolveOptions {
        tol_position: 1e-6,
        tol_orientation: 1e-5,
        ..SolveOptions::default()
    };
    let half = (cfg.side as f64 - 1.0) * 0.5;
    let mut view = SplitMix64::new(cfg.seed ^ 0x0E7E_5C0E);
    // The in-plane part of an offset.
    let in_plane = |e: Vector3| e - axis * e.dot(&axis);
    let mut q = q_ref;
    let mut out = Vec::new();
    for r in 0..cfg.side {
        for c in 0..cfg.side {
            let target =
                centre + u * ((c as f64 - half) * cfg.pitch) + v * ((r as f64 - half) * cfg.pitch);
            let mut aim = target;
            let mut first = None;
            let mut used = 0;
            let mut seen_norm;
            loop {
                let sol = solve(&model, &q, &Target::Needle { tip: aim, axis }, &opts)
                    .map_err(|e| TwinError::Param(format!("accuracy: IK for a target: {e}")))?;
                q = sol.q;
                bench.move_to(&q);
                let true_err = in_plane(target - bench.tip().translation.vector);
                let noise = (u * view.normal() + v * view.normal()) * cfg.view_sd;
                let seen = true_err + noise;
                seen_norm = seen.norm();
                first.get_or_insert(true_err.norm());
                if seen_norm < cfg.tolerance || used == cfg.max_corrections {
                    break;
                }
                aim += seen;
                used += 1;
            }
            let error = in_plane(bench.tip().translation.vector - target).norm();
            out.push(TargetResult {
                target: [target.x, target.y, target.z],
                error_mm: error * 1e3,
                seen_error_mm: seen_norm * 1e3,
                first_error_mm: first.unwrap_or(0.0) * 1e3,
                corrections: used,
            });
        }
    }
    let errs: Vec<f64> = out.iter().map(|t| t.error_mm).collect();
    let (mean_mm, sd_mm) = mean_sd(&errs);
    let firsts: Vec<f64> = out.iter().map(|t| t.first_error_mm).collect();
    Ok(AccuracyResult {
        mean_mm,
        sd_mm,
        open_loop_mean_mm: mean_sd(&firsts).0,
        paper_mean_mm: PAPER_MEAN_MM,
        paper_sd_mm: PAPER_SD_MM,
        targets: out,
    })
}
