//! The reports of the experiments the twin's error sources drive: repeatability and
//! accuracy (each with its error budget) and the fit.

use crate::budget::{self, Budget, Knob};
use crate::plot::{Series, chart};
use crate::{ExperimentError, Options, accuracy, bench, fit, png, repeatability};
use std::fmt::Write as _;
use std::path::Path;
use twin::TwinParams;

fn sources(opts: &Options) -> bench::ErrorSources {
    bench::ErrorSources {
        compliance: opts.compliance.unwrap_or(1.0),
        ..bench::ErrorSources::ALL
    }
}

/// Points of a chart and their colour.
type Dots<'a> = (&'a [(f64, f64)], [u8; 3]);

/// Writes a chart of point series (no lines) to `dir/file`.
fn scatter(
    dir: &Path,
    file: &str,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[Dots<'_>],
) -> Result<(), ExperimentError> {
    let path = dir.join(file);
    let series: Vec<Series<'_>> = series
        .iter()
        .map(|&(points, colour)| Series {
            points,
            colour,
            line: false,
        })
        .collect();
    png(path.clone(), chart(&path, title, xlabel, ylabel, &series))
}

/// Writes the budget's plot (what each source adds to the first figure, bars as points)
/// and returns its markdown section.
fn budget_section(
    b: &Budget,
    dir: &Path,
    name: &str,
    what: &str,
) -> Result<String, ExperimentError> {
    let pts: Vec<(f64, f64)> = b
        .rows
        .iter()
        .enumerate()
        .filter(|(_, r)| !r.what_if)
        .map(|(i, r)| (i as f64 + 1.0, r.contribution[0]))
        .collect();
    scatter(
        dir,
        name,
        &format!("error budget: what each source adds to {}", b.figures[0]),
        "source (row of the table)",
        what,
        &[(&pts, [200, 40, 40])],
    )?;
    let mut md = String::from("## Error budget\n\n");
    md += "Each row runs the experiment again with that source off (the same seed): `without` is the figure then, `adds` the root of the variance it removes, `share` that variance over the total. Independent sources add in variance; the what-if rows change a property of the robot.\n\n";
    md += &b.markdown();
    let _ = writeln!(
        md,
        "\nPlot: `{name}` (x: row of the table, y: what the source adds to {}, {what}).",
        b.figures[0]
    );
    Ok(md)
}

pub(crate) fn run_repeatability(
    params: &TwinParams,
    dir: &Path,
    opts: &Options,
) -> Result<(serde_json::Value, String), ExperimentError> {
    let d = repeatability::RepeatabilityConfig::default();
    let cfg = repeatability::RepeatabilityConfig {
        points: opts.size.unwrap_or(d.points),
        reps: opts.reps.unwrap_or(d.reps),
        seed: opts.seed.unwrap_or(d.seed),
        sources: sources(opts),
        ..d
    };
    let r = repeatability::run(params, &cfg)?;
    let shuffled_cfg = repeatability::RepeatabilityConfig {
        order: repeatability::Order::Shuffled,
        ..cfg
    };
    let shuffled = repeatability::run(params, &shuffled_cfg)?;
    let per_pose = |f: fn(&repeatability::PoseSpread) -> f64| -> Vec<(f64, f64)> {
        r.per_pose
            .iter()
            .enumerate()
            .map(|(i, p)| (i as f64, f(p)))
            .collect()
    };
    for (file, unit, pts) in [
        ("sd_position.png", "mm", per_pose(|p| p.sd_mm)),
        ("sd_orientation.png", "deg", per_pose(|p| p.sd_deg)),
    ] {
        scatter(
            dir,
            file,
            "repeatability: sd per pose",
            "pose",
            unit,
            &[(&pts, [200, 40, 40])],
        )?;
    }
    let mut md = String::new();
    let _ = writeln!(md, "# Repeatability (twin)\n");
    let _ = writeln!(
        md,
        "{} poses equally spaced in joint space, the sequence repeated {} times (the paper's protocol); error sources: the twin's mechanics (backlash, cable pretension, Stribeck and capstan friction, tube bending, DH errors), compliance x{}, encoder quantisation, tracker noise ({:.2} mm, {:.2} deg per axis).\n",
        r.points,
        r.reps,
        cfg.sources.compliance,
        cfg.sources.tracker.position_sd * 1e3,
        cfg.sources.tracker.rotation_sd.to_degrees()
    );
    let _ = writeln!(
        md,
        "| quantity | paper | twin | twin, shuffled order |\n|---|---|---|---|"
    );
    let _ = writeln!(
        md,
        "| sd position (mm) | {:.2} | {:.3} | {:.3} |",
        r.paper_sd_mm, r.sd_mm, shuffled.sd_mm
    );
    let _ = writeln!(
        md,
        "| sd orientation (deg) | {:.2} | {:.3} | {:.3} |",
        r.paper_sd_deg, r.sd_deg, shuffled.sd_deg
    );
    let _ = writeln!(
        md,
        "| mean static offset (mm) | - | {:.3} | {:.3} |\n",
        r.mean_offset_mm, shuffled.mean_offset_mm
    );
    let _ = writeln!(
        md,
        "A repeated sequence approaches each pose the same way every time, so backlash, slack and friction hysteresis repeat and stay out of its spread; the shuffled order approaches from anywhere and shows them. The static offset (DH errors, gravity sag) is the same on every visit and enters neither.\n\nPlots: `sd_position.png` (x: pose index, y: sd in mm), `sd_orientation.png` (x: pose index, y: sd in deg).\n"
    );
    let mut json = serde_json::json!({});
    if opts.budget.unwrap_or(true) {
        let mut knobs = Knob::ROBOT.to_vec();
        knobs.extend([
            Knob::TrackerPosition,
            Knob::TrackerRotation,
            Knob::JointSensing,
        ]);
        let b = budget::run(
            &[
                "sd position (mm)",
                "sd orientation (deg)",
                "shuffled: sd position (mm)",
                "shuffled: sd orientation (deg)",
            ],
            &knobs,
            params,
            &cfg.sources,
            |_, p, s| {
                let a = repeatability::run(
                    p,
                    &repeatability::RepeatabilityConfig { sources: *s, ..cfg },
                )?;
                let b = repeatability::run(
                    p,
                    &repeatability::RepeatabilityConfig {
                        sources: *s,
                        ..shuffled_cfg
                    },
                )?;
                Ok(vec![a.sd_mm, a.sd_deg, b.sd_mm, b.sd_deg])
            },
        )?;
        md += &budget_section(&b, dir, "budget.png", "mm")?;
        json["budget"] = serde_json::to_value(&b).unwrap_or_default();
    }
    let mut out = serde_json::to_value(&r).unwrap_or_default();
    out["shuffled"] = serde_json::to_value(&shuffled).unwrap_or_default();
    if let Some(b) = json.get("budget") {
        out["budget"] = b.clone();
    }
    Ok((out, md))
}

pub(crate) fn run_accuracy(
    params: &TwinParams,
    dir: &Path,
    opts: &Options,
) -> Result<(serde_json::Value, String), ExperimentError> {
    let d = accuracy::AccuracyConfig::default();
    let cfg = accuracy::AccuracyConfig {
        side: opts.size.unwrap_or(d.side),
        seed: opts.seed.unwrap_or(d.seed),
        sources: sources(opts),
        ..d
    };
    let r = accuracy::run(params, &cfg)?;
    let fin: Vec<(f64, f64)> = r
        .targets
        .iter()
        .enumerate()
        .map(|(i, t)| (i as f64, t.error_mm))
        .collect();
    let first: Vec<(f64, f64)> = r
        .targets
        .iter()
        .enumerate()
        .map(|(i, t)| (i as f64, t.first_error_mm))
        .collect();
    scatter(
        dir,
        "errors.png",
        "accuracy: error per target",
        "target (red: closed loop, grey: first move)",
        "mm",
        &[(&first, [150, 150, 150]), (&fin, [200, 40, 40])],
    )?;
    let mut md = String::new();
    let _ = writeln!(md, "# Teleoperated accuracy (twin)\n");
    let _ = writeln!(
        md,
        "{0} x {0} bull's-eyes, {1} mm pitch across the needle at the mid-range pose; the scripted operator judges the tip through the endoscope ({2:.2} mm view noise per axis) and corrects until it sees < {3} mm (at most {4} corrections).\n",
        cfg.side,
        cfg.pitch * 1e3,
        cfg.view_sd * 1e3,
        cfg.tolerance * 1e3,
        cfg.max_corrections
    );
    let _ = writeln!(md, "| quantity | paper | twin |\n|---|---|---|");
    let _ = writeln!(
        md,
        "| error mean +- sd (mm) | {:.2} +- {:.2} | {:.3} +- {:.3} |",
        r.paper_mean_mm, r.paper_sd_mm, r.mean_mm, r.sd_mm
    );
    let _ = writeln!(
        md,
        "| first move, no correction (mm) | - | {:.3} |\n",
        r.open_loop_mean_mm
    );
    let _ = writeln!(
        md,
        "Plot: `errors.png` (x: target index, y: error in mm; grey: after the first move, red: after the corrections).\n"
    );
    let mut out = serde_json::to_value(&r).unwrap_or_default();
    if opts.budget.unwrap_or(true) {
        let mut knobs = Knob::ROBOT.to_vec();
        knobs.extend([Knob::View, Knob::JointSensing]);
        // The closed loop's error follows the view's draws, which any change of the
        // robot reshuffles: the budget averages over the fit's seeds.
        let seeds = accuracy::SEEDS;
        let b = budget::run(
            &[
                &format!("error mean over {seeds} seeds (mm)"),
                &format!("first move over {seeds} seeds (mm)"),
            ],
            &knobs,
            params,
            &cfg.sources,
            |k, p, s| {
                let view_sd = if k == Some(Knob::View) {
                    0.0
                } else {
                    cfg.view_sd
                };
                let a = accuracy::over_seeds(
                    p,
                    &accuracy::AccuracyConfig {
                        sources: *s,
                        view_sd,
                        ..cfg
                    },
                    seeds,
                )?;
                Ok(vec![a.mean_mm, a.open_loop_mean_mm])
            },
        )?;
        md += &budget_section(&b, dir, "budget.png", "mm")?;
        out["budget"] = serde_json::to_value(&b).unwrap_or_default();
    }
    Ok((out, md))
}

pub(crate) fn run_fit(
    params: &TwinParams,
    dir: &Path,
    opts: &Options,
) -> Result<(serde_json::Value, String), ExperimentError> {
    let d = fit::FitConfig::default();
    let seed_rep = opts.seed.unwrap_or(d.repeatability.seed);
    let cfg = fit::FitConfig {
        repeatability: repeatability::RepeatabilityConfig {
            points: opts
                .size
                .map(|s| s.min(64))
                .unwrap_or(d.repeatability.points),
            reps: opts.reps.unwrap_or(d.repeatability.reps),
            seed: seed_rep,
            ..d.repeatability
        },
        accuracy: accuracy::AccuracyConfig {
            seed: opts.seed.unwrap_or(d.accuracy.seed),
            ..d.accuracy
        },
        ..d
    };
    let progress = |m: &str| eprintln!("fit: {m}");
    let r = fit::fit(params, &fit::PaperFigures::PAPER, &cfg, &progress)?;
    let pts: Vec<(f64, f64)> = r.view_iterates.clone();
    scatter(
        dir,
        "view_fit.png",
        "accuracy: mean error against the operator's view noise",
        "view noise per axis (mm)",
        "mean error (mm)",
        &[(&pts, [200, 40, 40])],
    )?;
    let mut md = String::from("# The twin fitted to the paper's figures\n\n");
    let _ = writeln!(
        md,
        "The robot's mechanical sources keep their physical values (docs/TWIN.md, \"Error sources\"); the tracker's noise is fitted to the repeatability and the operator's view to the accuracy.\n"
    );
    let _ = writeln!(md, "| fitted | value |\n|---|---|");
    let _ = writeln!(
        md,
        "| tracker position noise per axis (mm) | {:.3} |",
        r.tracker_position_mm
    );
    let _ = writeln!(
        md,
        "| tracker rotation noise per axis (deg) | {:.3} |",
        r.tracker_rotation_deg
    );
    let _ = writeln!(
        md,
        "| operator's view noise per axis (mm) | {:.3} |\n",
        r.view_sd_mm
    );
    let _ = writeln!(
        md,
        "| figure | paper | twin | residual | robot alone | role |\n|---|---|---|---|---|---|"
    );
    for f in &r.figures {
        let _ = writeln!(
            md,
            "| {} | {:.2} | {:.3} | {:+.1} % | {:.3} | {} |",
            f.name, f.paper, f.twin, f.residual_pct, f.robot_alone, f.role
        );
    }
    let _ = writeln!(md, "\nWhat the robot's own sources do not explain:\n");
    for u in &r.unexplained {
        let _ = writeln!(md, "- {u}");
    }
    let _ = writeln!(
        md,
        "\nPlot: `view_fit.png` (x: the operator's view noise per axis in mm, y: the mean accuracy error in mm of the paper's protocol averaged over {} seeds, one point per iterate).",
        cfg.accuracy_seeds
    );
    Ok((serde_json::to_value(&r).unwrap_or_default(), md))
}
