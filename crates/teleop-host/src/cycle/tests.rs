//! `HostCycle::step` against a scripted board: the link snapshot is built by hand.

use super::*;
use crate::config::Config;
use crate::input::guard::DeadmanSource;
use collision::scene::{PatientConfig, Scene, SceneConfig};
use protocol::Role;
use std::sync::Arc;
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

/// A host cycle over the bore and table (no patient), arming as soon as it connects.
fn host() -> HostCycle {
    let cfg = Config::default();
    let s = crate::app::settings(&cfg).expect("default settings");
    let scene = Scene::new(&SceneConfig {
        patient: PatientConfig::None,
        ..SceneConfig::default()
    })
    .expect("scene");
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
        SceneGate::new(Arc::new(scene), s.margin),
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
        ..Status::default()
    }
}

/// Where the host continues from after [`status_at`]`(q)`: `q` through the encoder
/// counts, within the joint limits.
fn measured(model: &RobotModel, q: &JointVector) -> JointVector {
    let counts = mixing::counts_from_joints(model, q).expect("counts");
    model.clamp(&mixing::joints_from_counts(model, &counts))
}

fn last_setpoint(out: &Outbox) -> Option<[i64; protocol::N_AXES]> {
    out.commands.iter().rev().find_map(|c| match c {
        LinkCommand::Setpoints { counts, .. } => Some(*counts),
        _ => None,
    })
}

#[test]
fn a_refused_setpoint_reseeds_the_command_from_the_measured_configuration() {
    let mut h = host();
    let model = RobotModel::paper();
    let mut q0 = JointVector::zeros();
    q0[3] = 0.1;
    let t0 = Instant::now();
    let mut puck = Puck { axes: [0.0; 6] };
    let mut k = 0u64;
    let mut step = |h: &mut HostCycle, puck: &mut Puck, events: Vec<LinkEvent>| {
        k += 1;
        let link = LinkState {
            connected: true,
            status: Some(status_at(&model, &q0, k)),
            events,
            ..LinkState::default()
        };
        let mut out = Outbox::default();
        let now = t0 + Duration::from_micros(2500 * k);
        h.step(k as f64 * 0.0025, now, &link, puck, &mut out);
        out
    };
    let out = step(
        &mut h,
        &mut puck,
        vec![LinkEvent::Connected(Role::Commander)],
    );
    assert!(out.commands.contains(&LinkCommand::Arm));
    step(&mut h, &mut puck, vec![LinkEvent::Done(LinkCommand::Arm)]);
    assert!(h.arming().armed());
    let qm = measured(&model, &q0);
    assert_eq!(h.q_cmd(), qm);
    // The operator pushes; the board (scripted) does not move: the command runs ahead.
    puck.axes = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0];
    for _ in 0..40 {
        step(&mut h, &mut puck, Vec::new());
    }
    let ahead = (h.q_cmd() - qm).norm();
    assert!(ahead > 1e-4, "the command moved {ahead}");
    // The board refuses a setpoint (step limit): the host continues from the measured
    // configuration, and with the puck released it sends exactly that.
    puck.axes = [0.0; 6];
    let refused = LinkEvent::Refused(
        LinkCommand::Setpoints {
            seq: 0,
            counts: [0; protocol::N_AXES],
        },
        "setpoint refused: StepLimit".into(),
    );
    let out = step(&mut h, &mut puck, vec![refused]);
    assert_eq!(h.q_cmd(), qm);
    let sent = last_setpoint(&out).expect("a setpoint");
    let expected = mixing::counts_from_joints(&model, &q0).expect("counts");
    for (s, e) in sent[..7].iter().zip(&expected) {
        assert!((s - e).abs() <= 1, "sent {sent:?}, measured {expected:?}");
    }
    assert!(h.arming().armed(), "a refusal does not disarm");
    assert_eq!(
        h.summary().faults,
        vec!["setpoint refused: StepLimit".to_string()]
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
