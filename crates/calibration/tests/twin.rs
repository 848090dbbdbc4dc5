//! Calibrating the dynamic twin: the twin is built with DH rows carrying known errors
//! (the robot as assembled), driven to each configuration through its motors, left to
//! settle under gravity, and read like the real robot: the joints from the motor-side
//! encoders through the nominal mixing, the tip by a tracker in its own frame. Unloaded,
//! the fit recovers the errors; under gravity the transmissions' sag (which no kinematic
//! model holds) limits it, unless the samples carry the joints' efforts (the motor
//! currents): then the joints' compliances are fitted too and the errors recovered.

use calibration::{CalibrationOptions, Sample, calibrate, parameter_names};
use kinematics::mixing::joints_from_actuators;
use kinematics::rng::SplitMix64;
use kinematics::{ModelParams, RobotModel};
use nalgebra::{Rotation3, Vector3};
use twin::{Twin, TwinParams};

/// What calibrating the twin gives: RMS before and after (mm), the worst held-out
/// prediction (mm), and the worst recovery of the injected errors (mm, deg).
fn calibrate_twin(gravity: [f64; 3], efforts: bool) -> (f64, f64, f64, f64, f64) {
    let nominal = RobotModel::paper();
    // The errors: rows 3..6 (the cable arm), 0.3 mm and 0.15 deg.
    let mut truth = ModelParams::PAPER;
    for (j, joint) in truth.joints.iter_mut().enumerate().skip(2).take(4) {
        let s = if j % 2 == 0 { 1.0 } else { -1.0 };
        joint.dh.a += s * 0.3e-3;
        joint.dh.alpha += s * 0.15f64.to_radians();
        joint.dh.theta -= s * 0.15f64.to_radians();
    }
    let params = TwinParams {
        model: truth,
        gravity,
        // The DH errors are this test's own; the twin's other sources (backlash, play)
        // are not what a kinematic calibration models.
        ..TwinParams::ideal()
    };
    let mut twin = Twin::new(params).expect("twin");
    let (r, t) = (
        Rotation3::from_euler_angles(-0.2, 0.1, 0.7),
        Vector3::new(0.5, 0.9, -0.2),
    );
    let (lo, hi) = (nominal.lower_limits(), nominal.upper_limits());
    let mut rng = SplitMix64::new(21);
    let mut samples = Vec::new();
    for _ in 0..60 {
        let q = nominal
            .random_config(&mut rng)
            .zip_zip_map(&lo, &hi, |v, l, h| l + 0.15 * (h - l) + 0.7 * (v - l));
        twin.reset(&q);
        twin.run_for(0.4);
        let q_read = joints_from_actuators(&nominal, twin.motors());
        let tip = twin.tip_pose().translation.vector;
        // The joints' efforts as the motor currents give them (the transmission's pull).
        let effort = efforts.then(|| twin.transmission_efforts());
        samples.push(Sample {
            q: q_read,
            tip_m: r * tip + t,
            effort,
        });
    }
    let (fit, check) = samples.split_at(45);
    let c =
        calibrate(&ModelParams::PAPER, fit, &CalibrationOptions::default()).expect("calibrates");
    let worst = check
        .iter()
        .map(|s| (c.predict(s).expect("predicts") - s.tip_m).norm())
        .fold(0.0, f64::max);
    let names = parameter_names();
    let mut worst_mm = 0.0f64;
    let mut worst_deg = 0.0f64;
    for (k, p) in c.parameters.iter().enumerate() {
        let Some(row) = names[k].strip_prefix('j') else {
            continue;
        };
        let j: usize = row[..1].parse().expect("row");
        let field = &row[2..];
        let want = match field {
            "a" => truth.joints[j - 1].dh.a - ModelParams::PAPER.joints[j - 1].dh.a,
            "alpha" => truth.joints[j - 1].dh.alpha - ModelParams::PAPER.joints[j - 1].dh.alpha,
            "theta" => truth.joints[j - 1].dh.theta - ModelParams::PAPER.joints[j - 1].dh.theta,
            _ => 0.0,
        };
        if p.identified && (3..=6).contains(&j) && matches!(field, "a" | "alpha" | "theta") {
            let e = (p.correction - want).abs();
            if field == "a" {
                worst_mm = worst_mm.max(e * 1e3);
            } else {
                worst_deg = worst_deg.max(e.to_degrees());
            }
        }
    }
    if efforts {
        // The compliances found are the twin's transmissions' (one over the stiffness)
        // on the joints gravity loads.
        let k = TwinParams::ideal().transmission;
        for (j, t) in k.iter().enumerate().take(6).skip(2) {
            let want = 1.0 / t.stiffness;
            assert!(
                (c.compliance[j] - want).abs() < 0.02 * want,
                "q{}: compliance {} vs {want}",
                j + 1,
                c.compliance[j]
            );
        }
    }
    eprintln!(
        "twin, gravity {gravity:?}, efforts {efforts}: RMS {:.3} -> {:.3} mm (max {:.3}); held-out worst {:.3} mm; injected rows 3-6 recovered to {:.3} mm, {:.3} deg",
        c.rms_before_mm,
        c.rms_after_mm,
        c.max_after_mm,
        worst * 1e3,
        worst_mm,
        worst_deg
    );
    (
        c.rms_before_mm,
        c.rms_after_mm,
        worst * 1e3,
        worst_mm,
        worst_deg,
    )
}

#[test]
fn the_unloaded_twins_dh_errors_are_recovered() {
    // No gravity: the transmissions carry no load, the twin is the kinematic robot.
    let (before, after, held_out, mm, deg) = calibrate_twin([0.0; 3], false);
    assert!(before > 0.5 && after < 0.01, "{before} -> {after} mm");
    assert!(held_out < 0.1, "held-out {held_out} mm");
    assert!(mm <= 0.1 && deg <= 0.05, "recovered to {mm} mm, {deg} deg");
}

#[test]
fn under_gravity_the_sag_limits_what_a_kinematic_fit_recovers() {
    // The default gravity: the cable joints sag by their compliance; a kinematic model
    // absorbs part of it and leaves the rest as residual (docs/CALIBRATION.md).
    let (before, after, held_out, _, _) = calibrate_twin(TwinParams::default().gravity, false);
    assert!(after < 0.5 * before, "{before} -> {after} mm");
    assert!(held_out < 1.0, "held-out {held_out} mm");
}

#[test]
fn with_the_joint_efforts_the_loaded_twins_dh_errors_are_recovered() {
    // Under gravity, with each sample's joint efforts (the motor currents): the fit
    // identifies the joints' compliances with the DH errors and recovers those as on the
    // unloaded twin's.
    let (before, after, held_out, mm, deg) = calibrate_twin(TwinParams::default().gravity, true);
    assert!(before > 0.5 && after < 0.05, "{before} -> {after} mm");
    assert!(held_out < 0.1, "held-out {held_out} mm");
    assert!(mm <= 0.1 && deg <= 0.05, "recovered to {mm} mm, {deg} deg");
}
