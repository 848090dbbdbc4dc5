//! The twin's error sources in the experiments: the budget attributes them, joint-side
//! sensing removes the play, the fit recovers known noise, and the calibrated twin meets
//! the paper's repeatability and accuracy.

use experiments::bench::{ErrorSources, MoveTiming, Sensing, TrackerNoise};
use experiments::budget::{self, Knob};
use experiments::fit::{FitConfig, PaperFigures, fit};
use experiments::repeatability::{Order, RepeatabilityConfig};
use experiments::{accuracy, repeatability};
use twin::imperfections::Imperfections;
use twin::{Source, TwinParams};

const FAST: MoveTiming = MoveTiming {
    move_s: 0.15,
    settle_s: 0.25,
};

/// The twin with only gearbox backlash (1 deg) as a mechanical source.
fn backlash_only() -> TwinParams {
    let mut e = Imperfections::none();
    e.backlash_arcmin = [60.0; 7];
    TwinParams {
        errors: e,
        ..TwinParams::ideal()
    }
}

fn shuffled(sources: ErrorSources) -> RepeatabilityConfig {
    RepeatabilityConfig {
        order: Order::Shuffled,
        // All 64 poses: the first 8 of the grid move only the stage and the roll.
        points: 64,
        reps: 2,
        sources,
        timing: FAST,
        seed: 11,
    }
}

#[test]
fn backlash_shows_in_a_shuffled_order_not_in_a_repeated_sequence() {
    let s = ErrorSources {
        tracker: TrackerNoise::NONE,
        ..ErrorSources::ALL
    };
    let p = backlash_only();
    let shuffled_sd = repeatability::run(&p, &shuffled(s)).expect("run").sd_mm;
    let sequence_sd = repeatability::run(
        &p,
        &RepeatabilityConfig {
            order: Order::Sequence,
            ..shuffled(s)
        },
    )
    .expect("run")
    .sd_mm;
    // One degree at the gearboxes is about a millimetre at the tip when the approach
    // reverses; a repeated sequence approaches every pose the same way.
    assert!(shuffled_sd > 0.3, "shuffled: {shuffled_sd} mm");
    assert!(
        sequence_sd < 0.1 * shuffled_sd,
        "sequence: {sequence_sd} mm"
    );
    // Encoders at the joints see the play and drive most of it out (three correction
    // passes; a coupled joint's correction can reverse another motor, whose play it must
    // take up again).
    let joint = repeatability::run(
        &p,
        &shuffled(ErrorSources {
            sensing: Sensing::Joint,
            ..s
        }),
    )
    .expect("run")
    .sd_mm;
    assert!(
        joint < 0.25 * shuffled_sd,
        "joint-side: {joint} vs {shuffled_sd} mm"
    );
}

#[test]
fn the_budget_attributes_the_spread_to_its_source() {
    let s = ErrorSources {
        tracker: TrackerNoise {
            position_sd: 0.3e-3,
            rotation_sd: 0.0,
        },
        ..ErrorSources::ALL
    };
    let p = backlash_only();
    let cfg = shuffled(s);
    let knobs = [
        Knob::Mechanical(Source::Backlash),
        Knob::Mechanical(Source::TubeBending),
        Knob::TrackerPosition,
        Knob::JointSensing,
    ];
    let b = budget::run(&["sd (mm)"], &knobs, &p, &s, |_, p, s| {
        let r = repeatability::run(p, &RepeatabilityConfig { sources: *s, ..cfg })?;
        Ok(vec![r.sd_mm])
    })
    .expect("budget");
    let row = |name: &str| b.rows.iter().find(|r| r.source == name).expect(name);
    let backlash = row("gearbox backlash");
    let tracker = row("tracker position noise");
    let tube = row("tube bending");
    // Backlash carries most of the variance, the tracker's 0.3 mm per axis the rest
    // (sqrt(3) x 0.3 = 0.52 mm); the tube is off in this twin and adds nothing.
    assert!(backlash.share[0] > 0.5, "{:?}", backlash);
    assert!(
        tracker.contribution[0] > 0.25 && tracker.contribution[0] < 0.8,
        "{tracker:?}"
    );
    assert!(tube.contribution[0] < 1e-6, "{tube:?}");
    let total: f64 = [backlash, tracker].iter().map(|r| r.share[0]).sum();
    assert!(
        (total - 1.0).abs() < 0.25,
        "independent sources add in variance: {total}"
    );
    let what_if = row("what if: encoders at the joints");
    assert!(what_if.what_if && what_if.contribution[0] == 0.0);
    assert!(what_if.without[0] < b.all[0]);
    assert!(b.markdown().contains("| gearbox backlash |"));
}

#[test]
fn the_fit_recovers_known_tracker_and_view_noise() {
    let p = TwinParams::default();
    let small = FitConfig {
        repeatability: RepeatabilityConfig {
            points: 16,
            reps: 4,
            timing: FAST,
            ..RepeatabilityConfig::default()
        },
        accuracy: accuracy::AccuracyConfig {
            side: 3,
            timing: FAST,
            ..accuracy::AccuracyConfig::default()
        },
        iterations: 8,
        accuracy_seeds: 3,
    };
    // "Paper" figures made by the twin itself with known noise.
    let known = TrackerNoise {
        position_sd: 0.6e-3,
        rotation_sd: 0.9f64.to_radians(),
    };
    let rep = repeatability::run(
        &p,
        &RepeatabilityConfig {
            sources: ErrorSources {
                tracker: known,
                ..ErrorSources::ALL
            },
            ..small.repeatability
        },
    )
    .expect("run");
    let view_mm = 0.4;
    let mean = accuracy::over_seeds(
        &p,
        &accuracy::AccuracyConfig {
            view_sd: view_mm * 1e-3,
            ..small.accuracy
        },
        small.accuracy_seeds,
    )
    .expect("run")
    .mean_mm;
    let paper = PaperFigures {
        repeatability_mm: rep.sd_mm,
        repeatability_deg: rep.sd_deg,
        accuracy_mean_mm: mean,
        ..PaperFigures::PAPER
    };
    let r = fit(&p, &paper, &small, &|_| {}).expect("fit");
    assert!(
        (r.tracker_position_mm - 0.6).abs() < 0.15,
        "position {}",
        r.tracker_position_mm
    );
    assert!(
        (r.tracker_rotation_deg - 0.9).abs() < 0.2,
        "rotation {}",
        r.tracker_rotation_deg
    );
    assert!(
        (r.view_sd_mm - view_mm).abs() < 0.12,
        "view {}",
        r.view_sd_mm
    );
    let acc = &r.figures[2];
    assert!(acc.residual_pct.abs() < 3.0, "{acc:?}");
    assert!(r.figures.iter().any(|f| f.role == "measured"));
    assert!(r.unexplained.len() >= 2, "{:?}", r.unexplained);
}

#[test]
fn the_calibrated_twin_meets_the_papers_repeatability_and_accuracy() {
    let p = TwinParams::default();
    // The paper's protocols (64 poses x 5 in a repeated sequence; 16 targets, averaged
    // over the fit's 8 seeds).
    let rep = repeatability::run(&p, &RepeatabilityConfig::default()).expect("run");
    let within = |x: f64, paper: f64| (x - paper).abs() <= 0.2 * paper;
    assert!(
        within(rep.sd_mm, repeatability::PAPER_SD_MM),
        "{} mm",
        rep.sd_mm
    );
    assert!(
        within(rep.sd_deg, repeatability::PAPER_SD_DEG),
        "{} deg",
        rep.sd_deg
    );
    let a = accuracy::over_seeds(&p, &accuracy::AccuracyConfig::default(), accuracy::SEEDS)
        .expect("run");
    assert!(
        within(a.mean_mm, accuracy::PAPER_MEAN_MM),
        "{} mm ({:?})",
        a.mean_mm,
        a.means_mm
    );
}
