//! `HostCycle::step` against a scripted board: the link snapshot is built by hand.

use super::*;
use crate::config::Config;
use crate::input::guard::DeadmanSource;
use collision::scene::PatientConfig;
use protocol::Role;
use std::time::Duration;

/// A puck held at `axes` (motion events every cycle, so the guard sees it at once).
struct Puck {
    axes: [f64; 6],
}

impl Driver for Puck {
    fn poll(
        &mut self,
        view: &View,
        events: &mut Vec<InputEvent>,
    ) -> Result<InputReading, crate::input::InputError> {
        events.push(InputEvent::Motion {
            axes: self.axes,
            period_ms: Some(3),
        });
        Ok(InputReading {
            axes: self.axes,
            buttons: 0,
            t: view.t,
            connected: true,
        })
    }
    fn finished(&self, _view: &View) -> bool {
        false
    }
    fn name(&self) -> String {
        "puck".into()
    }
}

/// The default configuration without a patient: the bore and the table.
fn no_patient() -> Config {
    let mut cfg = Config::default();
    cfg.scene.scene.patient = PatientConfig::None;
    cfg
}

/// A host cycle over the bore and table (no patient), arming as soon as it connects.
fn host() -> HostCycle {
    host_on(&no_patient())
}

/// A host cycle on the scene of `cfg`, arming as soon as it connects, without a deadman.
fn host_on(cfg: &Config) -> HostCycle {
    let s = crate::app::settings(cfg).expect("default settings");
    let scene = crate::app::build_scene(cfg).expect("scene");
    let mut guard = s.guard;
    guard.deadman = DeadmanSource::None;
    HostCycle::new(
        CycleSettings {
            model: s.model,
            teleop: s.teleop,
            mode: Mode::Sim,
            auto_arm: true,
            divergence_threshold: s.divergence_threshold,
            joint_speed: s.joint_speed,
            address: "test".into(),
        },
        SceneGate::new(scene, s.margin),
        InputGuard::new(guard),
    )
}

/// A board status measuring `q`, enabled and following.
fn status_at(model: &RobotModel, q: &JointVector, k: u64) -> Status {
    let counts = mixing::counts_from_joints(model, q).expect("counts");
    let mut position = [0; protocol::N_AXES];
    position[..7].copy_from_slice(&counts);
    Status {
        board_time_ns: k * 1_000_000,
        state: State::Active,
        position,
        target: position,
        ..Status::default()
    }
}

/// Where the host continues from after [`status_at`]`(q)`: `q` through the encoder
/// counts, within the joint limits.
fn measured(model: &RobotModel, q: &JointVector) -> JointVector {
    let counts = mixing::counts_from_joints(model, q).expect("counts");
    model.clamp(&mixing::joints_from_counts(model, &counts))
}

/// Cycle `k` (at `t0 + k` 2.5 ms) on a connected link whose board reports `status`.
fn scripted_cycle(
    h: &mut HostCycle,
    puck: &mut Puck,
    status: Status,
    k: u64,
    t0: Instant,
    events: Vec<LinkEvent>,
) -> (Outbox, CycleRecord) {
    let link = LinkState {
        connected: true,
        status: Some(status),
        events,
        ..LinkState::default()
    };
    let mut out = Outbox::default();
    let now = t0 + Duration::from_micros(2500 * k);
    let rec = h.step(k as f64 * 0.0025, now, &link, puck, &mut out);
    (out, rec)
}

fn last_setpoint(out: &Outbox) -> Option<[i64; protocol::N_AXES]> {
    out.commands.iter().rev().find_map(|c| match c {
        LinkCommand::Setpoints { counts, .. } => Some(*counts),
        _ => None,
    })
}

#[test]
fn a_refused_setpoint_reseeds_the_command_from_the_boards_target() {
    let mut h = host();
    let model = RobotModel::paper();
    let mut q0 = JointVector::zeros();
    q0[3] = 0.1;
    let t0 = Instant::now();
    let mut puck = Puck { axes: [0.0; 6] };
    let mut k = 0u64;
    let mut step = |h: &mut HostCycle, puck: &mut Puck, events: Vec<LinkEvent>| {
        k += 1;
        scripted_cycle(h, puck, status_at(&model, &q0, k), k, t0, events)
    };
    let (out, rec) = step(
        &mut h,
        &mut puck,
        vec![LinkEvent::Connected(Role::Commander)],
    );
    assert!(out.commands.contains(&LinkCommand::Arm));
    assert_eq!(rec.reseed, None, "not armed: following, no re-start");
    let (_, rec) = step(&mut h, &mut puck, vec![LinkEvent::Done(LinkCommand::Arm)]);
    assert!(h.arming().armed());
    let qm = measured(&model, &q0);
    assert_eq!(h.q_cmd(), qm);
    assert_eq!(rec.reseed, Some(qm), "the arm re-starts at the measurement");
    // The operator pushes; the board (scripted) does not move: the command runs ahead.
    puck.axes = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0];
    for _ in 0..40 {
        let (_, rec) = step(&mut h, &mut puck, Vec::new());
        assert_eq!(rec.reseed, None);
    }
    let ahead = (h.q_cmd() - qm).norm();
    assert!(ahead > 1e-4, "the command moved {ahead}");
    // The board refuses a setpoint (step limit). Its target (the last setpoint it
    // accepted) is ahead of where it measures the robot, which lags in motion: the host
    // continues from the target, the board's reference for the next step, and with the
    // puck released it sends exactly that.
    puck.axes = [0.0; 6];
    let refused = LinkEvent::SetpointRefused {
        seq: 7,
        reason: "setpoint refused: StepLimit".into(),
    };
    let mut q1 = q0;
    q1[3] += 0.02;
    let held = mixing::counts_from_joints(&model, &q1).expect("counts");
    let mut status = status_at(&model, &q0, 1000);
    status.target[..7].copy_from_slice(&held);
    let (out, rec) = scripted_cycle(&mut h, &mut puck, status, 100, t0, vec![refused]);
    let qt = measured(&model, &q1);
    assert!((h.q_cmd() - qt).norm() < 1e-12, "{:?} vs {qt:?}", h.q_cmd());
    assert!((qt - qm).norm() > 0.01, "the target is not the measurement");
    assert_eq!(
        rec.reseed,
        Some(qt),
        "the record says where the law re-started"
    );
    let sent = last_setpoint(&out).expect("a setpoint");
    let expected = held;
    for (s, e) in sent[..7].iter().zip(&expected) {
        assert!((s - e).abs() <= 1, "sent {sent:?}, measured {expected:?}");
    }
    assert!(h.arming().armed(), "a refusal does not disarm");
    assert_eq!(
        h.summary().faults,
        vec!["setpoint refused: StepLimit (setpoint 7)".to_string()]
    );
}

#[test]
fn a_refused_arm_leaves_the_command_following_the_measurement() {
    let mut h = host();
    let model = RobotModel::paper();
    let mut q0 = JointVector::zeros();
    q0[4] = -0.1;
    let link = |events| LinkState {
        connected: true,
        status: Some(status_at(&model, &q0, 1)),
        events,
        ..LinkState::default()
    };
    let mut puck = Puck { axes: [0.0; 6] };
    let mut out = Outbox::default();
    let now = Instant::now();
    h.step(
        0.0,
        now,
        &link(vec![LinkEvent::Connected(Role::Commander)]),
        &mut puck,
        &mut out,
    );
    assert_eq!(h.arming(), Arming::Requested);
    let refused = LinkEvent::Refused(LinkCommand::Arm, "Fault".into());
    h.step(0.0025, now, &link(vec![refused]), &mut puck, &mut out);
    assert_eq!(h.arming(), Arming::Disarmed);
    assert_eq!(h.q_cmd(), measured(&model, &q0));
    assert_eq!(
        last_setpoint(&out),
        None,
        "nothing commanded while disarmed"
    );
}

/// A queued arm is acknowledged before the board's first status: the loop commands
/// nothing until that status arrives, then starts at the measured configuration.
#[test]
fn an_arm_acknowledged_before_any_status_waits_for_the_measurement() {
    let mut h = host();
    let model = RobotModel::paper();
    let mut q0 = JointVector::zeros();
    q0[1] = 0.2;
    let mut puck = Puck {
        axes: [0.0, 0.0, 0.5, 0.0, 0.0, 0.0],
    };
    let now = Instant::now();
    let mut out = Outbox::default();
    let no_status = LinkState {
        connected: true,
        events: vec![
            LinkEvent::Connected(Role::Commander),
            LinkEvent::Done(LinkCommand::Arm),
        ],
        ..LinkState::default()
    };
    let rec = h.step(0.0, now, &no_status, &mut puck, &mut out);
    assert!(!h.arming().armed(), "{:?}", h.arming());
    assert!(!rec.armed);
    assert_eq!(last_setpoint(&out), None, "no command before a measurement");
    let mut out = Outbox::default();
    let with_status = LinkState {
        connected: true,
        status: Some(status_at(&model, &q0, 1)),
        status_at: Some(now + Duration::from_millis(3)),
        ..LinkState::default()
    };
    let rec = h.step(
        0.0025,
        now + Duration::from_millis(3),
        &with_status,
        &mut puck,
        &mut out,
    );
    assert!(h.arming().armed());
    let qm = measured(&model, &q0);
    assert_eq!(rec.reseed, Some(qm), "the law started at the measurement");
    let sent = last_setpoint(&out).expect("armed: a setpoint");
    let expected = mixing::counts_from_joints(&model, &rec.out.q).expect("counts");
    assert_eq!(&sent[..7], &expected[..]);
    let moved = (rec.out.q - qm).amax();
    assert!(
        moved < 1e-3,
        "one step from the measurement, not from zero: {moved}"
    );
}

/// The cycle the scripted board of [`record_scripted`] acknowledges the arm in.
const ARMED_AT: u64 = 2;

/// Records a scripted session of 120 cycles on the scene of `cfg` to `path`: the board
/// (not moving) acknowledges the arm at [`ARMED_AT`], refuses a setpoint at `refused_at`
/// while the operator pushes (cycles 10-100); the records of the cycles in `dropped` never
/// reach the recorder (a full queue). Returns the configuration the board measures.
fn record_scripted(
    cfg: &Config,
    path: &std::path::Path,
    refused_at: u64,
    dropped: std::ops::Range<u64>,
) -> JointVector {
    use crate::logger::{Logger, LoggerOptions};
    let mut h = host_on(cfg);
    let model = RobotModel::paper();
    let mut logger = Logger::start(LoggerOptions {
        record: Some(path.to_path_buf()),
        recorder: crate::recording::RecorderOptions::default(),
        print_status: false,
        model,
        gate: h.gate().clone(),
        mode: Mode::Sim,
        dt: 0.0025,
        wall0_ns: 1_000_000_000,
        ct_registration: None,
        live: None,
    })
    .expect("recording");
    let mut q0 = JointVector::zeros();
    q0[3] = 0.1;
    let t0 = Instant::now();
    let mut puck = Puck { axes: [0.0; 6] };
    for k in 1..=120u64 {
        let events = match k {
            1 => vec![LinkEvent::Connected(Role::Commander)],
            ARMED_AT => vec![LinkEvent::Done(LinkCommand::Arm)],
            _ if k == refused_at => vec![LinkEvent::SetpointRefused {
                seq: k - 1,
                reason: "setpoint refused: StepLimit".into(),
            }],
            _ => Vec::new(),
        };
        puck.axes = if (10..=100).contains(&k) {
            [0.0, 0.0, 0.5, 0.0, 0.0, 0.0]
        } else {
            [0.0; 6]
        };
        // The board does not move: the command runs ahead of the measurement.
        let (mut out, mut rec) =
            scripted_cycle(&mut h, &mut puck, status_at(&model, &q0, k), k, t0, events);
        rec.k = k;
        if !dropped.contains(&k) {
            logger.push(rec, &mut out.notes);
        }
    }
    logger.finish().expect("the recording closes");
    measured(&model, &q0)
}

fn temp_recording(name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("ctbot-replay-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("session.mcap");
    (dir, path)
}

/// A session whose board refuses a setpoint while the operator pushes: the command
/// re-starts at the measurement (a jump the law alone cannot make), the record says where,
/// and the replay of the recording reproduces every commanded configuration.
#[test]
fn a_recording_with_a_refused_setpoint_replays_exactly() {
    let cfg = no_patient();
    let (dir, path) = temp_recording("refused");
    let refused_at = 60;
    let qm = record_scripted(&cfg, &path, refused_at, 0..0);
    let r = crate::app::replay(&cfg, &path).expect("replay");
    assert_eq!(r.cycles, (120 - ARMED_AT + 1) as usize);
    assert_eq!(r.reseeds, 2, "the arm and the refusal");
    assert_eq!(r.missing, 0);
    assert!(
        r.max_difference < 1e-12,
        "differs by {:e} at cycle {:?}",
        r.max_difference,
        r.worst_cycle
    );
    let i = (refused_at - ARMED_AT) as usize;
    let jump = (r.q[i] - r.q[i - 1]).amax();
    assert!(jump > 1e-4, "the refusal moved the command back by {jump}");
    // ... to one step of the law from the measurement.
    let from_measured = (r.q[i] - qm).amax();
    assert!(
        from_measured < jump / 10.0,
        "{from_measured} from the measurement"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Records the recorder never got (a full queue) leave a gap in `/teleop/cycle`: the
/// replay counts the missing cycles, re-starts at the recorded command after the gap and
/// reproduces the rest.
#[test]
fn a_recording_with_dropped_records_replays_after_the_gap() {
    let cfg = no_patient();
    let (dir, path) = temp_recording("dropped");
    record_scripted(&cfg, &path, 1000, 40..45);
    let r = crate::app::replay(&cfg, &path).expect("replay");
    assert_eq!(r.missing, 5);
    assert_eq!(r.cycles, (120 - ARMED_AT + 1 - 5) as usize);
    assert!(
        r.max_difference < 1e-9,
        "differs by {:e} at cycle {:?}",
        r.max_difference,
        r.worst_cycle
    );
    std::fs::remove_dir_all(&dir).ok();
}
