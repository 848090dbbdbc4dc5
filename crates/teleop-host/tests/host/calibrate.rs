//! `ctbot calibrate` on a tracker CSV of a robot whose DH rows carry known errors: the
//! corrected `[robot]` it writes is a valid configuration whose model predicts the tip
//! to 0.1 mm; bad files are refused, naming the line.

use kinematics::rng::SplitMix64;
use kinematics::{ModelParams, RobotModel, fk_tip};
use nalgebra::{Rotation3, Vector3};
use std::process::Command;

#[test]
fn ctbot_calibrate_writes_a_robot_section_that_predicts_the_tip() {
    let dir = std::env::temp_dir().join(format!("ctbot-calibrate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    // The truth: 0.4 mm and 0.2 deg off on rows 3..6, seen by a tracker 1 m away.
    let mut truth = ModelParams::PAPER;
    for (j, joint) in truth.joints.iter_mut().enumerate().skip(2).take(4) {
        joint.dh.a += 0.4e-3 * (j as f64 - 3.0);
        joint.dh.alpha += 0.2f64.to_radians();
        joint.dh.theta -= 0.1f64.to_radians() * j as f64;
    }
    let m = RobotModel::new(truth).expect("truth");
    let (r, t) = (
        Rotation3::from_euler_angles(0.1, 0.2, -0.4),
        Vector3::new(1.0, 0.2, -0.3),
    );
    let mut rng = SplitMix64::new(3);
    let (lo, hi) = (m.lower_limits(), m.upper_limits());
    let mut csv = String::from("q1,q2,q3,q4,q5,q6,q7,x,y,z\n");
    let mut check = Vec::new();
    for n in 0..100 {
        let q = m
            .random_config(&mut rng)
            .zip_zip_map(&lo, &hi, |v, l, h| l + 0.1 * (h - l) + 0.8 * (v - l));
        let p = r * fk_tip(&m, &q).translation.vector + t;
        if n < 70 {
            let row: Vec<String> = q
                .iter()
                .chain(p.iter())
                .map(|v| format!("{v:.9}"))
                .collect();
            csv.push_str(&row.join(","));
            csv.push('\n');
        } else {
            check.push((q, p));
        }
    }
    let samples = dir.join("tracker.csv");
    std::fs::write(&samples, csv).expect("csv");
    let out = dir.join("robot.toml");
    let json = dir.join("fit.json");
    let o = Command::new(env!("CARGO_BIN_EXE_ctbot"))
        .args(["calibrate", "--samples"])
        .arg(&samples)
        .arg("-o")
        .arg(&out)
        .arg("--json")
        .arg(&json)
        .output()
        .expect("ctbot calibrate");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("parameters identified") && err.contains("held at the configured values"),
        "{err}"
    );
    // The section is a configuration the host accepts, with the corrected model.
    let check_cfg = Command::new(env!("CARGO_BIN_EXE_ctbot"))
        .arg("-c")
        .arg(&out)
        .args(["config", "--check"])
        .output()
        .expect("ctbot config --check");
    assert!(
        check_cfg.status.success(),
        "{}",
        String::from_utf8_lossy(&check_cfg.stderr)
    );
    #[derive(serde::Deserialize)]
    struct Robot {
        robot: ModelParams,
    }
    let text = std::fs::read_to_string(&out).expect("robot.toml");
    let fitted: Robot = toml::from_str(&text).expect("TOML");
    let fm = RobotModel::new(fitted.robot).expect("fitted model");
    let fit: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("JSON");
    assert!(fit["rms_after_mm"].as_f64().expect("rms") < 0.01, "{fit}");
    let rv: Vec<f64> = serde_json::from_value(fit["tracker_rotation_vector"].clone()).expect("rv");
    let tv: Vec<f64> = serde_json::from_value(fit["tracker_translation_m"].clone()).expect("t");
    let (fr, ft) = (
        Rotation3::new(Vector3::new(rv[0], rv[1], rv[2])),
        Vector3::new(tv[0], tv[1], tv[2]),
    );
    for (q, p) in &check {
        let e = (fr * fk_tip(&fm, q).translation.vector + ft - p).norm();
        assert!(e < 0.1e-3, "prediction error {} mm", e * 1e3);
    }
    // With the joints' efforts (17 numbers a line): the encoders read the loaded joints
    // off by their compliance times the effort; the fit finds the compliances.
    let c_true = [0.0, 0.0, 0.0, 0.008, 0.03, 0.07, 0.0];
    let mut csv = String::from("q1,q2,q3,q4,q5,q6,q7,x,y,z,t1,t2,t3,t4,t5,t6,t7\n");
    for _ in 0..80 {
        let q = m
            .random_config(&mut rng)
            .zip_zip_map(&lo, &hi, |v, l, h| l + 0.1 * (h - l) + 0.8 * (v - l));
        let tau: Vec<f64> = (0..7).map(|_| (rng.next_f64() - 0.5) * 0.4).collect();
        let p = r * fk_tip(&m, &q).translation.vector + t;
        let read: Vec<f64> = (0..7).map(|j| q[j] + c_true[j] * tau[j]).collect();
        let row: Vec<String> = read
            .iter()
            .chain(p.iter())
            .chain(tau.iter())
            .map(|v| format!("{v:.10}"))
            .collect();
        csv.push_str(&row.join(","));
        csv.push('\n');
    }
    std::fs::write(&samples, csv).expect("csv with efforts");
    let o = Command::new(env!("CARGO_BIN_EXE_ctbot"))
        .args(["calibrate", "--samples"])
        .arg(&samples)
        .arg("--json")
        .arg(&json)
        .output()
        .expect("ctbot calibrate with efforts");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && err.contains("joint compliances"),
        "{err}"
    );
    let fit: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("JSON");
    let c: Vec<f64> = serde_json::from_value(fit["compliance"].clone()).expect("compliance");
    for (j, (got, want)) in c.iter().zip(&c_true).enumerate().take(6).skip(3) {
        assert!(
            (got - want).abs() < 0.05 * want,
            "q{}: {got} vs {want}",
            j + 1
        );
    }
    assert!(fit["rms_after_mm"].as_f64().expect("rms") < 0.01, "{fit}");
    // A line with too few numbers is refused, naming the line.
    std::fs::write(&samples, "q1,q2\n0,0,0,0,0,0,0,1,2\n").expect("bad csv");
    let o = Command::new(env!("CARGO_BIN_EXE_ctbot"))
        .args(["calibrate", "--samples"])
        .arg(&samples)
        .output()
        .expect("ctbot calibrate bad");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("line 2")
            && err.contains("expected 10 numbers")
            && err.contains("or 17"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
