//! The experiments' machinery (small sizes): error sources switch the spread on and off,
//! compliance scales it, the operator closes the loop, reports are written.

use experiments::bench::{ErrorSources, MoveTiming, TrackerNoise};
use experiments::repeatability::{Order, RepeatabilityConfig, run};
use experiments::{accuracy, loads};
use twin::TwinParams;

fn quick(sources: ErrorSources) -> RepeatabilityConfig {
    RepeatabilityConfig {
        order: Order::Sequence,
        points: 4,
        reps: 3,
        sources,
        timing: MoveTiming {
            move_s: 0.15,
            settle_s: 0.25,
        },
        seed: 7,
    }
}

#[test]
fn no_error_sources_give_zero_repeatability_error() {
    let r = run(&TwinParams::default(), &quick(ErrorSources::NONE)).expect("run");
    assert!(
        r.sd_mm < 1e-9 && r.sd_deg < 1e-9,
        "{} mm {} deg",
        r.sd_mm,
        r.sd_deg
    );
    assert!(
        r.mean_offset_mm < 1e-9,
        "rigid and exact: {}",
        r.mean_offset_mm
    );
}

#[test]
fn more_compliance_gives_more_error() {
    let with = |c: f64| {
        let s = ErrorSources {
            compliance: c,
            friction: true,
            quantisation: false,
            tracker: TrackerNoise::NONE,
            ..ErrorSources::NONE
        };
        // A shuffled order: the friction hysteresis shows when the approach changes.
        let cfg = RepeatabilityConfig {
            order: Order::Shuffled,
            ..quick(s)
        };
        run(&TwinParams::default(), &cfg).expect("run").sd_mm
    };
    let stiff = with(1.0);
    let soft = with(4.0);
    assert!(
        stiff > 0.0,
        "friction hysteresis through the compliance: {stiff}"
    );
    assert!(soft > 1.5 * stiff, "{soft} vs {stiff}");
}

#[test]
fn tracker_noise_alone_shows_as_its_sd() {
    let s = ErrorSources {
        tracker: TrackerNoise {
            position_sd: 1e-3,
            rotation_sd: 0.0,
        },
        ..ErrorSources::NONE
    };
    let cfg = RepeatabilityConfig {
        points: 16,
        reps: 5,
        ..quick(s)
    };
    let r = run(&TwinParams::default(), &cfg).expect("run");
    // 3-D spread of 1 mm per axis: sqrt(3) mm.
    assert!((r.sd_mm - 3f64.sqrt()).abs() < 0.35, "{}", r.sd_mm);
}

#[test]
fn the_operator_closes_the_loop_on_what_it_sees() {
    let cfg = accuracy::AccuracyConfig {
        side: 2,
        view_sd: 0.0,
        timing: MoveTiming {
            move_s: 0.15,
            settle_s: 0.25,
        },
        sources: ErrorSources {
            compliance: 4.0,
            friction: true,
            quantisation: true,
            tracker: TrackerNoise::NONE,
            ..ErrorSources::NONE
        },
        ..accuracy::AccuracyConfig::default()
    };
    let r = accuracy::run(&TwinParams::default(), &cfg).expect("run");
    assert_eq!(r.targets.len(), 4);
    assert!(
        r.open_loop_mean_mm > 0.3,
        "gravity sag before correcting: {}",
        r.open_loop_mean_mm
    );
    assert!(
        r.mean_mm < cfg.tolerance * 1e3,
        "corrected: {} mm",
        r.mean_mm
    );
}

#[test]
fn accuracy_is_exact_without_error_sources_and_compliance_adds_error() {
    let with = |sources: ErrorSources| {
        let cfg = accuracy::AccuracyConfig {
            side: 2,
            timing: MoveTiming {
                move_s: 0.15,
                settle_s: 0.25,
            },
            sources,
            view_sd: 0.0,
            ..accuracy::AccuracyConfig::default()
        };
        accuracy::run(&TwinParams::default(), &cfg).expect("run")
    };
    let none = with(ErrorSources::NONE);
    assert_eq!(none.targets.len(), 4);
    // Rigid, frictionless, exact encoders, an exact tracker: the first move lands, to the
    // f32 resolution of the physics (0.1 um, four orders below the sag of the sources).
    assert!(
        none.open_loop_mean_mm < 1e-4 && none.mean_mm < 1e-4,
        "{} / {} mm",
        none.open_loop_mean_mm,
        none.mean_mm
    );
    let compliant = |c: f64| ErrorSources {
        compliance: c,
        ..ErrorSources::NONE
    };
    let stiff = with(compliant(1.0)).open_loop_mean_mm;
    let soft = with(compliant(4.0)).open_loop_mean_mm;
    assert!(stiff > 1e-3, "the sag through the compliance: {stiff} mm");
    assert!(soft > 2.0 * stiff, "{soft} vs {stiff} mm");
}

#[test]
fn loads_follow_the_force_and_reports_are_written() {
    let p = TwinParams::default();
    let a = loads::run(&p, 4.0, 200, 3).expect("loads");
    let b = loads::run(&p, 8.0, 200, 3).expect("loads");
    assert!((b.min_margin * 2.0 - a.min_margin).abs() < 1e-9 * a.min_margin);
    assert!(b.rows.iter().all(|r| r.max_load > 0.0));
    let dir = std::env::temp_dir().join(format!("twin-exp-{}", std::process::id()));
    let json = experiments::run(
        "loads",
        &dir,
        &experiments::Options {
            size: Some(100),
            ..Default::default()
        },
    )
    .expect("report");
    assert!(json["min_margin"].as_f64().is_some());
    for f in ["report.md", "result.json", "margin_q4_q5.png"] {
        assert!(dir.join("loads").join(f).is_file(), "{f}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(experiments::run("nope", &dir, &Default::default()).is_err());
}
