//! `ctbot plan` on the synthetic CT written as a DICOM series, with a label map target
//! target: JSON fields, report files, refusals.

use crate::common::{ct, temp_dir};
use clap::Parser;
use imaging::cli::{Args, run};
use imaging::io::dicom::{WriteOptions, write_series};
use imaging::io::nrrd::write_nrrd;

#[test]
fn plan_command_writes_json_and_report() {
    let (vol, labels) = ct();
    let dir = temp_dir("cli");
    let series = dir.join("series");
    write_series(vol, &series, &WriteOptions::default()).expect("write");
    let lab = dir.join("nodule.nrrd");
    write_nrrd(labels, &lab, true).expect("labels");
    // Neither output folder exists yet, and the JSON goes into the report's folder.
    let report = dir.join("out");
    let json = report.join("plans.json");
    let a = Args::try_parse_from([
        "ctbot plan",
        "--ct",
        series.to_str().expect("utf8"),
        "--target-label",
        lab.to_str().expect("utf8"),
        "--json",
        json.to_str().expect("utf8"),
        "--report",
        report.to_str().expect("utf8"),
        "-k",
        "3",
        "--quiet",
    ])
    .expect("args");
    run(&a).expect("plan");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parse");
    assert_eq!(v["nominal"], true);
    let plans = v["plans"].as_array().expect("plans");
    assert!(!plans.is_empty() && plans.len() <= 3);
    for p in plans {
        for (key, n) in [
            ("entry_lps_mm", 3),
            ("target_lps_mm", 3),
            ("direction", 3),
            ("q", 7),
        ] {
            assert_eq!(p[key].as_array().map(|a| a.len()), Some(n), "{key}");
        }
        for key in ["depth_mm", "bone_clearance_mm", "robot_clearance_mm"] {
            assert!(p[key].as_f64().is_some_and(f64::is_finite), "{key}");
        }
        // The label's centroid is the nodule centre.
        let t: Vec<f64> = p["target_lps_mm"]
            .as_array()
            .expect("t")
            .iter()
            .map(|x| x.as_f64().expect("f"))
            .collect();
        assert!(
            (t[0] + 85.0).abs() < 1.0 && (t[1] + 30.0).abs() < 1.0 && (t[2] - 570.0).abs() < 1.0,
            "{t:?}"
        );
    }
    for f in ["axial.png", "sagittal.png", "coronal.png", "scene.ply"] {
        let m = std::fs::metadata(report.join(f)).expect(f);
        assert!(m.len() > 1000, "{f}");
    }
    // Bad input is refused with a clear message, nothing planned.
    let bad = Args::try_parse_from([
        "ctbot plan",
        "--ct",
        series.to_str().expect("utf8"),
        "--target",
        "0,0",
    ]);
    assert!(bad.is_err());
    let outside = Args::try_parse_from([
        "ctbot plan",
        "--ct",
        series.to_str().expect("utf8"),
        "--target",
        "0,-150,400",
        "--quiet",
    ])
    .expect("args");
    let e = run(&outside).expect_err("outside the body");
    assert!(e.to_string().contains("outside the body"), "{e}");
    // An output folder that cannot be made is named before any work.
    let blocked = Args::try_parse_from([
        "ctbot plan",
        "--ct",
        "/nonexistent/scan",
        "--target",
        "-85,-30,570",
        "--json",
        json.join("x.json").to_str().expect("utf8"),
        "--quiet",
    ])
    .expect("args");
    let e = format!(
        "{:#}",
        run(&blocked).expect_err("a file where the folder goes")
    );
    assert!(
        e.contains("--json: cannot create the folder") && e.contains("plans.json"),
        "{e}"
    );
    // Organs at risk: FILE or FILE:LABEL; a missing map is an error naming it.
    let with_organ = |organ: &str| {
        Args::try_parse_from([
            "ctbot plan",
            "--ct",
            series.to_str().expect("utf8"),
            "--target",
            "-85,-30,570",
            "--organ-at-risk",
            organ,
            "--quiet",
        ])
    };
    let a = with_organ("/nonexistent/aorta.nii.gz:2").expect("args");
    assert_eq!(a.organs_at_risk[0].segment.as_deref(), Some("2"));
    assert_eq!(
        with_organ("aorta.nrrd").expect("args").organs_at_risk[0].segment,
        None
    );
    assert!(
        with_organ("aorta.nrrd:0").is_err(),
        "label 0 is the background"
    );
    let e = run(&a).expect_err("missing label map");
    assert!(e.to_string().contains("aorta.nii.gz"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
