//! The server in-process on the simulated board (real time, loopback).

use crate::{KEY_HEX, key};
use hps_controller::config::Config;

fn sim_config() -> Config {
    let mut c = Config::simulation();
    c.server.key_hex = Some(KEY_HEX.into());
    c
}
use hps_controller::daemon::{DaemonHandle, SimBoard, start_sim};
use protocol::client::{Client, ClientError, ClientOptions};
use protocol::{
    CRC_LEN, FaultCode, HEADER_LEN, MAX_FRAME, Message, NackCode, PROTOCOL_VERSION, RejectReason,
    Role, Setpoints, State, Units, Version, encode_frame,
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
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        if c.role() == Role::Commander {
            c.heartbeat().expect("heartbeat");
        }
        let s = c.recv_status().expect("status");
        if pred(&s) {
            return s;
        }
        assert!(
            Instant::now() < deadline,
            "condition not reached; last status {s:?}"
        );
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
    c.send_setpoints(Units::Joint, 0xFF, q).expect("setpoints");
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
        b"not the right key at all",
        opts(Role::Commander),
    )
    .err();
    assert!(matches!(e, Some(ClientError::AuthFailed)), "{e:?}");
    let stream = TcpStream::connect(d.local_addr()).expect("tcp");
    let e = Client::handshake(
        stream,
        &key(),
        opts(Role::Commander),
        Version { major: 2, minor: 0 },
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
fn unauthenticated_commands_are_refused_and_counted() {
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
        client_nonce: [1; 16],
    };
    let n = encode_frame(1, &Message::Hello(hello), &mut buf).expect("encode");
    s.write_all(&buf[..n]).expect("send");
    let mut rx = vec![0u8; 4096];
    let mut have = 0;
    let mut frames = Vec::new();
    let n = encode_frame(2, &Message::Arm, &mut buf).expect("encode");
    s.write_all(&buf[..n]).expect("send arm");
    while frames.len() < 2 {
        let k = s.read(&mut rx[have..]).expect("read");
        assert!(k > 0, "closed early");
        have += k;
        while let Ok((f, used)) = protocol::decode_frame(&rx[..have]) {
            frames.push(f.message);
            rx.copy_within(used..have, 0);
            have -= used;
        }
    }
    assert!(matches!(frames[0], Message::Welcome(_)));
    match frames[1] {
        Message::Nack(n) => assert_eq!((n.request_seq, n.code), (2, NackCode::NotAuthenticated)),
        ref other => panic!("expected a Nack, got {other:?}"),
    }
    assert_eq!(
        d.server()
            .counters
            .unauthenticated_commands
            .load(std::sync::atomic::Ordering::Relaxed),
        1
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

fn reseal(f: &mut [u8]) {
    let n = f.len() - CRC_LEN;
    let crc = crc32fast_hash(&f[..n]);
    f[n..].copy_from_slice(&crc.to_le_bytes());
}

/// CRC-32 (IEEE), bitwise; avoids a dev-dependency for one use.
fn crc32fast_hash(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

#[test]
fn malformed_nan_and_out_of_range_setpoints_are_refused_without_motion() {
    let d = daemon();
    let mut c = Client::connect(d.local_addr(), &key(), opts(Role::Commander)).expect("connect");
    c.arm().expect("arm");
    let start = wait_status(&mut c, 2, |s| s.state == State::Enabled);
    let mut buf = [0u8; MAX_FRAME];
    let sp = Setpoints {
        seq: 1,
        host_time_ns: 0,
        units: Units::Counts,
        axis_mask: 0xFF,
        values: [0.0; 8],
    };
    let n = encode_frame(77, &Message::Setpoints(sp), &mut buf).expect("encode");
    // NaN in a setpoint (the client refuses to encode it, so patch the bytes).
    let mut f = buf[..n].to_vec();
    f[HEADER_LEN + 14..HEADER_LEN + 22].copy_from_slice(&f64::NAN.to_le_bytes());
    reseal(&mut f);
    c.send_raw(&f).expect("send NaN");
    // Undefined units byte.
    let mut g = buf[..n].to_vec();
    g[HEADER_LEN + 12] = 9;
    reseal(&mut g);
    c.send_raw(&g).expect("send bad enum");
    // Beyond the soft limit of axis 0.
    c.send_counts([100_000_000, 0, 0, 0, 0, 0, 0, 0])
        .expect("send out of range");
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut codes = Vec::new();
    while codes.len() < 3 && Instant::now() < deadline {
        let _ = c.recv_status();
        codes.extend(c.take_nacks().into_iter().map(|n| n.code));
    }
    assert_eq!(
        codes,
        vec![
            NackCode::Malformed,
            NackCode::Malformed,
            NackCode::OutOfRange
        ]
    );
    let s = c.recv_status().expect("status");
    assert_eq!(s.state, State::Enabled, "still holding, never activated");
    assert_eq!(s.target, start.target);
    for i in 0..8 {
        assert!(
            (s.position[i] - start.position[i]).abs() <= 2,
            "no motion on axis {i}"
        );
    }
    // A framing error (bad CRC) ends the session; the lease is released and the board
    // holds, then disables.
    let mut h = buf[..n].to_vec();
    let last = h.len() - 1;
    h[last] ^= 0xFF;
    c.send_raw(&h).expect("send bad crc");
    let mut obs = Client::connect(d.local_addr(), &key(), opts(Role::Observer)).expect("observer");
    let s = wait_status(&mut obs, 5, |s| s.state == State::Fault);
    assert_eq!(s.fault, FaultCode::CommTimeout);
    assert!(!s.lease_held);
    assert_eq!(s.pwm, [0; 8]);
    assert!(
        d.server()
            .counters
            .malformed_frames
            .load(std::sync::atomic::Ordering::Relaxed)
            >= 3
    );
}

#[test]
fn dropped_commander_link_ends_disabled_with_zero_pwm() {
    let d = daemon();
    let mut c = Client::connect(d.local_addr(), &key(), opts(Role::Commander)).expect("connect");
    c.arm().expect("arm");
    c.send_counts([20_000, 20_000, 20_000, 20_000, 20_000, 20_000, 20_000, 0])
        .expect("move");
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
