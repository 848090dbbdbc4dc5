//! The server in-process on the simulated board (real time, loopback).

use crate::key;
use hps_controller::config::Config;

fn sim_config() -> Config {
    Config::simulation()
}
use hps_controller::daemon::{DaemonHandle, SimBoard, start_sim};
use protocol::client::{Client, ClientError, ClientOptions};
use protocol::{
    FaultCode, HEADER_LEN, MAX_FRAME, Message, NackCode, PROTOCOL_VERSION, RejectReason, Role,
    Setpoints, State, Units, Version, encode_plain,
};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// One daemon at a time: they run in real time on a shared 2-core machine.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

struct Daemon {
    d: Option<DaemonHandle<SimBoard>>,
    _g: std::sync::MutexGuard<'static, ()>,
}

impl std::ops::Deref for Daemon {
    type Target = DaemonHandle<SimBoard>;
    fn deref(&self) -> &Self::Target {
        self.d.as_ref().expect("running")
    }
}

impl Daemon {
    fn shutdown(mut self) -> Option<hps_controller::rt::LoopExit<SimBoard>> {
        self.d.take().and_then(|d| d.shutdown())
    }
}

fn daemon() -> Daemon {
    let g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    // Real time on a loaded, shared machine (debug build, other tests in parallel):
    // scheduling hiccups must not latch overrun or watchdog faults here; those are
    // tested in simulated time.
    let mut cfg = sim_config();
    // The test threads themselves may be descheduled for tens of ms.
    cfg.control.comm_timeout_ms = 200.0;
    // Back-off after a failed authentication is tested against the binary
    // (tests/tests/link_security.rs); here it would only delay the next test client.
    cfg.server.auth_backoff_base_ms = 1;
    cfg.server.auth_backoff_max_ms = 1;
    let d = start_sim(&cfg, &key(), "127.0.0.1:0").expect("daemon starts");
    Daemon { d: Some(d), _g: g }
}

fn opts(role: Role) -> ClientOptions {
    ClientOptions {
        role,
        status_rate_hz: 100,
        timeout: Duration::from_secs(3),
    }
}

/// Waits (real time, bounded) for a status satisfying `pred`; a commander keeps the
/// communication watchdog alive meanwhile.
fn wait_status(
    c: &mut Client,
    secs: u64,
    mut pred: impl FnMut(&protocol::Status) -> bool,
) -> protocol::Status {
    match c
        .wait_status(Duration::from_secs(secs), &mut pred)
        .expect("status")
    {
        Some(s) => s,
        None => panic!(
            "condition not reached in {secs} s; last status {:?}",
            c.latest_status()
        ),
    }
}

/// Moves from `from` to `to` in small steps (the board refuses larger ones), one
/// setpoint every 2 ms.
fn ramp(c: &mut Client, units: Units, from: [f64; 8], to: [f64; 8], steps: usize) {
    for k in 1..=steps {
        let f = k as f64 / steps as f64;
        let v: [f64; 8] = core::array::from_fn(|i| from[i] + f * (to[i] - from[i]));
        c.send_setpoints(units, 0xFF, v).expect("setpoints");
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn commander_arms_moves_in_joint_units_and_disarms() {
    let d = daemon();
    let mut c = Client::connect(d.local_addr(), &key(), opts(Role::Commander)).expect("connect");
    assert_eq!(c.role(), Role::Commander);
    assert_eq!(c.welcome().enabled_mask, 0x7F);
    c.arm().expect("arm");
    // q1 = 5 mm, q4 = 0.05 rad: converted to motor counts on the board.
    let mut q = [0.0; 8];
    q[0] = 0.005;
    q[3] = 0.05;
    ramp(&mut c, Units::Joint, [0.0; 8], q, 150);
    let expected = kinematics::mixing::counts_from_joints(
        &kinematics::RobotModel::paper(),
        &kinematics::JointVector::from_fn(|i, _| q[i]),
    )
    .expect("counts");
    let s = wait_status(&mut c, 5, |s| {
        s.target[0] == expected[0]
            && (s.position[0] - expected[0]).abs() < 50
            && (s.position[3] - expected[3]).abs() < 50
    });
    assert_eq!(s.state, State::Active);
    assert_eq!(
        s.target[4], expected[4],
        "coupled arm axes follow the mixing matrix"
    );
    assert!(c.take_nacks().is_empty());
    assert_eq!(c.get_param(0, protocol::ParamId::Kp).expect("kp"), 1.0);
    assert_eq!(
        c.set_param(0, protocol::ParamId::Kp, 0.9).expect("set kp"),
        0.9
    );
    assert!(matches!(
        c.set_param(0, protocol::ParamId::Kp, -1.0),
        Err(ClientError::Nack(NackCode::InvalidValue))
    ));
    c.disarm().expect("disarm");
    let s = wait_status(&mut c, 2, |s| s.state == State::Disabled);
    assert!(!s.outputs_enabled);
    assert_eq!(s.pwm, [0; 8]);
    c.close();
    let exit = d.shutdown().expect("clean shutdown");
    assert!(!exit.last.running);
    assert_eq!(exit.last.status.pwm, [0; 8]);
}

#[test]
fn wrong_key_and_wrong_version_are_refused() {
    let d = daemon();
    let e = Client::connect(
        d.local_addr(),
        b"not the right key, though 32 long",
        opts(Role::Commander),
    )
    .err();
    assert!(matches!(e, Some(ClientError::AuthFailed)), "{e:?}");
    std::thread::sleep(Duration::from_millis(5));
    let stream = TcpStream::connect(d.local_addr()).expect("tcp");
    let e = Client::handshake(
        stream,
        &key(),
        opts(Role::Commander),
        Version { major: 1, minor: 0 },
    )
    .err();
    match e {
        Some(ClientError::Rejected {
            reason,
            board_version,
        }) => {
            assert_eq!(reason, RejectReason::VersionMismatch);
            assert_eq!(board_version, PROTOCOL_VERSION);
        }
        other => panic!("expected a version rejection, got {other:?}"),
    }
    assert_eq!(
        d.server()
            .counters
            .auth_failures
            .load(std::sync::atomic::Ordering::Relaxed),
        1
    );
    // The failed attempt did not take the lease: a good client gets it.
    let c = Client::connect(d.local_addr(), &key(), opts(Role::Commander)).expect("connect");
    assert_eq!(c.role(), Role::Commander);
}

#[test]
fn a_session_message_before_authentication_ends_the_handshake() {
    use std::io::{Read, Write};
    let d = daemon();
    let mut s = TcpStream::connect(d.local_addr()).expect("tcp");
    s.set_read_timeout(Some(Duration::from_secs(3)))
        .expect("timeout");
    let mut buf = [0u8; MAX_FRAME];
    let hello = protocol::Hello {
        version: PROTOCOL_VERSION,
        role: Role::Commander,
        status_rate_hz: 0,
        client_nonce: [1; 32],
    };
    let n = encode_plain(&Message::Hello(hello), &mut buf).expect("encode");
    s.write_all(&buf[..n]).expect("send");
    // An Arm in a plain frame with a valid checksum: what a relay without the key can
    // produce. It can be neither encoded nor accepted.
    let mut arm = buf[..n].to_vec();
    arm[3] = protocol::MsgType::Arm.as_u8();
    arm.truncate(HEADER_LEN);
    arm[12..14].copy_from_slice(&0u16.to_le_bytes());
    arm.extend_from_slice(&[0u8; protocol::TAG_LEN]);
    s.write_all(&arm).expect("send arm");
    let mut rx = Vec::new();
    let mut tmp = [0u8; 4096];
    loop {
        match s.read(&mut tmp) {
            Ok(0) => break,
            Ok(k) => rx.extend_from_slice(&tmp[..k]),
            Err(e) => panic!("the board did not close the connection: {e}"),
        }
    }
    let (first, _) = protocol::decode_plain(&rx).expect("a Welcome");
    assert!(matches!(first.message, Message::Welcome(_)));
    // The server counts the failure right after closing: wait for it (bounded).
    let deadline = Instant::now() + Duration::from_secs(2);
    let counted = || {
        d.server()
            .counters
            .handshake_failures
            .load(std::sync::atomic::Ordering::Relaxed)
    };
    while counted() == 0 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(counted(), 1);
    assert_eq!(
        d.server()
            .counters
            .auth_failures
            .load(std::sync::atomic::Ordering::Relaxed),
        0,
        "a protocol violation is not a failed authentication"
    );
    assert_eq!(d.status().status.state, State::Disabled, "no motion");
}

#[test]
fn second_client_only_observes() {
    let d = daemon();
    let mut c1 = Client::connect(d.local_addr(), &key(), opts(Role::Commander)).expect("c1");
    let mut c2 = Client::connect(d.local_addr(), &key(), opts(Role::Commander)).expect("c2");
    assert_eq!((c1.role(), c2.role()), (Role::Commander, Role::Observer));
    assert!(matches!(
        c2.arm(),
        Err(ClientError::Nack(NackCode::NotLeaseHolder))
    ));
    c2.send_counts([1000; 8]).expect("send");
    c1.arm().expect("c1 arms");
    let s = wait_status(&mut c2, 2, |s| s.state == State::Enabled);
    assert!(s.lease_held);
    let nacks = {
        let _ = c2.recv_status();
        c2.take_nacks()
    };
    assert!(
        nacks.iter().any(|n| n.code == NackCode::NotLeaseHolder),
        "{nacks:?}"
    );
    assert_eq!(
        s.target[0], s.position[0],
        "the observer's setpoints were ignored"
    );
    assert!(
        d.server()
            .counters
            .observer_commands
            .load(std::sync::atomic::Ordering::Relaxed)
            >= 2
    );
}

#[test]
fn out_of_range_setpoints_are_refused_and_a_nan_ends_the_session_without_motion() {
    let d = daemon();
    let mut c = Client::connect(d.local_addr(), &key(), opts(Role::Commander)).expect("connect");
    c.arm().expect("arm");
    let start = wait_status(&mut c, 2, |s| s.state == State::Enabled);
    // Beyond the soft limit of axis 0, and a huge step.
    c.send_counts([100_000_000, 0, 0, 0, 0, 0, 0, 0])
        .expect("send out of range");
    c.send_counts([start.position[0] + 500_000, 0, 0, 0, 0, 0, 0, 0])
        .expect("send huge step");
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut codes = Vec::new();
    while codes.len() < 2 && Instant::now() < deadline {
        c.heartbeat().expect("heartbeat");
        let _ = c.recv_status();
        codes.extend(c.take_nacks().into_iter().map(|n| n.code));
    }
    assert_eq!(codes, vec![NackCode::OutOfRange, NackCode::StepLimit]);
    let s = c.recv_status().expect("status");
    assert_eq!(s.state, State::Enabled, "still holding, never activated");
    assert_eq!(s.target, start.target);
    for i in 0..8 {
        assert!(
            (s.position[i] - start.position[i]).abs() <= 2,
            "no motion on axis {i}"
        );
    }
    // A NaN behind a valid tag (only a key holder can send it): the frame is refused,
    // the session ends, the lease is released and the board holds, then disables.
    let sp = Setpoints {
        seq: 1,
        host_time_ns: 0,
        units: Units::Counts,
        axis_mask: 0xFF,
        values: [0.0; 8],
    };
    let mut f = c.seal_copy(&Message::Setpoints(sp)).expect("frame");
    f[HEADER_LEN + 14..HEADER_LEN + 22].copy_from_slice(&f64::NAN.to_le_bytes());
    c.send_sealed_raw(&mut f).expect("send NaN");
    let mut obs = Client::connect(d.local_addr(), &key(), opts(Role::Observer)).expect("observer");
    let s = wait_status(&mut obs, 5, |s| s.state == State::Fault);
    assert_eq!(s.fault, FaultCode::CommTimeout);
    assert!(!s.lease_held);
    assert_eq!(s.pwm, [0; 8]);
    assert!(
        d.server()
            .counters
            .bad_frames
            .load(std::sync::atomic::Ordering::Relaxed)
            >= 1
    );
}

#[test]
fn dropped_commander_link_ends_disabled_with_zero_pwm() {
    let d = daemon();
    let mut c = Client::connect(d.local_addr(), &key(), opts(Role::Commander)).expect("connect");
    c.arm().expect("arm");
    let goal = [0.002, -0.002, 0.02, 0.02, -0.02, 0.02, 0.002, 0.0];
    ramp(&mut c, Units::Joint, [0.0; 8], goal, 100);
    let _ = wait_status(&mut c, 3, |s| s.position[0] > 5_000);
    let dropped = Instant::now();
    drop(c); // no disarm, no goodbye
    let mut obs = Client::connect(d.local_addr(), &key(), opts(Role::Observer)).expect("observer");
    let s = wait_status(&mut obs, 5, |s| s.state == State::Fault);
    assert_eq!(s.fault, FaultCode::CommTimeout);
    assert!(!s.outputs_enabled && s.pwm == [0; 8]);
    assert!(
        dropped.elapsed() >= Duration::from_millis(400),
        "the grace period was honoured"
    );
    let o = d.mock().expect("sim").observe();
    assert!(
        !o.powered && o.pwm == [0; 8],
        "the simulated H-bridges are off"
    );
    for i in 0..7 {
        assert!(
            (o.true_counts[i] - s.position[i]).abs() <= 5,
            "axis {i} position survived"
        );
    }
}

#[test]
fn require_homing_refuses_setpoints_of_unhomed_axes() {
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut cfg = sim_config();
    cfg.control.comm_timeout_ms = 200.0;
    cfg.control.require_homing = true;
    let d = start_sim(&cfg, &key(), "127.0.0.1:0").expect("daemon starts");
    let mut c = Client::connect(d.local_addr(), &key(), opts(Role::Commander)).expect("connect");
    c.arm().expect("arm");
    c.send_counts([1000, 0, 0, 0, 0, 0, 0, 0]).expect("send");
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut codes = Vec::new();
    while codes.is_empty() && Instant::now() < deadline {
        c.heartbeat().expect("heartbeat");
        let _ = c.recv_status();
        codes.extend(c.take_nacks().into_iter().map(|n| n.code));
    }
    assert_eq!(codes, vec![NackCode::NotHomed]);
    let s = c.recv_status().expect("status");
    assert_eq!((s.state, s.target[0]), (State::Enabled, 0), "not followed");
}

#[test]
fn sessions_beyond_the_limit_are_rejected_with_a_reason() {
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut cfg = sim_config();
    cfg.server.max_clients = 1;
    let d = start_sim(&cfg, &key(), "127.0.0.1:0").expect("daemon starts");
    let _c1 = Client::connect(d.local_addr(), &key(), opts(Role::Observer)).expect("first");
    match Client::connect(d.local_addr(), &key(), opts(Role::Observer)) {
        Err(ClientError::Rejected { reason, .. }) => {
            assert_eq!(reason, RejectReason::TooManyClients)
        }
        Err(e) => panic!("expected TooManyClients, got {e}"),
        Ok(_) => panic!("a second session was accepted"),
    }
}

/// The board answers every accepted setpoint with an Ack of its frame at once, without a
/// status stream (rate 0) to carry `last_setpoint_seq`; a refused one gets a Nack only.
#[test]
fn accepted_setpoints_are_acked_at_once_refused_ones_nacked() {
    let d = daemon();
    let mut o = opts(Role::Commander);
    o.status_rate_hz = 0;
    let mut c = Client::connect(d.local_addr(), &key(), o).expect("connect");
    c.arm().expect("arm");
    assert_eq!(c.setpoint_acked(), None);
    for k in 1..=20 {
        let mut q = [0.0; 8];
        q[0] = 1e-5 * k as f64;
        c.send_setpoints(Units::Joint, 0xFF, q).expect("setpoints");
        let frame = c.last_setpoint_frame();
        let f = c.recv_frame(Duration::from_secs(3)).expect("an answer");
        match f.message {
            Message::Ack(a) => {
                assert_eq!(a.request_seq, frame, "the ack names the setpoint's frame");
                assert_eq!(a.request, protocol::MsgType::Setpoints);
            }
            other => panic!("setpoint {k}: expected its Ack, got {other:?}"),
        }
        assert_eq!(c.setpoint_acked(), Some(frame));
    }
    // A step far beyond the step limit: a Nack, and the ack mark stays where it was.
    let acked = c.setpoint_acked();
    let mut far = [0.0; 8];
    far[0] = 0.05;
    c.send_setpoints(Units::Joint, 0xFF, far)
        .expect("setpoints");
    let f = c.recv_frame(Duration::from_secs(3)).expect("an answer");
    assert!(
        matches!(f.message, Message::Nack(n) if n.code == NackCode::StepLimit),
        "got {:?}",
        f.message
    );
    assert_eq!(c.setpoint_acked(), acked);
    c.disarm().expect("disarm");
    c.close();
    d.shutdown();
}
