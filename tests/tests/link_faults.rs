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
    // Running: the loop took the stream's setpoints (Active), read through the statuses
    // the observer has queued since it connected; then a second of normal operation.
    let s = wait_status(&mut obs, 5, |s| s.state == State::Active);
    assert_eq!(s.fault, FaultCode::None, "{name}: running");
    std::thread::sleep(Duration::from_secs(1));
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

/// The host's binary next to this test's (`target/<profile>/ctbot`).
fn ctbot_binary() -> std::path::PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    let bin = exe
        .parent()
        .and_then(std::path::Path::parent)
        .expect("target/<profile>")
        .join("ctbot");
    assert!(
        bin.exists(),
        "{} not found: `cargo test --workspace` builds it",
        bin.display()
    );
    bin
}

/// A scripted push in `dir` (`push.txt`): arm, hold the deadman, move along y at 0.3 of
/// full scale until `seconds`, with a hand's tremor (a new reading every 0.25 s keeps the
/// input guard from taking the held axis for a stuck one).
fn push_script(dir: &std::path::Path, seconds: f64) -> std::path::PathBuf {
    let mut lines = vec![
        "# ctbot input script v1".to_string(),
        "0.0 key arm".into(),
        "0.5 key deadman".into(),
    ];
    let mut k = 0;
    while 0.5 + 0.25 * (k as f64) < seconds {
        lines.push(format!(
            "{:.2} motion 0 {:.4} 0 0 0 0",
            0.5 + 0.25 * k as f64,
            0.3 + 0.001 * (k % 3) as f64
        ));
        k += 1;
    }
    lines.push(format!("{seconds:.2} keyup deadman"));
    lines.push(format!("{:.2} end", seconds + 0.5));
    let script = dir.join("push.txt");
    std::fs::write(&script, lines.join("\n") + "\n").expect("script");
    script
}

/// The board daemon killed (SIGKILL) in the middle of a teleoperated session of the real
/// host (`ctbot teleop --mode robot`, a scripted push): the host notices the lost link,
/// disarms, says so on its log and in its results, and ends its session normally.
#[test]
fn the_board_killed_mid_session_the_host_goes_safe_and_says_so() {
    use std::io::BufRead;
    let dir = scratch("boardkill");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let key_file = dir.join("psk.hex");
    let script = push_script(&dir, 6.5);
    let mut host = std::process::Command::new(ctbot_binary())
        .args([
            "teleop",
            "--mode",
            "robot",
            "--address",
            &d.addr,
            "--no-record",
            "--json",
            "-",
        ])
        .arg("--input")
        .arg(format!("script:{}", script.display()))
        .arg("--set")
        .arg(format!("link.key_file=\"{}\"", key_file.display()))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("ctbot");
    let stderr = host.stderr.take().expect("stderr");
    let (tx, rx) = std::sync::mpsc::channel::<(Instant, String)>();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send((Instant::now(), line));
        }
    });
    let mut log = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    // Armed and moving first.
    while let Ok((t, l)) = rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
        log.push((t, l.clone()));
        if l.contains("board armed") {
            break;
        }
    }
    assert!(
        log.iter().any(|(_, l)| l.contains("board armed")),
        "{log:?}"
    );
    std::thread::sleep(Duration::from_millis(1500));
    let killed = Instant::now();
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(
        unsafe { libc::kill(d.pid() as libc::pid_t, libc::SIGKILL) },
        0
    );
    let mut noticed = None;
    while let Ok((t, l)) = rx.recv_timeout(Duration::from_secs(20)) {
        if noticed.is_none() && t >= killed && l.contains("link:") {
            noticed = Some(t - killed);
        }
        log.push((t, l));
    }
    let out = host.wait_with_output().expect("host exits");
    let text: Vec<&str> = log.iter().map(|(_, l)| l.as_str()).collect();
    assert!(
        out.status.success(),
        "{:?}\n{}",
        out.status,
        text.join("\n")
    );
    let noticed = noticed.unwrap_or_else(|| {
        panic!(
            "the host never said the link was lost:\n{}",
            text.join("\n")
        )
    });
    eprintln!(
        "the host noticed the board's death after {:.0} ms",
        noticed.as_secs_f64() * 1e3
    );
    assert!(noticed < Duration::from_secs(3), "{noticed:?}");
    let r = String::from_utf8_lossy(&out.stdout);
    assert!(r.contains("link lost"), "the results say so: {r}");
    let _ = d.wait_exit(5);
}

/// The recording's disk fills in the middle of a session of the real host against the
/// real daemon (the host runs under a file-size limit, `ulimit -f`, with SIGXFSZ ignored:
/// its writes fail as on a full disk). The host stops, naming the recording and the
/// failure, and leaves the board disarmed (or, had the Disarm been lost, the board would
/// hold and fault): PWM zero, outputs off, lease free.
#[test]
fn a_full_disk_during_recording_stops_the_host_and_the_board_goes_safe() {
    use std::io::BufRead;
    let dir = scratch("diskfull");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let key_file = dir.join("psk.hex");
    let script = push_script(&dir, 15.5);
    let out_dir = dir.join("rec");
    // About 1 MB of recording: a few seconds of the session.
    let cmd = format!(
        "trap '' XFSZ; ulimit -f 1000; exec '{}' teleop --mode robot --address {} --input 'script:{}' --out '{}' --set 'link.key_file=\"{}\"'",
        ctbot_binary().display(),
        d.addr,
        script.display(),
        out_dir.display(),
        key_file.display()
    );
    let mut host = std::process::Command::new("bash")
        .arg("-c")
        .arg(cmd)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("host");
    let stderr = host.stderr.take().expect("stderr");
    let mut failed_at = None;
    let mut text = Vec::new();
    for line in std::io::BufReader::new(stderr)
        .lines()
        .map_while(Result::ok)
    {
        if failed_at.is_none() && line.starts_with("Error:") {
            failed_at = Some(Instant::now());
        }
        text.push(line);
    }
    let status = host.wait().expect("host exits");
    let failed_at = failed_at.unwrap_or_else(|| panic!("no error reported:\n{}", text.join("\n")));
    assert!(!status.success(), "the host stops on the failed recording");
    let error = text
        .iter()
        .find(|l| l.starts_with("Error:"))
        .expect("error line");
    assert!(
        error.contains(".mcap") && error.contains("I/O error"),
        "{error}"
    );
    // A fresh observer: its first statuses are the board's state after the host left.
    let mut obs = connect(&d.addr, Role::Observer);
    let s = wait_status(&mut obs, 5, |s| {
        matches!(s.state, State::Disabled | State::Fault) && !s.outputs_enabled && !s.lease_held
    });
    let safe = failed_at.elapsed();
    assert!(
        s.state == State::Disabled || s.fault == FaultCode::CommTimeout,
        "{s:?}"
    );
    assert_eq!(s.pwm, [0; 8]);
    assert!(
        s.last_setpoint_seq > 0,
        "it was moving when the disk filled"
    );
    eprintln!(
        "disk full: the board {:?} {:.0} ms after the host's error (after {} setpoints)",
        s.state,
        safe.as_secs_f64() * 1e3,
        s.last_setpoint_seq
    );
    assert!(safe < Duration::from_secs(2), "{safe:?}");
    let recorded: u64 = std::fs::read_dir(&out_dir)
        .expect("recording dir")
        .map(|e| e.expect("entry").metadata().expect("meta").len())
        .sum();
    assert!(
        recorded > 500_000,
        "the recording up to the failure is kept: {recorded} bytes"
    );
    drop(obs);
    let _ = d.terminate();
}
