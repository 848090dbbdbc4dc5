//! System test of the board daemon: the real `hps-controller` binary on loopback.
//!
//! How the binary is found: Cargo builds a package's binaries only for that package's
//! own tests, so `env!("CARGO_BIN_EXE_hps-controller")` is not available here. The test
//! executable lives in `target/<profile>/deps/`; the daemon binary is
//! `target/<profile>/hps-controller`, which `cargo test --workspace` (or any
//! `cargo build/test -p hps-controller` of the same profile) produces. If it is missing
//! the test fails and says which command builds it. `HPS_CONTROLLER_BIN` overrides the
//! path.
//!
//! Scenarios:
//! 1. `--fpga mock`: a commander authenticates, arms, moves all axes, reads status, then
//!    drops the link without disarming; a second (observer) connection sees the board
//!    end disabled with PWM zero, and SIGTERM ends the daemon cleanly.
//! 2. `--fpga file:PATH`: the register file is observed from this process: the disable
//!    mask, heartbeat and PWM registers while armed, after the link drops, and after
//!    shutdown.

use hps_controller::fpga::mmap::MappedRegisters;
use hps_controller::fpga::{self, RegisterIo};
use protocol::client::{Client, ClientOptions};
use protocol::{FaultCode, Role, State};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const KEY_HEX: &str = "5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a0102030405060708";

fn key() -> Vec<u8> {
    let mut k = [0u8; 64];
    let n = protocol::auth::parse_hex_key(KEY_HEX, &mut k).expect("hex");
    k[..n].to_vec()
}

fn daemon_binary() -> PathBuf {
    if let Ok(p) = std::env::var("HPS_CONTROLLER_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("current exe");
    // target/<profile>/deps/controller-<hash> -> target/<profile>/hps-controller
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>");
    let bin = profile_dir.join("hps-controller");
    assert!(
        bin.exists(),
        "{} not found: build it first (`cargo test --workspace`, or `cargo build -p hps-controller` for this profile)",
        bin.display()
    );
    bin
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hps-system-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

struct Daemon {
    child: Child,
    addr: String,
}

impl Daemon {
    fn spawn(dir: &Path, fpga: &str) -> Daemon {
        // A loaded 2-core CI machine may deschedule the loop or this test for tens of
        // ms; the stall, overrun and communication-timeout faults are covered by the
        // simulated-time tests, so they are relaxed here to keep this test about the
        // system behaviour (a dropped link still disables after the 450 ms grace).
        let cfg = format!(
            "[server]\nbind = \"127.0.0.1:0\"\nkey_hex = \"{KEY_HEX}\"\n\n[rt]\npolicy = \"off\"\noverrun_streak_limit = 0\n\n\
             [control]\nstall_fault_ms = 250.0\ncomm_timeout_ms = 200.0\n\n[mock]\nwatchdog_timeout_ms = 250.0\n"
        );
        let cfg_path = dir.join("hps.toml");
        std::fs::write(&cfg_path, cfg).expect("config");
        let addr_file = dir.join("addr");
        let child = Command::new(daemon_binary())
            .arg("--config")
            .arg(&cfg_path)
            .arg("--fpga")
            .arg(fpga)
            .arg("--addr-file")
            .arg(&addr_file)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn hps-controller");
        let deadline = Instant::now() + Duration::from_secs(20);
        let addr = loop {
            if let Ok(a) = std::fs::read_to_string(&addr_file)
                && !a.is_empty()
            {
                break a;
            }
            assert!(Instant::now() < deadline, "daemon did not start");
            std::thread::sleep(Duration::from_millis(20));
        };
        Daemon { child, addr }
    }

    /// SIGTERM, then wait for a clean exit; returns stderr.
    fn terminate(mut self) -> String {
        // SAFETY: kill(2) on our own child's pid.
        let r = unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        assert_eq!(r, 0, "kill");
        let deadline = Instant::now() + Duration::from_secs(10);
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                break s;
            }
            assert!(
                Instant::now() < deadline,
                "daemon did not exit after SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut err = String::new();
        if let Some(mut e) = self.child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        assert!(status.success(), "exit status {status:?}; stderr:\n{err}");
        err
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn connect(addr: &str, role: Role) -> Client {
    Client::connect(
        addr,
        &key(),
        ClientOptions {
            role,
            status_rate_hz: 100,
            timeout: Duration::from_secs(5),
        },
    )
    .expect("connect and authenticate")
}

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
fn mock_board_ends_disabled_with_zero_pwm_after_the_link_drops() {
    let dir = scratch("mock");
    let d = Daemon::spawn(&dir, "mock");
    let mut c = connect(&d.addr, Role::Commander);
    assert_eq!(c.role(), Role::Commander);
    c.arm().expect("arm");
    let goal = [30_000, -30_000, 20_000, -20_000, 10_000, -10_000, 15_000, 0];
    c.send_counts(goal).expect("setpoints");
    let s = wait_status(&mut c, 15, |s| {
        (0..7).all(|i| (s.position[i] - goal[i]).abs() <= 20)
    });
    assert_eq!((s.state, s.fault), (State::Active, FaultCode::None));
    assert!(s.outputs_enabled && s.lease_held);
    assert!(
        s.timing.cycles > 100
            && s.timing.period_mean_ns > 900_000
            && s.timing.period_mean_ns < 1_100_000
    );

    let mut obs = connect(&d.addr, Role::Observer);
    assert_eq!(obs.role(), Role::Observer);
    assert!(obs.arm().is_err(), "an observer cannot command");
    drop(c); // the link drops: no disarm, no goodbye

    let s = wait_status(&mut obs, 10, |s| s.state == State::Fault);
    assert_eq!(s.fault, FaultCode::CommTimeout);
    assert!(!s.outputs_enabled, "drives disabled");
    assert!(!s.lease_held, "lease released");
    assert_eq!(s.pwm, [0; 8], "PWM zero");
    for (i, (p, g)) in s.position.iter().zip(goal.iter()).enumerate().take(7) {
        assert!((p - g).abs() <= 50, "axis {i} position kept: {}", p);
    }
    drop(obs);
    let log = d.terminate();
    assert!(log.contains("commander left; lease released"), "{log}");
    assert!(log.contains("PWM [0, 0, 0, 0, 0, 0, 0, 0]"), "{log}");
}

#[test]
fn register_file_shows_pwm_and_disable_mask_from_outside() {
    let dir = scratch("file");
    let regs_path = dir.join("regs.bin");
    let d = Daemon::spawn(&dir, &format!("file:{}", regs_path.display()));
    let mut regs = MappedRegisters::file(&regs_path).expect("map the register file");
    assert_eq!(
        regs.read32(fpga::QUAD_RESET_PIO),
        fpga::reset_mask::DISABLE,
        "starts disabled"
    );
    // Play the FPGA's inputs: no limit switch active (active-low lines high).
    let idle = hps_controller::config::LimitWiring::default().encode(0);
    regs.write32(fpga::LIMIT_PIO, idle as u32);

    let mut c = connect(&d.addr, Role::Commander);
    c.arm().expect("arm");
    // Nobody plays the encoders here: axis 0 stays at 0 counts while its target is
    // 1000, so the controller drives it forward with a steady duty.
    c.send_counts([1000, 0, 0, 0, 0, 0, 0, 0])
        .expect("setpoints");
    let s = wait_status(&mut c, 5, |s| s.pwm[0] > 500);
    assert_eq!(s.state, State::Active);
    assert_eq!(
        regs.read32(fpga::QUAD_RESET_PIO),
        0,
        "mask cleared while armed"
    );
    let pwm0 = regs.read32(fpga::PWM_PIO[0]);
    assert!(pwm0 > 500 && pwm0 <= 2047, "PWM register of axis 0: {pwm0}");
    let dir_bits = regs.read32(fpga::GPIO_PIO_1) as u8;
    assert_eq!(
        fpga::signs_from_direction_bits(dir_bits)[0],
        1,
        "forward direction bit"
    );
    // The loop toggles the heartbeat bit every cycle.
    let mut seen = [false; 2];
    for _ in 0..50 {
        seen[(regs.read32(fpga::HEARTBEAT) & 1) as usize] = true;
        std::thread::sleep(Duration::from_micros(700));
    }
    assert_eq!(seen, [true, true], "heartbeat bit toggles");
    c.heartbeat().expect("heartbeat");

    let mut obs = connect(&d.addr, Role::Observer);
    drop(c);
    let s = wait_status(&mut obs, 10, |s| s.state == State::Fault);
    assert_eq!(s.fault, FaultCode::CommTimeout);
    for (i, &o) in fpga::PWM_PIO.iter().enumerate() {
        assert_eq!(
            regs.read32(o),
            0,
            "PWM register {i} zero after the link dropped"
        );
    }
    assert_eq!(
        regs.read32(fpga::QUAD_RESET_PIO),
        fpga::reset_mask::DISABLE,
        "disable mask applied"
    );
    drop(obs);
    d.terminate();
    for &o in &fpga::PWM_PIO {
        assert_eq!(regs.read32(o), 0);
    }
    assert_eq!(
        regs.read32(fpga::QUAD_RESET_PIO),
        fpga::reset_mask::DISABLE,
        "disabled at exit"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
