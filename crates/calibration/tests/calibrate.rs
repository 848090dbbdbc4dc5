//! Calibration of a simulated robot whose DH table carries known errors, measured by a
//! tracker in its own frame with 0.02 mm noise: the fit finds the errors it can see and
//! predicts the tip on other configurations to better than 0.1 mm.

use calibration::{CalibrationOptions, Sample, calibrate, parameter_names};
use kinematics::math::N_JOINTS;
use kinematics::rng::SplitMix64;
use kinematics::{ModelParams, RobotModel, fk_tip};
use nalgebra::{Rotation3, Vector3};

/// Random in-limit configurations (kept away from the limits by 10 %).
fn configs(n: usize, seed: u64) -> Vec<kinematics::JointVector> {
    let m = RobotModel::paper();
    let mut rng = SplitMix64::new(seed);
    (0..n)
        .map(|_| {
            let q = m.random_config(&mut rng);
            let (lo, hi) = (m.lower_limits(), m.upper_limits());
            q.zip_zip_map(&lo, &hi, |v, l, h| l + 0.1 * (h - l) + 0.8 * (v - l))
        })
        .collect()
}

/// The truth: the paper's model with `err` added (same layout as the fit's parameters
/// after the six of the tracker), seen by a tracker at `(r, t)`.
fn measure(
    truth: &ModelParams,
    r: &Rotation3<f64>,
    t: &Vector3<f64>,
    qs: &[kinematics::JointVector],
    noise_m: f64,
    seed: u64,
) -> Vec<Sample> {
    let m = RobotModel::new(*truth).expect("true model");
    let mut rng = SplitMix64::new(seed);
    qs.iter()
        .map(|q| {
            let tip = fk_tip(&m, q).translation.vector;
            let n = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * noise_m;
            Sample {
                q: *q,
                tip_m: r * tip + t + n,
                effort: None,
            }
        })
        .collect()
}

fn with_errors(err: &[f64]) -> ModelParams {
    let mut p = ModelParams::PAPER;
    for j in 0..N_JOINTS {
        p.joints[j].dh.a += err[4 * j];
        p.joints[j].dh.alpha += err[4 * j + 1];
        p.joints[j].dh.d += err[4 * j + 2];
        p.joints[j].dh.theta += err[4 * j + 3];
    }
    let o = 4 * N_JOINTS;
    p.tool.a += err[o];
    p.tool.alpha += err[o + 1];
    p.tool.d += err[o + 2];
    p.tool.theta += err[o + 3];
    p
}

/// Errors of 0.5 mm and 0.3 deg (uniform, seeded) on the rows named by `on`.
fn errors(on: impl Fn(usize) -> bool, seed: u64) -> Vec<f64> {
    let mut rng = SplitMix64::new(seed);
    (0..4 * N_JOINTS + 4)
        .map(|k| {
            let u = 2.0 * rng.next_f64() - 1.0;
            if !on(k) {
                0.0
            } else if k % 4 == 1 || k % 4 == 3 {
                u * 0.3f64.to_radians()
            } else {
                u * 0.5e-3
            }
        })
        .collect()
}

fn tracker() -> (Rotation3<f64>, Vector3<f64>) {
    (
        Rotation3::from_euler_angles(0.3, -0.2, 1.1),
        Vector3::new(0.8, -0.4, 1.5),
    )
}

#[test]
fn the_fit_predicts_the_tip_to_a_tenth_of_a_millimetre() {
    let err = errors(|_| true, 11);
    let truth = with_errors(&err);
    let (r, t) = tracker();
    let fit = measure(&truth, &r, &t, &configs(80, 1), 20e-6, 2);
    let c =
        calibrate(&ModelParams::PAPER, &fit, &CalibrationOptions::default()).expect("calibrates");
    assert!(
        c.rms_before_mm > 0.5,
        "the errors show: {} mm",
        c.rms_before_mm
    );
    assert!(c.rms_after_mm < 0.04, "rms after {} mm", c.rms_after_mm);
    // Other configurations, without noise: the corrected model and tracker predict them.
    let check = measure(&truth, &r, &t, &configs(40, 3), 0.0, 4);
    let m = RobotModel::new(c.params).expect("corrected model");
    let worst = check
        .iter()
        .map(|s| {
            let p =
                c.tracker_rotation * fk_tip(&m, &s.q).translation.vector + c.tracker_translation;
            (p - s.tip_m).norm()
        })
        .fold(0.0, f64::max);
    eprintln!(
        "RMS {:.3} -> {:.4} mm on the fit; worst prediction on 40 others {:.4} mm",
        c.rms_before_mm,
        c.rms_after_mm,
        worst * 1e3
    );
    assert!(worst < 0.1e-3, "worst prediction error {} mm", worst * 1e3);
    assert!(
        c.parameters.iter().any(|p| !p.identified),
        "some parameters cannot be told apart"
    );
}

#[test]
fn identifiable_errors_are_recovered_to_a_tenth_of_a_millimetre_and_five_hundredths_of_a_degree() {
    // Which parameters tip positions identify (at the nominal model).
    let (r, t) = tracker();
    let qs = configs(80, 5);
    let probe = calibrate(
        &ModelParams::PAPER,
        &measure(&ModelParams::PAPER, &r, &t, &qs, 0.0, 6),
        &CalibrationOptions::default(),
    )
    .expect("probe");
    let names = parameter_names();
    let identified: Vec<bool> = probe.parameters.iter().map(|p| p.identified).collect();
    // Errors on those DH and tool parameters only (the tracker's six are not errors).
    let err = errors(|k| identified[6 + k], 7);
    let truth = with_errors(&err);
    let c = calibrate(
        &ModelParams::PAPER,
        &measure(&truth, &r, &t, &qs, 20e-6, 8),
        &CalibrationOptions::default(),
    )
    .expect("calibrates");
    let mut checked = 0;
    let (mut worst_mm, mut worst_deg) = (0.0f64, 0.0f64);
    for (k, p) in c.parameters.iter().enumerate().skip(6) {
        if !p.identified {
            assert_eq!(p.correction, 0.0, "{} is held", names[k]);
            continue;
        }
        let e = (p.correction - err[k - 6]).abs();
        let angle = (k - 6) % 4 == 1 || (k - 6) % 4 == 3;
        if angle {
            assert!(
                e.to_degrees() <= 0.05,
                "{}: off by {} deg",
                names[k],
                e.to_degrees()
            );
            worst_deg = worst_deg.max(e.to_degrees());
        } else {
            assert!(e <= 0.1e-3, "{}: off by {} mm", names[k], e * 1e3);
            worst_mm = worst_mm.max(e * 1e3);
        }
        checked += 1;
    }
    eprintln!(
        "{checked} DH and tool parameters identified; worst {worst_mm:.4} mm, {worst_deg:.4} deg"
    );
    // Of the 32 DH and tool parameters, tip positions cannot tell apart those of the
    // prismatic base joint from the tracker frame, nor parallel offsets from each other.
    assert!(checked >= 15, "{checked} parameters identified");
}

#[test]
fn bad_input_is_refused() {
    let (r, t) = tracker();
    let few = measure(&ModelParams::PAPER, &r, &t, &configs(3, 9), 0.0, 10);
    assert!(calibrate(&ModelParams::PAPER, &few, &CalibrationOptions::default()).is_err());
    let mut bad = measure(&ModelParams::PAPER, &r, &t, &configs(40, 11), 0.0, 12);
    bad[5].tip_m.x = f64::NAN;
    let e = calibrate(&ModelParams::PAPER, &bad, &CalibrationOptions::default()).expect_err("NaN");
    assert!(e.to_string().contains("sample 5"), "{e}");
}
