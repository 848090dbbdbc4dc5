//! The fit of the twin to the paper's figures (`ctbot experiments fit`).
//!
//! The robot's mechanical sources keep their physical values (data sheets and estimates,
//! [`twin::imperfections`]); what the paper's figures fix is fitted:
//!
//! 1. **Repeatability** (a repeated sequence, 64 poses x 5): the twin's own spread is
//!    measured with an exact tracker; the tracker's noise per axis is then what makes up
//!    the paper's figure, `sd^2 = sd_robot^2 + 3 sigma^2` for position and orientation
//!    (independent Gaussian noise on three axes).
//! 2. **Accuracy** (the operator closing the loop through the endoscope): the operator's
//!    view noise, by regula falsi on the mean error of the paper's 16-target protocol
//!    averaged over several seeds (the same seeds each time), bracketed in [0, 3] mm.
//! 3. **Stiffness**: measured, not fitted: a force across the needle at the outstretched
//!    arm, the deflection in the physics.
//!
//! The result gives every figure beside the paper's with its residual, and says which
//! figures the robot's own sources do not explain.

use crate::accuracy::{self, AccuracyConfig};
use crate::bench::{ErrorSources, TrackerNoise};
use crate::repeatability::{self, RepeatabilityConfig};
use kinematics::{JointVector, Vector3};
use serde::Serialize;
use twin::{Twin, TwinError, TwinParams};

/// The figures to fit to.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PaperFigures {
    /// Repeatability, position sd (mm).
    pub repeatability_mm: f64,
    /// Repeatability, orientation sd (deg).
    pub repeatability_deg: f64,
    /// Accuracy, mean error (mm).
    pub accuracy_mean_mm: f64,
    /// Accuracy, sd (mm).
    pub accuracy_sd_mm: f64,
    /// Tip stiffness, lower bound (N/mm).
    pub stiffness_n_per_mm: f64,
}

impl PaperFigures {
    /// The paper's.
    pub const PAPER: PaperFigures = PaperFigures {
        repeatability_mm: repeatability::PAPER_SD_MM,
        repeatability_deg: repeatability::PAPER_SD_DEG,
        accuracy_mean_mm: accuracy::PAPER_MEAN_MM,
        accuracy_sd_mm: accuracy::PAPER_SD_MM,
        stiffness_n_per_mm: twin::params::PAPER_TIP_STIFFNESS * 1e-3,
    };
}

/// Settings of the fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitConfig {
    /// The repeatability protocol.
    pub repeatability: RepeatabilityConfig,
    /// The accuracy protocol the result is reported on.
    pub accuracy: AccuracyConfig,
    /// Secant iterations at most.
    pub iterations: usize,
    /// Seeds the paper-protocol accuracy is averaged over (16 targets are a small sample:
    /// one run's mean scatters by about 15 %).
    pub accuracy_seeds: usize,
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            repeatability: RepeatabilityConfig::default(),
            accuracy: AccuracyConfig::default(),
            iterations: 8,
            accuracy_seeds: accuracy::SEEDS,
        }
    }
}

/// One figure, fitted or measured.
#[derive(Clone, Debug, Serialize)]
pub struct Figure {
    /// What it is.
    pub name: String,
    /// The paper's value.
    pub paper: f64,
    /// The twin's with the fitted values.
    pub twin: f64,
    /// `(twin - paper) / paper` (%).
    pub residual_pct: f64,
    /// The robot's own sources alone (tracker exact, operator's view exact).
    pub robot_alone: f64,
    /// How it was used: "fitted", "predicted" or "measured".
    pub role: &'static str,
}

/// The fit's result.
#[derive(Clone, Debug, Serialize)]
pub struct FitResult {
    /// Fitted tracker position noise per axis (mm).
    pub tracker_position_mm: f64,
    /// Fitted tracker rotation noise per axis (deg).
    pub tracker_rotation_deg: f64,
    /// Fitted operator's view noise per axis (mm).
    pub view_sd_mm: f64,
    /// The secant's iterates `(view sd mm, mean error mm)`.
    pub view_iterates: Vec<(f64, f64)>,
    /// The paper-protocol accuracy mean of each seed (mm).
    pub accuracy_means_by_seed: Vec<f64>,
    /// Every figure.
    pub figures: Vec<Figure>,
    /// What the robot's sources do not explain, in words.
    pub unexplained: Vec<String>,
}

/// The twin's tip stiffness (N/mm) at the outstretched arm (q4 = q5 = q6 = 0, q7 at
/// 20 mm, the stage mid-range) for a force of `force` N across the needle: the smaller of
/// the two directions, from the settled deflection of the physics (gravity off, so only
/// the load deflects it).
pub fn tip_stiffness(params: &TwinParams, force: f64) -> Result<f64, TwinError> {
    let mut p = params.clone();
    p.gravity = [0.0; 3];
    let mut twin = Twin::new(p)?;
    let q = JointVector::from_column_slice(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.02]);
    let mut worst = f64::INFINITY;
    for col in 0..2 {
        twin.reset(&q);
        twin.set_tip_force(Vector3::zeros());
        twin.run_for(0.2);
        let rest = twin.tip_pose();
        let dir: Vector3 = rest.rotation.matrix().column(col).into_owned();
        twin.set_tip_force(dir * force);
        twin.run_for(1.5);
        let moved = (twin.tip_pose().translation.vector - rest.translation.vector).dot(&dir);
        if moved > 0.0 {
            worst = worst.min(force / moved * 1e-3);
        }
    }
    twin.set_tip_force(Vector3::zeros());
    Ok(worst)
}

fn pct(twin: f64, paper: f64) -> f64 {
    (twin - paper) / paper * 100.0
}

/// Fits the tracker and the operator's view to `paper` (see the module documentation).
pub fn fit(
    params: &TwinParams,
    paper: &PaperFigures,
    cfg: &FitConfig,
    progress: &dyn Fn(&str),
) -> Result<FitResult, TwinError> {
    // 1. Repeatability: the robot alone, then the tracker that makes up the rest.
    progress("repeatability with an exact tracker");
    let exact = RepeatabilityConfig {
        sources: ErrorSources {
            tracker: TrackerNoise::NONE,
            ..cfg.repeatability.sources
        },
        ..cfg.repeatability
    };
    let robot = repeatability::run(params, &exact)?;
    let sigma = |paper: f64, robot: f64| ((paper * paper - robot * robot).max(0.0) / 3.0).sqrt();
    let tracker_position_mm = sigma(paper.repeatability_mm, robot.sd_mm);
    let tracker_rotation_deg = sigma(paper.repeatability_deg, robot.sd_deg);
    progress("repeatability with the fitted tracker");
    let tracker = TrackerNoise {
        position_sd: tracker_position_mm * 1e-3,
        rotation_sd: tracker_rotation_deg.to_radians(),
    };
    let fitted_rep = repeatability::run(
        params,
        &RepeatabilityConfig {
            sources: ErrorSources {
                tracker,
                ..cfg.repeatability.sources
            },
            ..cfg.repeatability
        },
    )?;

    // 2. Accuracy: the paper's protocol, averaged over seeds.
    let over_seeds = |view_mm: f64| -> Result<(f64, f64, Vec<f64>), TwinError> {
        let a = accuracy::over_seeds(
            params,
            &AccuracyConfig {
                view_sd: view_mm * 1e-3,
                ..cfg.accuracy
            },
            cfg.accuracy_seeds,
        )?;
        Ok((a.mean_mm, a.sd_mm, a.means_mm))
    };
    // The view noise by regula falsi; at 0 it is the robot alone.
    let target = paper.accuracy_mean_mm;
    let mut iterates = Vec::new();
    let (mut lo, mut hi) = (0.0, 3.0);
    progress("accuracy: the operator's view noise");
    let robot_alone = over_seeds(lo)?;
    let f_lo = robot_alone.0 - target;
    iterates.push((lo, f_lo + target));
    let f_hi = over_seeds(hi)?.0 - target;
    iterates.push((hi, f_hi + target));
    let (mut flo, mut fhi) = (f_lo, f_hi);
    let mut x = if flo >= 0.0 { 0.0 } else { hi };
    if flo < 0.0 && fhi > 0.0 {
        for _ in 0..cfg.iterations {
            // Secant inside the bracket (regula falsi, Illinois weights).
            x = hi - fhi * (hi - lo) / (fhi - flo);
            let fx = over_seeds(x)?.0 - target;
            iterates.push((x, fx + target));
            progress(&format!(
                "accuracy: view {x:.3} mm -> mean {:.3} mm",
                fx + target
            ));
            if fx.abs() < 0.005 {
                break;
            }
            if fx > 0.0 {
                hi = x;
                fhi = fx;
                flo *= 0.5;
            } else {
                lo = x;
                flo = fx;
                fhi *= 0.5;
            }
        }
    }
    let view_sd_mm = x;
    let (acc_mean, acc_sd, acc_means) = over_seeds(view_sd_mm)?;
    let (robot_mean, robot_sd) = (robot_alone.0, robot_alone.1);

    // 3. Stiffness, measured.
    progress("tip stiffness");
    let stiff_small = tip_stiffness(params, 1.0)?;
    let stiff_8n = tip_stiffness(params, 8.0)?;

    let figures = vec![
        Figure {
            name: "repeatability, sd position (mm)".into(),
            paper: paper.repeatability_mm,
            twin: fitted_rep.sd_mm,
            residual_pct: pct(fitted_rep.sd_mm, paper.repeatability_mm),
            robot_alone: robot.sd_mm,
            role: "fitted",
        },
        Figure {
            name: "repeatability, sd orientation (deg)".into(),
            paper: paper.repeatability_deg,
            twin: fitted_rep.sd_deg,
            residual_pct: pct(fitted_rep.sd_deg, paper.repeatability_deg),
            robot_alone: robot.sd_deg,
            role: "fitted",
        },
        Figure {
            name: "accuracy, mean error (mm)".into(),
            paper: paper.accuracy_mean_mm,
            twin: acc_mean,
            residual_pct: pct(acc_mean, paper.accuracy_mean_mm),
            robot_alone: robot_mean,
            role: "fitted",
        },
        Figure {
            name: "accuracy, sd of the error (mm)".into(),
            paper: paper.accuracy_sd_mm,
            twin: acc_sd,
            residual_pct: pct(acc_sd, paper.accuracy_sd_mm),
            robot_alone: robot_sd,
            role: "predicted",
        },
        Figure {
            name: "tip stiffness at 1 N, outstretched arm (N/mm, paper: lower bound)".into(),
            paper: paper.stiffness_n_per_mm,
            twin: stiff_small,
            residual_pct: pct(stiff_small, paper.stiffness_n_per_mm),
            robot_alone: stiff_small,
            role: "measured",
        },
        Figure {
            name: "tip stiffness at 8 N, outstretched arm (N/mm, paper: lower bound)".into(),
            paper: paper.stiffness_n_per_mm,
            twin: stiff_8n,
            residual_pct: pct(stiff_8n, paper.stiffness_n_per_mm),
            robot_alone: stiff_8n,
            role: "measured",
        },
    ];
    let mut unexplained = Vec::new();
    let share = |robot: f64, paper: f64| (robot / paper).powi(2) * 100.0;
    unexplained.push(format!(
        "repeatability: the robot's own sources give {:.3} mm and {:.3} deg under the repeated sequence ({:.0} % and {:.0} % of the paper's variance); the rest needs {:.2} mm and {:.2} deg of tracker noise per axis",
        robot.sd_mm,
        robot.sd_deg,
        share(robot.sd_mm, paper.repeatability_mm),
        share(robot.sd_deg, paper.repeatability_deg),
        tracker_position_mm,
        tracker_rotation_deg
    ));
    unexplained.push(format!(
        "accuracy: the robot under a perfect view ends at {:.3} +- {:.3} mm; the paper's {:.2} mm needs the operator to misjudge the tip by {:.2} mm per axis",
        robot_mean, robot_sd, paper.accuracy_mean_mm, view_sd_mm
    ));
    if stiff_8n < paper.stiffness_n_per_mm {
        unexplained.push(format!(
            "stiffness: at 8 N the twin is {stiff_8n:.2} N/mm, below the paper's >= {:.2} N/mm",
            paper.stiffness_n_per_mm
        ));
    }
    Ok(FitResult {
        tracker_position_mm,
        tracker_rotation_deg,
        view_sd_mm,
        view_iterates: iterates,
        accuracy_means_by_seed: acc_means,
        figures,
        unexplained,
    })
}
