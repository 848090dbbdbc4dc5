//! A CT scan as the session's patient: a synthetic CT of the MIRD phantom written as
//! NRRD in a temporary directory, the scene and the demo built from it, the
//! registration from paired fiducials, and its record in the MCAP.

use crate::common::temp_dir;
use kinematics::{Pose, Vector3};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use teleop_host::app::{self, DemoRun};
use teleop_host::config::parse_config;
use teleop_host::recording::{CtRegistration, read_recording, topic};
use teleop_host::{ct, ct_demo};

/// The CT sessions run one at a time: each is a real-time 400 Hz session with its
/// board daemon.
static SESSION: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The demo's lung target between ribs 8 and 9 (LPS mm, the phantom's frame).
const TARGET: [f64; 3] = [-85.0, -30.0, 570.0];

/// A synthetic chest CT (2.5 mm voxels, 18 cm of the chest around the target) as NRRD.
fn write_ct(dir: &Path) -> PathBuf {
    crate::common::write_chest_ct(dir).0
}

fn ct_config(scan: &Path, extra: &str) -> teleop_host::config::Config {
    parse_config(
        &format!(
            "[scene.patient]\nkind = \"ct\"\npath = \"{}\"\ntarget_lps_mm = {TARGET:?}\n{extra}",
            scan.display()
        ),
        &[],
        "",
    )
    .expect("CT config")
}

fn pose(p: &teleop_host::recording::FoxPose) -> Pose {
    let o = &p.orientation;
    Pose::from_parts(
        nalgebra::Translation3::new(p.position.x, p.position.y, p.position.z),
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(o.w, o.x, o.y, o.z))
            .to_rotation_matrix(),
    )
}

/// Fiducials touched on a patient at the nominal placement: the registration found
/// from them (with 0.2 mm of touch noise) places the scan where the nominal placement
/// does, so the registered session reaches the same target; its placement is in the
/// recording, and the recording replays.
#[test]
fn registered_ct_session_reaches_the_planned_target_and_records_the_registration() {
    let _one = SESSION.lock().unwrap_or_else(|e| e.into_inner());
    let dir = temp_dir("ct-demo");
    let scan = write_ct(&dir);
    let nominal =
        ct::build(&ct_config(&scan, ""), &indicatif::ProgressBar::hidden()).expect("CT scene");
    assert!(nominal.patient.placement.nominal && nominal.registration.nominal);
    assert_eq!(nominal.registration.points, 0);
    assert!(
        nominal.scene.structures().iter().any(|s| s.name == "skin"),
        "the scan's body is the scene's skin"
    );
    let base_from_lps = pose(&nominal.registration.base_from_lps);
    let fiducials = [
        [-120.0, -90.0, 520.0],
        [110.0, -95.0, 530.0],
        [-100.0, -60.0, 640.0],
        [90.0, -70.0, 630.0],
        [0.0, -110.0, 580.0],
        [-40.0, 60.0, 600.0],
    ];
    let mut csv = String::from("robot_x_m,robot_y_m,robot_z_m,image_x_mm,image_y_mm,image_z_mm\n");
    for (i, f) in fiducials.iter().enumerate() {
        let noise = Vector3::new(
            (i as f64 * 1.7).sin(),
            (i as f64 * 2.3).cos(),
            (i as f64 * 0.9).sin(),
        ) * 0.2e-3
            / 3f64.sqrt();
        let r = base_from_lps * nalgebra::Point3::from(Vector3::from(*f) * 1e-3) + noise;
        csv.push_str(&format!(
            "{},{},{},{},{},{}\n",
            r.x, r.y, r.z, f[0], f[1], f[2]
        ));
    }
    let pairs = dir.join("pairs.csv");
    std::fs::write(&pairs, csv).expect("csv");
    let (r, section) = ct::register_csv(&pairs).expect("registration");
    assert_eq!(section.points, 6);
    assert!(r.fre_mm < 0.3, "FRE {} mm", r.fre_mm);
    let cfg = ct_config(&scan, &section.to_toml_snippet());
    let mcap = dir.join("ct-demo.mcap");
    let o = ct_demo::run_demo(
        &cfg,
        None,
        DemoRun {
            record: Some(mcap.clone()),
            print_status: false,
            stop: Arc::new(AtomicBool::new(false)),
            ct_registration: None,
            serve: teleop_host::app::Serve::default(),
            t0: std::time::Instant::now(),
        },
        &indicatif::ProgressBar::hidden(),
    )
    .expect("CT demo");
    assert!(!o.registration.nominal && !o.plans.nominal && !o.plans.plans[0].nominal);
    let best = &o.plans.plans[0];
    assert!(
        o.plans.plans.iter().all(|p| p.cost >= best.cost),
        "the best is taken"
    );
    let err = o
        .demo
        .pilot
        .tip_error
        .expect("the operator reached the dwell");
    assert!(err < 0.5e-3, "tip error {err} m");
    // One skin model: the plan's entry is on the scene's skin mesh, which the session
    // measures the depth below.
    let depth = o.demo.pilot.depth.expect("needle in the patient");
    assert!(
        (depth - best.depth_mm * 1e-3).abs() < 1e-3,
        "depth {depth} m, planned {} mm",
        best.depth_mm
    );
    assert_eq!(o.demo.session.board_fault, Some(protocol::FaultCode::None));
    assert!(
        o.demo.session.faults.is_empty(),
        "no fault and no refused setpoint: {:?}",
        o.demo.session.faults
    );
    let (clearance, pair) = o.demo.session.min_clearance.clone().expect("commanded");
    assert!(clearance >= 0.002 - 1e-9, "clearance {clearance} ({pair})");

    let data = read_recording(&mcap).expect("recording");
    let recs = data
        .decode::<CtRegistration>(topic::CT_REGISTRATION)
        .expect("typed /ct/registration");
    assert_eq!(recs.len(), 1);
    let rec = &recs[0].1;
    assert!(!rec.nominal);
    assert_eq!(rec.points, 6);
    let close = |a: Option<f64>, b: Option<f64>| matches!((a, b), (Some(a), Some(b)) if (a - b).abs() < 1e-12);
    assert!(close(rec.fre_mm, Some(section.fre_mm)), "{:?}", rec.fre_mm);
    assert!(
        close(rec.tre_loo_mm, section.tre_loo_mm),
        "{:?}",
        rec.tre_loo_mm
    );
    assert_eq!(rec.scan, scan.display().to_string());
    let moved =
        (pose(&rec.base_from_lps).translation.vector - base_from_lps.translation.vector).norm();
    assert!(moved < 1e-3, "registered vs nominal placement {moved} m");
    let replay = app::replay(&cfg, &mcap).expect("replay on the CT scene");
    assert!(replay.max_difference < 1e-9, "{}", replay.max_difference);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `ctbot demo --ct` on a scan without a registration says that the placement is
/// nominal and which plan it takes; a missing scan is an error naming the file.
#[test]
fn ctbot_demo_ct_runs_on_the_nominal_placement_and_names_a_bad_scan() {
    let _one = SESSION.lock().unwrap_or_else(|e| e.into_inner());
    let dir = temp_dir("ct-cli");
    let scan = write_ct(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_ctbot"))
        .args(["demo", "--quiet", "--ct"])
        .arg(&scan)
        .arg("--target")
        .arg(format!("{},{},{}", TARGET[0], TARGET[1], TARGET[2]))
        .arg("--out")
        .arg(&dir)
        .arg("--json")
        .arg(dir.join("results/demo.json"))
        .output()
        .expect("ctbot demo --ct");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("placement         NOMINAL"), "{stdout}");
    assert!(stdout.contains("plan taken        #0 of"), "{stdout}");
    assert!(stdout.contains("final tip error"), "{stdout}");
    let seen = stdout
        .split("faults seen: ")
        .nth(1)
        .and_then(|s| s.lines().next())
        .expect("the board line");
    assert!(
        stdout.contains("board             Disabled, fault None"),
        "{stdout}"
    );
    // No fault; on a loaded machine a late setpoint may be refused (the host then goes on
    // from the board's target, one refusal, not a run of them).
    let refusals = seen
        .split("; ")
        .filter(|f| f.starts_with("setpoint refused: StepLimit"))
        .count();
    assert!(
        seen == "none" || (refusals == seen.split("; ").count() && refusals <= 3),
        "{stdout}"
    );
    // The same results as JSON, its folder created.
    let j: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("results/demo.json")).expect("--json file"),
    )
    .expect("JSON");
    let tip = j["pilot"]["tip_error_m"].as_f64().expect("tip error");
    assert!(
        stdout.contains(&format!("final tip error   {:.3} mm", tip * 1e3)),
        "{stdout}"
    );
    assert!(
        j["plan"]["summary"]
            .as_array()
            .is_some_and(|l| !l.is_empty())
    );
    // One skin model: the planned depth is the depth the session reaches (to 1 mm).
    let planned = j["plan"]["depth_m"].as_f64().expect("planned depth");
    let reached = j["pilot"]["depth_m"].as_f64().expect("depth reached");
    assert!(
        (planned - reached).abs() < 1e-3,
        "planned {planned} m, reached {reached} m"
    );
    let session = &j["session"];
    assert!(
        session["cycles"].as_u64().is_some_and(|c| c > 100),
        "{session}"
    );
    assert!(
        session["link_latency_s"]["acks"]
            .as_u64()
            .is_some_and(|c| c > 0),
        "{session}"
    );
    assert_eq!(session["board_state"], "Disabled");
    assert_eq!(
        session["faults"].as_array().map(Vec::len),
        Some(refusals),
        "{session}"
    );
    assert_eq!(session["dropped_commands"], 0);

    let missing = dir.join("no-such-scan.nrrd");
    let out = Command::new(env!("CARGO_BIN_EXE_ctbot"))
        .args(["demo", "--quiet", "--target", "0,0,0", "--ct"])
        .arg(&missing)
        .arg("--out")
        .arg(&dir)
        .output()
        .expect("ctbot demo --ct missing");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("no-such-scan.nrrd"), "{stderr}");
    assert!(!stderr.contains("phase "), "nothing ran: {stderr}");
    let bad = dir.join("bad.nrrd");
    std::fs::write(&bad, "NRRD0004\ntype: float\n").expect("write");
    let e = app::build_scene(&ct_config(&bad, ""))
        .err()
        .expect("unreadable scan");
    assert!(e.to_string().contains("bad.nrrd"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `ctbot register` writes the `[registration]` snippet from a CSV of pairs and refuses
/// a fiducial that does not fit the others.
#[test]
fn ctbot_register_writes_the_section_and_refuses_an_outlier() {
    let dir = temp_dir("ct-register");
    let r = nalgebra::Rotation3::from_euler_angles(0.1, -0.2, 0.3);
    let t = Vector3::new(0.2, -0.1, 0.4);
    let image = [
        [-100.0, -80.0, 500.0],
        [100.0, -80.0, 510.0],
        [-90.0, 50.0, 620.0],
        [95.0, 40.0, 630.0],
        [0.0, -120.0, 560.0],
    ];
    let csv = |bad: Option<usize>| {
        let mut s = String::from("# robot m, image LPS mm\n");
        for (i, p) in image.iter().enumerate() {
            let mut q = r * (Vector3::from(*p) * 1e-3) + t;
            if bad == Some(i) {
                q.x += 0.015;
            }
            s.push_str(&format!(
                "{},{},{},{},{},{}\n",
                q.x, q.y, q.z, p[0], p[1], p[2]
            ));
        }
        s
    };
    let good = dir.join("good.csv");
    std::fs::write(&good, csv(None)).expect("csv");
    let snippet = dir.join("registration.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_ctbot"))
        .args(["register", "--points"])
        .arg(&good)
        .arg("-o")
        .arg(&snippet)
        .output()
        .expect("ctbot register");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("FRE 0.00 mm"));
    let cfg = ct_config(
        Path::new("scan.nrrd"),
        &std::fs::read_to_string(&snippet).expect("snippet"),
    );
    let reg = cfg.registration.expect("[registration] parses");
    assert_eq!(reg.points, 5);
    let m = nalgebra::Matrix3::from_fn(|i, j| reg.rotation[i][j]);
    assert!((m - r.matrix()).amax() < 1e-9);
    assert!((Vector3::from(reg.translation_m) - t).norm() < 1e-9);

    let bad = dir.join("bad.csv");
    std::fs::write(&bad, csv(Some(2))).expect("csv");
    let out = Command::new(env!("CARGO_BIN_EXE_ctbot"))
        .args(["register", "--points"])
        .arg(&bad)
        .output()
        .expect("ctbot register");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("bad.csv") && stderr.contains("fiducials [2]"),
        "{stderr}"
    );
    assert!(
        out.stdout.is_empty(),
        "no snippet for a refused registration"
    );
    std::fs::write(&bad, "1,2,3,4,5\n").expect("csv");
    let e = ct::register_csv(&bad).expect_err("5 numbers");
    assert!(e.to_string().contains("line 1: expected 6 numbers"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
