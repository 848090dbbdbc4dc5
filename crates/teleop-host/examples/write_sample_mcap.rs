//! Writes a small session recording with every channel, for readers in other languages
//! (python-tests/test_mcap_read.py) and for opening in Foxglove.
//!
//! Usage: `cargo run -p teleop-host --example write_sample_mcap -- OUT.mcap`
//!
//! Prints the message count per topic as one JSON object on standard output.

use kinematics::{JointVector, Pose, RobotModel, fk_frame6, fk_tip};
use std::path::PathBuf;
use teleop_host::input::{InputEvent, InputReading, KeyAction};
use teleop_host::recording::{
    CollisionDistances, Color, CtRegistration, CubePrimitive, CylinderPrimitive, DistancePair,
    Fault, FoxPose, LogLevel, LoopTiming, Recorder, RecorderOptions, SceneEntity, SceneUpdate,
    SessionInfo, Stream, TeleopCycle, Time, TriangleListPrimitive, Vector3,
};

/// Number of loop iterations recorded (10 ms apart).
const STEPS: u64 = 10;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out: PathBuf = std::env::args_os()
        .nth(1)
        .map(PathBuf::from)
        .ok_or("usage: write_sample_mcap OUT.mcap")?;
    let model = RobotModel::paper();
    let mut rec = Recorder::create(&out, &RecorderOptions::default())?;
    let t0: u64 = 1_700_000_000_000_000_000;
    let ts = Time::from_ns(t0);

    let mut bore = SceneEntity::new(ts, "base", "bore");
    bore.cylinders.push(CylinderPrimitive {
        pose: FoxPose::default(),
        size: Vector3 {
            x: 0.65,
            y: 0.65,
            z: 1.0,
        },
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: Color {
            r: 0.7,
            g: 0.7,
            b: 0.7,
            a: 0.3,
        },
    });
    bore.cubes.push(CubePrimitive {
        pose: FoxPose::default(),
        size: Vector3 {
            x: 0.5,
            y: 0.05,
            z: 2.0,
        },
        color: Color {
            r: 0.4,
            g: 0.3,
            b: 0.2,
            a: 1.0,
        },
    });
    bore.triangles.push(TriangleListPrimitive {
        pose: FoxPose::default(),
        points: vec![
            Vector3 {
                x: 0.0,
                y: 0.0,
                z: 0.0,
            },
            Vector3 {
                x: 0.1,
                y: 0.0,
                z: 0.0,
            },
            Vector3 {
                x: 0.0,
                y: 0.1,
                z: 0.0,
            },
        ],
        color: Color {
            r: 1.0,
            g: 0.8,
            b: 0.7,
            a: 1.0,
        },
        colors: Vec::new(),
        indices: Vec::new(),
    });
    rec.record_scene(
        t0,
        &SceneUpdate {
            deletions: Vec::new(),
            entities: vec![bore],
        },
    )?;
    rec.record_log(t0, LogLevel::Info, "ctbot", "sample recording")?;
    rec.record_session(
        t0,
        &SessionInfo {
            timestamp: Time::from_ns(t0),
            mode: "sim".into(),
            start_q: [0.0; 7],
            rate_hz: 400.0,
            margin_m: 0.002,
            base_pose: FoxPose::from_pose(&Pose::identity()),
        },
    )?;
    rec.record_ct_registration(
        t0,
        &CtRegistration {
            timestamp: Time::from_ns(t0),
            scan: "chest.nrrd".into(),
            nominal: false,
            scene_from_lps: FoxPose::from_pose(&Pose::identity()),
            base_from_lps: FoxPose::from_pose(&Pose::identity()),
            fre_mm: Some(0.4),
            tre_loo_mm: None,
            points: 3,
        },
    )?;
    for ev in [
        InputEvent::KeyDown(KeyAction::Deadman),
        InputEvent::Motion {
            axes: [0.2, 0.0, 0.0, 0.0, 0.0, 0.0],
            period_ms: Some(8),
        },
        InputEvent::ButtonPress(1),
        InputEvent::ButtonRelease(1),
    ] {
        rec.record_input_event(t0, &ev)?;
    }
    for k in 0..STEPS {
        let t = t0 + k * 10_000_000;
        let mut q = JointVector::zeros();
        q[0] = 0.001 * k as f64;
        q[6] = 0.0001 * k as f64;
        let reading = InputReading {
            axes: [0.2, 0.0, 0.0, 0.0, 0.0, 0.0],
            buttons: 0,
            t: k as f64 * 0.01,
            connected: true,
        };
        rec.record_input(t, &reading)?;
        let f6: Pose = fk_frame6(&model, &q);
        rec.record_target_pose(t, &f6)?;
        rec.record_tip_pose(t, &fk_tip(&model, &q))?;
        rec.record_joints(t, Stream::Commanded, &q)?;
        rec.record_joints(t, Stream::Measured, &q)?;
        let counts = [k as i64; 7];
        rec.record_motor_counts(t, Stream::Commanded, &counts)?;
        rec.record_motor_counts(t, Stream::Measured, &counts)?;
        rec.record_cycle(
            t,
            &TeleopCycle {
                timestamp: Time::from_ns(t),
                cycle: k,
                twist: [0.002, 0.0, 0.0, 0.0, 0.0, 0.0],
                gamma: 0.5,
                insert_steps: 1,
                enabled: true,
                branch: "teleop".into(),
                status: "FOLLOWING".into(),
                constraint: "none".into(),
                scale: 1.0,
                reseed_q: None,
            },
        )?;
        rec.record_loop_timing(
            t,
            &LoopTiming {
                timestamp: Time::from_ns(t),
                iteration: k,
                period_us: 2500.0,
                compute_us: 40.0,
                overruns: 0,
                dropped_records: 0,
            },
        )?;
        if k % 2 == 0 {
            rec.record_collision(
                t,
                &CollisionDistances {
                    timestamp: Time::from_ns(t),
                    pairs: vec![DistancePair {
                        a: "arm_tube".into(),
                        b: "bore".into(),
                        distance_m: 0.05,
                    }],
                    min_distance_m: 0.05,
                    scale: 1.0,
                },
            )?;
        }
        if k % 5 == 0 {
            rec.record_board_status(t, &serde_json::json!({"state": "enabled", "iteration": k}))?;
        }
    }
    rec.record_fault(
        t0 + STEPS * 10_000_000,
        &Fault {
            timestamp: Time::from_ns(t0 + STEPS * 10_000_000),
            source: "link".into(),
            code: "COMM_TIMEOUT".into(),
            reason: "sample fault".into(),
            latched: true,
        },
    )?;
    let counts: std::collections::BTreeMap<String, u64> = rec
        .counts()
        .iter()
        .map(|(k, v)| (k.to_string(), *v))
        .collect();
    let path = rec.finish()?.unwrap_or(out);
    println!("{}", serde_json::to_string(&counts)?);
    eprintln!("wrote {}", path.display());
    Ok(())
}
