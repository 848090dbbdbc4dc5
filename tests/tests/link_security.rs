//! The board link as an attacker on the CT-suite network would try it, against the real
//! `hps-controller` binary with its mock FPGA. Every test asserts that nothing moved
//! that should not have, and that the legitimate host still connects, arms and moves.

use protocol::client::{Client, ClientError, ClientOptions};
use protocol::session::Sealer;
use protocol::{
    FaultCode, HEADER_LEN, MAX_FRAME, Message, NackCode, ParamId, RejectReason, Role, Setpoints,
    State, Status, Units,
};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};
use system_tests::daemon::{
    Daemon, connect, connect_commander, counts_of, key, opts, ramp_joints, scratch, try_connect,
    wait_status, write_key,
};

/// Held by the tests that load the machine for seconds (a 1 kHz status flood) and by those
/// that judge "nothing moved" to a few counts, so that they do not run side by side on a
/// small CI machine.
static QUIET: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn quiet() -> std::sync::MutexGuard<'static, ()> {
    QUIET.lock().unwrap_or_else(|p| p.into_inner())
}

/// The legitimate host: connects as commander, resets a fault if needed, arms, moves a
/// little, and disarms.
fn legit_moves(addr: &str) {
    let mut c = connect_commander(addr);
    let s = c.recv_status().expect("status");
    if s.state == State::Fault {
        c.reset_fault().expect("reset fault");
    }
    c.arm().expect("arm");
    let q = [0.0005, 0.0, 0.01, 0.0, 0.0, 0.0, 0.002];
    ramp_joints(&mut c, [0.0; 7], q, 40);
    let want = counts_of(q);
    let s = wait_status(&mut c, 10, |s| (s.position[0] - want[0]).abs() < 50);
    assert_eq!((s.state, s.fault), (State::Active, FaultCode::None));
    ramp_joints(&mut c, q, [0.0; 7], 40);
    wait_status(&mut c, 10, |s| (0..7).all(|i| s.position[i].abs() < 30));
    c.disarm().expect("disarm");
}

/// Takes the nacks that arrive within a bounded wait for `n` of them.
fn nacks(c: &mut Client, n: usize) -> Vec<NackCode> {
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut codes = Vec::new();
    while codes.len() < n && Instant::now() < deadline {
        c.heartbeat().expect("heartbeat");
        let _ = c.recv_status();
        codes.extend(c.take_nacks().into_iter().map(|x| x.code));
    }
    codes
}

fn at_rest(s: &Status, start: &Status) -> bool {
    (0..8).all(|i| (s.position[i] - start.position[i]).abs() <= 3)
}

/// A TCP connection from another loopback source address (127.0.0.0/8 is all local).
fn connect_from(src: [u8; 4], to: &str) -> TcpStream {
    let to: SocketAddr = to.parse().expect("addr");
    let s = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).expect("sock");
    let from = SocketAddr::from((src, 0));
    s.bind(&from.into()).expect("bind source");
    s.connect(&to.into()).expect("connect");
    s.into()
}

#[test]
fn injected_replayed_and_tampered_frames_end_the_session_without_motion() {
    let _quiet = quiet();
    let dir = scratch("inject");
    let d = Daemon::spawn(&dir, "mock", "", "");
    // A frame sealed in an earlier session, captured on the wire.
    let old = {
        let c = connect(&d.addr, Role::Commander);
        let sp = Setpoints {
            seq: 1,
            host_time_ns: 0,
            units: Units::Counts,
            axis_mask: 0x01,
            values: [2000.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        };
        let f = c.seal_copy(&Message::Setpoints(sp)).expect("frame");
        c.close();
        (f, sp)
    };
    let (captured, sp) = old;
    for attack in ["replay", "relay injection", "tampered"] {
        let mut c = connect_commander(&d.addr);
        c.arm().expect("arm");
        let start = wait_status(&mut c, 3, |s| s.state == State::Enabled);
        let frame = match attack {
            "replay" => captured.clone(),
            // A relay without the key forges a frame with a key of its own.
            "relay injection" => {
                let mut buf = [0u8; MAX_FRAME];
                let mut forger = Sealer::with_key(&[0xA5; 32]);
                let (n, _) = forger
                    .seal(&Message::Setpoints(sp), &mut buf)
                    .expect("seal");
                buf[..n].to_vec()
            }
            _ => {
                let mut f = c.seal_copy(&Message::Setpoints(sp)).expect("frame");
                f[HEADER_LEN + 14] ^= 0x40; // one bit of the first value
                f
            }
        };
        c.send_raw(&frame).expect("send");
        // The board ends the session: the next read fails.
        let deadline = Instant::now() + Duration::from_secs(3);
        let ended = loop {
            match c.recv_frame(Duration::from_millis(200)) {
                Err(ClientError::Closed | ClientError::Io(_)) => break true,
                Err(ClientError::Timeout) | Ok(_) if Instant::now() < deadline => continue,
                _ => break false,
            }
        };
        assert!(ended, "{attack}: the session did not end");
        let mut obs = connect(&d.addr, Role::Observer);
        let s = wait_status(&mut obs, 5, |s| !s.lease_held);
        assert!(at_rest(&s, &start), "{attack}: something moved: {s:?}");
        assert_eq!(s.target, start.target, "{attack}: target changed");
        let s = wait_status(&mut obs, 5, |s| s.state == State::Fault);
        assert_eq!(
            s.fault,
            FaultCode::CommTimeout,
            "{attack}: holds, then faults"
        );
        drop(obs);
        legit_moves(&d.addr);
    }
    let log = d.terminate();
    assert!(log.contains("authentication tag does not verify"), "{log}");
}

/// A relay that flips one bit of the board's stream after the handshake.
#[test]
fn a_tampered_board_frame_ends_the_session_on_the_host() {
    let dir = scratch("tamper-b2h");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("relay");
    let relay = listener.local_addr().expect("addr").to_string();
    let upstream = d.addr.clone();
    std::thread::spawn(move || {
        let (down, _) = listener.accept().expect("accept");
        let up = TcpStream::connect(&upstream).expect("upstream");
        let (mut d2, mut u2) = (down.try_clone().expect("c"), up.try_clone().expect("c"));
        std::thread::spawn(move || {
            let mut b = [0u8; 4096];
            while let Ok(n) = d2.read(&mut b) {
                if n == 0 || u2.write_all(&b[..n]).is_err() {
                    break;
                }
            }
        });
        let (mut up, mut down) = (up, down);
        let mut total = 0usize;
        let mut b = [0u8; 4096];
        while let Ok(n) = up.read(&mut b) {
            if n == 0 {
                break;
            }
            // Past the handshake (Welcome 72 + AuthResult 64 bytes), flip a bit.
            if total < 2000 && total + n >= 2000 {
                b[2000 - total] ^= 0x01;
            }
            total += n;
            if down.write_all(&b[..n]).is_err() {
                break;
            }
        }
    });
    let mut c = connect(&relay, Role::Observer);
    let deadline = Instant::now() + Duration::from_secs(5);
    let err = loop {
        match c.recv_frame(Duration::from_millis(500)) {
            Ok(_) => assert!(Instant::now() < deadline, "the flipped bit was accepted"),
            Err(e) => break e,
        }
    };
    assert!(
        matches!(err, ClientError::Decode(_)),
        "a tampered frame is a decode error: {err}"
    );
    legit_moves(&d.addr);
    d.terminate();
}

#[test]
fn joint_limits_through_coupled_axes_and_huge_steps_are_refused() {
    let dir = scratch("limits");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let mut c = connect(&d.addr, Role::Commander);
    c.arm().expect("arm");
    // The needle joint q7 has its lower limit at 0: move just inside it...
    let near = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.00005];
    ramp_joints(&mut c, [0.0; 7], near, 20);
    assert!(
        nacks(&mut c, 1).is_empty(),
        "the legitimate ramp is accepted"
    );
    let before = wait_status(&mut c, 3, |s| s.state == State::Active);
    // ... then one small step beyond it, in motor counts: every motor stays inside its
    // own soft box (the hull of the joint box), only the coupled joint is out.
    let beyond = counts_of([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.00005]);
    let mut v = [0.0; 8];
    for i in 0..7 {
        v[i] = beyond[i] as f64;
    }
    c.send_setpoints(Units::Counts, 0x7F, v).expect("send");
    // A huge step: axis 0 straight to its soft maximum.
    c.send_counts([3_000_000, 0, 0, 0, 0, 0, 0, 0])
        .expect("send");
    assert_eq!(
        nacks(&mut c, 2),
        vec![NackCode::JointLimit, NackCode::StepLimit]
    );
    let s = c.recv_status().expect("status");
    assert_eq!(
        s.target, before.target,
        "refused setpoints commanded nothing"
    );
    ramp_joints(&mut c, near, [0.0; 7], 20);
    c.disarm().expect("disarm");
    drop(c);
    legit_moves(&d.addr);
    d.terminate();
}

#[test]
fn set_param_cannot_widen_safety_limits() {
    let dir = scratch("setparam");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let mut c = connect(&d.addr, Role::Commander);
    let soft_max = c.get_param(0, ParamId::SoftMax).expect("get");
    for (id, v) in [
        (ParamId::SoftMax, 9e15),
        (ParamId::SoftMin, -9e15),
        (ParamId::VelocityLimit, 1e12),
        (ParamId::AccelerationLimit, 1e15),
        (ParamId::FollowingErrorLimit, 1e300),
        (ParamId::CurrentLimit, 1e9),
        (ParamId::CommTimeout, 10.0),
        (ParamId::CommGrace, 60.0),
        (ParamId::Kp, 1e6),
    ] {
        let r = c.set_param(0, id, v);
        assert!(
            matches!(r, Err(ClientError::Nack(NackCode::BeyondCeiling))),
            "{id:?} = {v}: {r:?}"
        );
    }
    // Narrowing works while disarmed, and is logged; while armed it is refused.
    assert_eq!(
        c.set_param(0, ParamId::SoftMax, soft_max - 1000.0)
            .expect("narrow"),
        soft_max - 1000.0
    );
    c.arm().expect("arm");
    assert!(matches!(
        c.set_param(0, ParamId::VelocityLimit, 1000.0),
        Err(ClientError::Nack(NackCode::InvalidState))
    ));
    assert_eq!(
        c.set_param(0, ParamId::Kp, 0.9).expect("gain while armed"),
        0.9
    );
    c.disarm().expect("disarm");
    drop(c);
    legit_moves(&d.addr);
    let log = d.terminate();
    assert!(
        log.contains(&format!(
            "SetParam SoftMax: axis 0 SoftMax: {soft_max} -> {}",
            soft_max - 1000.0
        )),
        "{log}"
    );
}

#[test]
fn idle_sockets_cannot_exhaust_the_slots() {
    let dir = scratch("slots");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let mut got_in = 0;
    for _round in 0..6 {
        // Eight idle sockets from another address, reopened each round.
        let idle: Vec<TcpStream> = (0..8)
            .map(|_| connect_from([127, 0, 0, 2], &d.addr))
            .collect();
        std::thread::sleep(Duration::from_millis(20));
        if let Ok(c) = try_connect(&d.addr, Role::Observer) {
            got_in += 1;
            c.close();
        }
        drop(idle);
    }
    assert_eq!(got_in, 6, "the legitimate client got in every time");
    legit_moves(&d.addr);
    d.terminate();
}

#[test]
fn a_silent_commander_loses_the_lease_and_a_new_one_takes_over() {
    let dir = scratch("silent");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let mut silent = connect(&d.addr, Role::Commander);
    silent.arm().expect("arm");
    // Then nothing: the socket stays open, no heartbeat, no setpoint.
    let mut obs = connect(&d.addr, Role::Observer);
    let s = wait_status(&mut obs, 10, |s| s.state == State::Fault && !s.lease_held);
    assert_eq!(s.fault, FaultCode::CommTimeout);
    assert_eq!(s.pwm, [0; 8]);
    drop(obs);
    // A new commander takes over, resets the fault explicitly and moves.
    legit_moves(&d.addr);
    drop(silent);
    let log = d.terminate();
    assert!(
        log.contains("communication timeout latched; lease released"),
        "{log}"
    );
}

/// Four keyless addresses each keep a handshake open after its Hello (measured before: 19
/// of 20 legitimate handshakes refused `Busy` while it lasted). A fifth address is
/// refused while they last; the configured host's address still gets in at once.
#[test]
fn half_open_handshakes_do_not_lock_the_host_out() {
    let dir = scratch("halfopen");
    let d = Daemon::spawn(&dir, "mock", "host_address = \"127.0.0.2\"", "");
    let hello = |src: [u8; 4]| {
        let mut s = connect_from(src, &d.addr);
        let mut out = [0u8; MAX_FRAME];
        let (_, n) = protocol::session::HostHandshake::start(
            protocol::Hello {
                version: protocol::PROTOCOL_VERSION,
                role: Role::Commander,
                status_rate_hz: 10,
                client_nonce: [7; protocol::session::NONCE_LEN],
            },
            &mut out,
        )
        .expect("hello");
        s.write_all(&out[..n]).expect("send hello");
        s
    };
    let held: Vec<TcpStream> = (10..14).map(|i| hello([127, 0, 0, i])).collect();
    // Time for the board to read the four Hellos (well inside its 500 ms deadline).
    std::thread::sleep(Duration::from_millis(150));
    // Another address finds the pool full of handshakes past their Hello.
    let other = connect_from([127, 0, 0, 20], &d.addr);
    let r = Client::handshake(
        other,
        &key(),
        opts(Role::Observer),
        protocol::PROTOCOL_VERSION,
    );
    assert!(
        r.is_err(),
        "a fifth address is refused while the pool is full"
    );
    // The configured host: the oldest half-open handshake makes room.
    let host = connect_from([127, 0, 0, 2], &d.addr);
    let c = Client::handshake(
        host,
        &key(),
        opts(Role::Commander),
        protocol::PROTOCOL_VERSION,
    )
    .expect("the configured host gets in during the attack");
    assert_eq!(c.role(), Role::Commander);
    drop(c);
    drop(held);
    legit_moves(&d.addr);
}

/// An on-path relay without the key drops a frame (measured before: it dropped a
/// Setpoints and the Disarm and forwarded the heartbeats; 1.5 s later the robot was still
/// Active, 57 014 counts past the commanded stop). The counters of the reliable stream are
/// consecutive: the next frame shows the gap, the board ends the session, the loop holds
/// and faults, and the host's next read fails.
#[test]
fn a_dropped_frame_ends_the_session_and_the_robot_holds() {
    let dir = scratch("gap");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let mut c = connect_commander(&d.addr);
    c.arm().expect("arm");
    let start = wait_status(&mut c, 3, |s| s.state == State::Enabled);
    c.send_counts(start.position).expect("setpoint");
    // The Disarm the relay drops, then heartbeats it forwards.
    c.skip_counter().expect("dropped frame");
    let t0 = Instant::now();
    let mut ended = false;
    while t0.elapsed() < Duration::from_secs(3) {
        if c.heartbeat().is_err() {
            ended = true;
            break;
        }
        if let Err(ClientError::Closed | ClientError::Io(_)) =
            c.recv_frame(Duration::from_millis(20))
        {
            ended = true;
            break;
        }
    }
    assert!(ended, "the host noticed the session end");
    let mut obs = connect(&d.addr, Role::Observer);
    let s = wait_status(&mut obs, 5, |s| s.state == State::Fault);
    assert_eq!(s.fault, FaultCode::CommTimeout, "held, then faulted");
    assert!(!s.lease_held);
    assert!(at_rest(&s, &start), "nothing moved: {s:?}");
    assert_eq!(s.pwm, [0; 8]);
    drop(obs);
    drop(c);
    legit_moves(&d.addr);
    let log = d.terminate();
    assert!(log.contains("frames were dropped on the way"), "{log}");
}

/// A commander that keeps sending setpoints and never reads (measured before: the board's
/// send queue grew to 3 MB in 9 s, and after the fault the lease stayed held until the
/// kernel's TCP timeout, 2.2 s, because the session waited for room to queue an ack):
/// once its replies back up its session ends and the lease is free, the robot holds, and
/// the legitimate host takes over.
#[test]
fn a_commander_that_does_not_read_loses_the_lease() {
    let _quiet = quiet();
    let dir = scratch("frozen");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let mut frozen = Client::connect(
        &d.addr,
        &key(),
        ClientOptions {
            status_rate_hz: 1000,
            ..opts(Role::Commander)
        },
    )
    .expect("connect");
    assert_eq!(frozen.role(), Role::Commander);
    frozen.arm().expect("arm");
    let here = frozen.recv_status().expect("status").position;
    let mut obs = connect(&d.addr, Role::Observer);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop2 = stop.clone();
    let t0 = Instant::now();
    let sender = std::thread::spawn(move || {
        // Setpoints that hold the arm where it is, at the loop's rate; nothing is read.
        while !stop2.load(std::sync::atomic::Ordering::Relaxed)
            && t0.elapsed() < Duration::from_secs(60)
        {
            if frozen.send_counts(here).is_err() {
                break;
            }
            std::thread::sleep(Duration::from_micros(2500));
        }
    });
    let s = wait_status(&mut obs, 60, |s| !s.lease_held);
    let released = t0.elapsed();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    sender.join().expect("sender");
    for (i, (p, h)) in s.position.iter().zip(here).enumerate().take(7) {
        assert!((p - h).abs() <= 30, "axis {i} moved from {h} to {p}");
    }
    eprintln!(
        "lease released {:.1} s after the flood began",
        released.as_secs_f64()
    );
    drop(obs);
    legit_moves(&d.addr);
    let log = d.terminate();
    assert!(
        log.contains("session ended: the peer does not read"),
        "{log}"
    );
}

/// A key holder reconnecting as an observer as fast as it can (measured before: 2 940
/// reconnects logged 947 lines a second): its events are summarised like an outsider's,
/// one line per kind and second plus a count.
#[test]
fn a_key_holders_reconnects_are_logged_as_summaries() {
    let dir = scratch("reconnects");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let t0 = Instant::now();
    let mut n = 0;
    while n < 300 && t0.elapsed() < Duration::from_secs(20) {
        drop(connect(&d.addr, Role::Observer));
        n += 1;
    }
    let secs = t0.elapsed().as_secs() + 2;
    legit_moves(&d.addr);
    let log = d.terminate();
    let lines = log.matches("authenticated as Observer").count();
    assert!(
        lines <= 2 * secs as usize + 2,
        "{lines} lines for {n} reconnects in {secs} s:\n{log}"
    );
    assert!(
        log.contains("authenticated as Observer: ") && log.contains("more in the last second"),
        "{log}"
    );
}

#[test]
fn floods_are_logged_as_summaries() {
    let dir = scratch("flood");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let _commander = connect(&d.addr, Role::Commander);
    let mut flooder = connect(&d.addr, Role::Observer);
    let t0 = Instant::now();
    // 5 000 commands without the lease, none of the nacks read: the board answers until
    // its reply queue stays full, then ends the session of a peer that does not read.
    let mut sent = 0;
    for _ in 0..5000 {
        if let Err(e) = flooder.send_counts([1000; 8]) {
            eprintln!("flood ended after {sent}: {e}");
            break;
        }
        sent += 1;
    }
    assert!(
        sent > 16,
        "{sent} commands before the board ended the flood"
    );
    drop(flooder);
    // The observer of the end connects before the garbage below (which may put this
    // address in the handshake back-off).
    let mut obs = connect(&d.addr, Role::Observer);
    // Garbage connections too.
    for _ in 0..50 {
        if let Ok(mut s) = TcpStream::connect(&d.addr) {
            let _ = s.write_all(&[0x55; 64]);
        }
    }
    let secs = t0.elapsed().as_secs() + 2;
    drop(_commander);
    wait_status(&mut obs, 5, |s| !s.lease_held);
    drop(obs);
    legit_moves(&d.addr);
    let log = d.terminate();
    let refused = log.matches("command refused (no lease)").count();
    let garbage = log.matches("bad first frame").count();
    assert!(
        refused <= 2 * secs as usize + 2 && garbage <= 2 * secs as usize + 2,
        "{refused} + {garbage} lines in {secs} s:\n{log}"
    );
    assert!(log.contains("more in the last second"), "summaries: {log}");
}

#[test]
fn key_files_readable_by_others_and_short_keys_are_refused() {
    let dir = scratch("keys");
    let key = write_key(&dir, 0o644);
    let e = Daemon::spawn_with(&dir, "mock", &key, "", "")
        .err()
        .expect("refused");
    assert!(e.contains(&format!("chmod 600 {}", key.display())), "{e}");
    std::fs::write(&key, "00112233445566778899aabbccddeeff").expect("short key");
    std::fs::set_permissions(&key, std::os::unix::fs::PermissionsExt::from_mode(0o600))
        .expect("chmod");
    let e = Daemon::spawn_with(&dir, "mock", &key, "", "")
        .err()
        .expect("refused");
    assert!(e.contains("too short"), "{e}");
    let key = write_key(&dir, 0o600);
    let d = Daemon::spawn_with(&dir, "mock", &key, "", "").expect("0600 accepted");
    legit_moves(&d.addr);
    d.terminate();
}

#[test]
fn failed_authentications_back_off_per_address_and_old_peers_get_a_clear_refusal() {
    let dir = scratch("backoff");
    let d = Daemon::spawn(&dir, "mock", "auth_backoff_base_ms = 5000", "");
    let wrong = [0x11u8; 32];
    let attempt = || {
        let s = connect_from([127, 0, 0, 3], &d.addr);
        Client::handshake(s, &wrong, opts(Role::Commander), protocol::PROTOCOL_VERSION).err()
    };
    assert!(matches!(attempt(), Some(ClientError::AuthFailed)));
    assert!(matches!(
        attempt(),
        Some(ClientError::Rejected {
            reason: RejectReason::Backoff,
            ..
        })
    ));
    // A 1.x host's Hello gets a 1.x Reject it can read.
    let mut s = TcpStream::connect(&d.addr).expect("tcp");
    let mut hello = vec![b'C', b'T', 1, 0x01, 1, 0, 0, 0, 23, 0];
    hello.extend_from_slice(&[0; 27]);
    s.write_all(&hello).expect("send");
    let mut got = Vec::new();
    let _ = s.read_to_end(&mut got);
    assert_eq!(
        got,
        protocol::encode_legacy_reject(protocol::PROTOCOL_VERSION)
    );
    // The legitimate host, from its own address, is not affected.
    legit_moves(&d.addr);
    let _ = key();
    d.terminate();
}

#[test]
fn shutdown_sends_a_final_status_and_a_real_time_panic_exits_non_zero() {
    let dir = scratch("shutdown");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let mut obs = connect(&d.addr, Role::Observer);
    let _ = obs.recv_status().expect("status");
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(d.pid() as libc::pid_t, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(5);
    let last = loop {
        match obs.recv_frame(Duration::from_millis(500)) {
            Ok(f) => {
                if let Message::Status(s) = f.message
                    && s.fault == FaultCode::Shutdown
                {
                    break s;
                }
                assert!(Instant::now() < deadline, "no final status");
            }
            Err(e) => panic!("closed without a final status: {e}"),
        }
    };
    assert_eq!((last.state, last.pwm), (State::Fault, [0; 8]));
    let (status, _) = d.wait_exit(10);
    assert!(status.success());

    let dir = scratch("panic");
    let d = Daemon::spawn(&dir, "mock", "", "panic_after_ms = 1500.0\n");
    let mut c = connect(&d.addr, Role::Commander);
    c.arm().expect("arm");
    let (status, log) = d.wait_exit(20);
    assert_eq!(status.code(), Some(70), "{log}");
    assert!(log.contains("PWM cut"), "{log}");
}
