//! The breathing model, the estimator and the gate against the trace's truth.

use breathing::MotionField;
use breathing::estimator::{Estimator, EstimatorOptions};
use breathing::gate::{Gate, GateOptions, GateState};
use breathing::trace::{LujanOptions, LujanTrace, RecordedTrace, Trace};
use kinematics::rng::SplitMix64;
use nalgebra::Vector3;

#[test]
fn a_regular_lujan_breath_has_its_period_amplitude_and_rest() {
    let t = LujanTrace::new(LujanOptions::regular(4.0, 3), 40.0, 1).expect("trace");
    assert_eq!(t.cycles().len(), 10);
    // End-expiration at each cycle's start, full inspiration half a period later.
    for k in 0..10 {
        let t0 = 4.0 * k as f64;
        assert!(t.value(t0).abs() < 1e-12);
        assert!((t.value(t0 + 2.0) - 1.0).abs() < 1e-12);
    }
    // cos^6 < 0.2 over 1 - 2 acos(0.2^(1/6)) / pi = 55.5 % of the cycle.
    let n = 40_000;
    let resting = (0..n).filter(|i| t.value(*i as f64 * 1e-3) < 0.2).count() as f64 / n as f64;
    let want = 1.0 - 2.0 * 0.2f64.powf(1.0 / 6.0).acos() / std::f64::consts::PI;
    assert!((resting - want).abs() < 0.002, "{resting} vs {want}");
}

#[test]
fn the_variations_follow_their_parameters_and_are_seeded() {
    let o = LujanOptions::default();
    let t = LujanTrace::new(o, 3600.0, 7).expect("trace");
    let c = t.cycles();
    assert!(c.len() > 800, "{} cycles", c.len());
    let regular: Vec<_> = c.iter().filter(|c| !c.deep).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let sd = |v: &[f64]| {
        let m = mean(v);
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
    };
    let periods: Vec<f64> = c.iter().map(|c| c.period).collect();
    let amps: Vec<f64> = regular.iter().map(|c| c.amplitude).collect();
    assert!((mean(&periods) - 4.0).abs() < 0.05, "{}", mean(&periods));
    assert!((sd(&periods) / 4.0 - 0.1).abs() < 0.015, "{}", sd(&periods));
    assert!((mean(&amps) - 1.0).abs() < 0.02 && (sd(&amps) - 0.1).abs() < 0.015);
    let deep = c.iter().filter(|c| c.deep).count() as f64 / c.len() as f64;
    let coughs = c.iter().filter(|c| c.cough.is_some()).count() as f64 / c.len() as f64;
    assert!(
        (deep - 0.05).abs() < 0.02 && (coughs - 0.02).abs() < 0.015,
        "{deep} {coughs}"
    );
    // The baseline drifts by 0.05 per minute: 3 in an hour, plus the steps.
    assert!(
        (t.baseline(3599.0) - 3.0).abs() < 1.5,
        "{}",
        t.baseline(3599.0)
    );
    let again = LujanTrace::new(o, 3600.0, 7).expect("trace");
    assert_eq!(again.cycles(), c);
    let other = LujanTrace::new(o, 3600.0, 8).expect("trace");
    assert_ne!(other.cycles()[0], c[0]);
    assert!(LujanTrace::new(LujanOptions { n: 0, ..o }, 10.0, 1).is_err());
    assert!(LujanTrace::new(o, f64::NAN, 1).is_err());
}

#[test]
fn a_recorded_trace_replays_from_csv_and_bad_files_are_refused() {
    let lujan = LujanTrace::new(LujanOptions::default(), 60.0, 3).expect("trace");
    let dir = std::env::temp_dir().join(format!("breathing-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("trace.csv");
    let mut csv = String::from("t_s,value\n");
    for i in 0..=60 * 25 {
        let t = i as f64 / 25.0;
        csv.push_str(&format!("{t},{}\n", lujan.value(t)));
    }
    std::fs::write(&path, csv).expect("csv");
    let r = RecordedTrace::from_csv(&path).expect("replay");
    assert!((r.duration() - 60.0).abs() < 1e-9);
    // Linear interpolation at 25 Hz of a breath of 4 s (and a cough's 0.4 s spike):
    // within 3 % of the amplitude.
    let worst = (0..6000)
        .map(|i| i as f64 * 0.01)
        .map(|t| (r.value(t) - lujan.value(t)).abs())
        .fold(0.0, f64::max);
    assert!(worst < 0.03, "{worst}");
    std::fs::write(&path, "t_s,value\n0,0\n0.1,1\n0.1,2\n").expect("csv");
    let e = RecordedTrace::from_csv(&path)
        .expect_err("refused")
        .to_string();
    assert!(e.contains("does not follow"), "{e}");
    std::fs::write(&path, "0,0\n0.1,x\n").expect("csv");
    let e = RecordedTrace::from_csv(&path)
        .expect_err("refused")
        .to_string();
    assert!(e.contains("line 2"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_field_moves_the_lower_lobes_most_and_cranio_caudally() {
    let f = MotionField::default();
    assert!(f.check().is_ok());
    let dome = f.displacement(&Vector3::new(-80.0, 0.0, f.dome_z), 1.0);
    let apex = f.displacement(&Vector3::new(-80.0, 0.0, f.apex_z), 1.0);
    assert!((dome.z + 15.0).abs() < 1e-9 && (apex.z + 2.0).abs() < 1e-9);
    assert!(dome.y.abs() < dome.z.abs() && dome.x.abs() < dome.y.abs());
    // Outward on both sides, inferior on inspiration, linear in the amplitude.
    let left = f.displacement(&Vector3::new(80.0, 0.0, 600.0), 0.5);
    let right = f.displacement(&Vector3::new(-80.0, 0.0, 600.0), 0.5);
    assert!(left.x > 0.0 && right.x < 0.0 && left.z < 0.0);
    let full = f.displacement(&Vector3::new(80.0, 0.0, 600.0), 1.0);
    assert!((full - left * 2.0).norm() < 1e-12);
    assert!((f.skin_displacement(1.0).y + 4.0).abs() < 1e-12);
    let bad = MotionField { apex_z: 500.0, ..f };
    assert!(bad.check().expect_err("refused").contains("apex"));
}

/// The trace sampled at `hz` with Gaussian noise `noise` through the estimator and the
/// gate: per sample (t, truth in the band, gate state, the estimator's band level).
fn gate_run(trace: &LujanTrace, hz: f64, noise: f64) -> Vec<(f64, bool, GateState, f64)> {
    let mut est = Estimator::new(EstimatorOptions::default()).expect("estimator");
    let gate = Gate::new(GateOptions::default());
    let mut rng = SplitMix64::new(5);
    let n = (trace.duration() * hz) as usize;
    (0..n)
        .map(|i| {
            let t = i as f64 / hz;
            let e = est.update(t, trace.value(t) + noise * rng.normal());
            let c = trace.cycle_at(t);
            let truth =
                trace.value(t) - trace.baseline(t) < 0.2 * c.amplitude && !trace.in_cough(t);
            let level = e.trough_level + EstimatorOptions::default().band * e.amplitude;
            (t, truth, gate.state(&e), level)
        })
        .collect()
}

#[test]
fn the_estimator_finds_period_amplitude_and_end_expiration() {
    let trace = LujanTrace::new(LujanOptions::regular(4.0, 3), 60.0, 1).expect("trace");
    let mut est = Estimator::new(EstimatorOptions::default()).expect("estimator");
    let mut last = Default::default();
    for i in 0..6000 {
        let t = i as f64 * 0.01;
        last = est.update(t, 8.0 * trace.value(t));
    }
    assert!((last.period_s - 4.0).abs() < 0.02, "{}", last.period_s);
    assert!((last.amplitude - 8.0).abs() < 0.05, "{}", last.amplitude);
    assert!(last.cycles >= 14, "{}", last.cycles);
    assert!(
        Estimator::new(EstimatorOptions {
            band: 0.0,
            ..Default::default()
        })
        .is_err()
    );
}

#[test]
fn the_gate_opens_within_50_ms_of_end_expiration_and_closes_for_coughs() {
    let o = LujanOptions {
        cough_probability: 0.1,
        ..LujanOptions::default()
    };
    let trace = LujanTrace::new(o, 600.0, 11).expect("trace");
    let run = gate_run(&trace, 100.0, 0.005);
    // Detection latency: from the moment the noise-free signal fell below the level the
    // estimator opens at, to the opening (the smoothing's lag and the sampling).
    let mut detection = Vec::new();
    // Against the truth: from each true entry into the band (this breath's own amplitude
    // and baseline, which the estimator can only know from the breaths before) to the
    // opening.
    let mut truth_lat = Vec::new();
    for (k, w) in run.windows(2).enumerate() {
        let (t, _, g, level) = w[1];
        if t < 20.0 {
            continue;
        }
        if g == GateState::Open && w[0].2 != GateState::Open {
            let mut tc = t;
            while tc > t - 1.0 && trace.value(tc - 1e-3) < level {
                tc -= 1e-3;
            }
            detection.push(t - tc);
        }
        if w[1].1
            && !w[0].1
            && let Some(open) = run[k + 1..]
                .iter()
                .take_while(|s| s.1)
                .find(|s| s.2 == GateState::Open)
        {
            truth_lat.push(open.0 - t);
        }
    }
    let p = |v: &mut Vec<f64>, q: usize| {
        v.sort_by(f64::total_cmp);
        v[v.len() * q / 100]
    };
    assert!(detection.len() > 100, "{} openings", detection.len());
    let d95 = p(&mut detection, 95);
    assert!(d95 <= 0.05, "p95 detection latency {d95} s");
    let (t50, t95) = (p(&mut truth_lat, 50), p(&mut truth_lat, 95));
    eprintln!(
        "detection latency p95 {:.0} ms; against the true band: median {:.0} ms, p95 {:.0} ms",
        d95 * 1e3,
        t50 * 1e3,
        t95 * 1e3
    );
    assert!(t50 <= 0.05 && t95 <= 0.1, "{t50} / {t95} s");
    // Never open while a cough lifts the signal out of the band (for longer than the
    // detection lag), and open for most of the true band.
    let lifted = |t: f64| trace.value(t) - trace.baseline(t) > 0.25;
    let mut coughing = 0;
    for &(t, _, g, _) in &run {
        if trace.in_cough(t) && lifted(t) && lifted(t - 0.05) {
            coughing += 1;
            assert_ne!(g, GateState::Open, "open in a cough at {t} s");
        }
    }
    assert!(coughing > 100, "{coughing} samples in coughs");
    let truth = run.iter().filter(|s| s.1 && s.0 > 20.0).count() as f64;
    let open_in = run
        .iter()
        .filter(|s| s.1 && s.0 > 20.0 && s.2 == GateState::Open)
        .count() as f64;
    eprintln!(
        "open over {:.0} % of the true end-expiration time",
        open_in / truth * 100.0
    );
    assert!(open_in / truth > 0.7, "{}", open_in / truth);
    let open_out = run
        .iter()
        .filter(|s| !s.1 && s.0 > 20.0 && s.2 == GateState::Open)
        .count() as f64;
    assert!(open_out / truth < 0.1, "{}", open_out / truth);
}
