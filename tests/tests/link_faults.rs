//! Network faults between the host and the real `hps-controller` (mock FPGA), through a
//! proxy in the test: a partition (the proxy stops forwarding, the sockets stay open) and
//! frame loss (30 % of the host's sealed frames dropped). For each, the time from the
//! fault to the board's safe state (fault latched, PWM zero, outputs off), seen by an
//! observer connected directly; the legitimate host takes over afterwards. The figures go
//! to docs/CONTROLLER.md ("Fault injection").

use protocol::client::{Client, ClientError};
use protocol::{FaultCode, HEADER_LEN, Role, State, parse_header};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};
use system_tests::daemon::{Daemon, connect, key, opts, scratch, wait_status};

/// What the proxy does to the host's frames.
struct Faults {
    /// Forward nothing in either direction (the sockets stay open).
    partition: AtomicBool,
    /// Drop this share (per mille) of the host's sealed frames.
    loss_per_mille: AtomicU64,
    /// Frames dropped so far.
    dropped: AtomicU64,
}

/// A proxy for one connection to `target`: returns its address and the fault switches.
fn proxy(target: &str) -> (String, Arc<Faults>) {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = listener.local_addr().expect("addr").to_string();
    let faults = Arc::new(Faults {
        partition: AtomicBool::new(false),
        loss_per_mille: AtomicU64::new(0),
        dropped: AtomicU64::new(0),
    });
    let f = faults.clone();
    let target = target.to_string();
    std::thread::spawn(move || {
        let Ok((host, _)) = listener.accept() else {
            return;
        };
        let board = TcpStream::connect(&target).expect("board");
        let (h2, b2) = (
            host.try_clone().expect("clone"),
            board.try_clone().expect("clone"),
        );
        let fb = f.clone();
        // Board -> host: bytes as they come, unless partitioned.
        std::thread::spawn(move || pipe_raw(b2, h2, &fb));
        // Host -> board: frame by frame, some sealed ones dropped.
        pipe_frames(host, board, &f);
    });
    (addr, faults)
}

fn pipe_raw(mut from: TcpStream, mut to: TcpStream, f: &Faults) {
    let mut buf = [0u8; 4096];
    while let Ok(n) = from.read(&mut buf) {
        if n == 0 {
            break;
        }
        while f.partition.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(1));
        }
        if to.write_all(&buf[..n]).is_err() {
            break;
        }
    }
}

fn pipe_frames(mut from: TcpStream, mut to: TcpStream, f: &Faults) {
    let mut rx: Vec<u8> = Vec::new();
    let mut buf = [0u8; 4096];
    // A fixed pseudo-random sequence: the run is reproducible.
    let mut rng = 0x2545_f491_4f6c_dd1d_u64;
    while let Ok(n) = from.read(&mut buf) {
        if n == 0 {
            break;
        }
        rx.extend_from_slice(&buf[..n]);
        while rx.len() >= HEADER_LEN {
            let Ok(h) = parse_header(&rx) else { return };
            if rx.len() < h.frame_len {
                break;
            }
            let frame: Vec<u8> = rx.drain(..h.frame_len).collect();
            while f.partition.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(1));
            }
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            if h.counter > 0 && rng % 1000 < f.loss_per_mille.load(Ordering::Relaxed) {
                f.dropped.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            if to.write_all(&frame).is_err() {
                return;
            }
        }
    }
}

/// A commander through the proxy, armed and holding a setpoint stream; `fault` is
/// switched on after a second of normal operation. Returns the time from the fault to
/// the safe state, as the observer sees it, and the status then.
fn fault_then_safe(name: &str, fault: impl FnOnce(&Faults)) -> (Duration, protocol::Status) {
    let dir = scratch(name);
    let d = Daemon::spawn(&dir, "mock", "", "");
    let (addr, faults) = proxy(&d.addr);
    let mut c = Client::connect(&addr, &key(), opts(Role::Commander)).expect("through the proxy");
    assert_eq!(c.role(), Role::Commander);
    c.arm().expect("arm");
    let here = c.recv_status().expect("status").position;
    let mut obs = connect(&d.addr, Role::Observer);
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let sender = std::thread::spawn(move || {
        // The host's loop: a setpoint every 2.5 ms, reading what arrived meanwhile.
        let mut next = Instant::now();
        while !stop2.load(Ordering::Relaxed) {
            if c.send_counts(here).is_err() {
                break;
            }
            next += Duration::from_micros(2500);
            while Instant::now() < next {
                if let Err(ClientError::Closed | ClientError::Io(_)) =
                    c.recv_frame(next.saturating_duration_since(Instant::now()))
                {
                    return;
                }
            }
        }
    });
    std::thread::sleep(Duration::from_secs(1));
    let s = wait_status(&mut obs, 2, |_| true);
    if (s.state, s.fault) != (State::Active, FaultCode::None) {
        stop.store(true, Ordering::Relaxed);
        panic!("{name}: not running: {:?}\n{}", s.state, d.terminate());
    }
    let t0 = Instant::now();
    fault(&faults);
    let s = wait_status(&mut obs, 5, |s| s.state == State::Fault);
    let took = t0.elapsed();
    stop.store(true, Ordering::Relaxed);
    faults.partition.store(false, Ordering::Relaxed);
    sender.join().expect("sender");
    assert_eq!(s.fault, FaultCode::CommTimeout, "{name}");
    assert_eq!(s.pwm, [0; 8], "{name}");
    assert!(!s.outputs_enabled, "{name}");
    for (i, (p, h)) in s.position.iter().zip(here).enumerate().take(7) {
        assert!(
            (p - h).abs() <= 30,
            "{name}: axis {i} moved from {h} to {p}"
        );
    }
    drop(obs);
    let _ = d.terminate();
    (took, s)
}

#[test]
fn a_partition_mid_session_ends_in_the_safe_state() {
    let (took, _) = fault_then_safe("partition", |f| f.partition.store(true, Ordering::Relaxed));
    eprintln!(
        "partition: safe state {:.0} ms after the fault",
        took.as_secs_f64() * 1e3
    );
    // The comm timeout (50 ms) and grace (450 ms), plus the observer's status period.
    assert!(took < Duration::from_millis(800), "{took:?}");
}

#[test]
fn thirty_percent_frame_loss_ends_the_session_in_the_safe_state() {
    let (took, _) = fault_then_safe("loss", |f| f.loss_per_mille.store(300, Ordering::Relaxed));
    eprintln!(
        "30 % frame loss: safe state {:.0} ms after the fault",
        took.as_secs_f64() * 1e3
    );
    assert!(took < Duration::from_millis(800), "{took:?}");
}
