//! Spawning the real board daemon binary for system tests.
//!
//! How the binary is found: Cargo builds a package's binaries only for that package's
//! own tests, so `env!("CARGO_BIN_EXE_hps-controller")` is not available here. The test
//! executable lives in `target/<profile>/deps/`; the daemon binary is
//! `target/<profile>/hps-controller`, which `cargo test --workspace` (or any
//! `cargo build/test -p hps-controller` of the same profile) produces. If it is missing
//! the test fails and says which command builds it. `HPS_CONTROLLER_BIN` overrides the
//! path.

use protocol::client::{Client, ClientError, ClientOptions};
use protocol::{Role, Status};
use std::io::Read;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The test pre-shared key, hex (32 bytes).
pub const KEY_HEX: &str = "5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a0102030405060708090a0b0c0d0e0f10";

/// The test key as bytes.
pub fn key() -> Vec<u8> {
    protocol::auth::key_from_hex(KEY_HEX, "test key").expect("test key")
}

/// The daemon binary of this build profile.
pub fn daemon_binary() -> PathBuf {
    if let Ok(p) = std::env::var("HPS_CONTROLLER_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("current exe");
    // target/<profile>/deps/<test>-<hash> -> target/<profile>/hps-controller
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

/// A fresh scratch directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hps-system-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// Writes the test key to `dir/psk.hex` with `mode`; returns its path.
pub fn write_key(dir: &Path, mode: u32) -> PathBuf {
    let p = dir.join("psk.hex");
    std::fs::write(&p, KEY_HEX).expect("key file");
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).expect("chmod");
    p
}

/// Settings relaxed for a loaded 2-core CI machine: it may deschedule the loop or the
/// test for tens of ms. The stall, overrun and communication-timeout faults are covered
/// by the simulated-time tests, so they are relaxed here to keep system tests about
/// system behaviour (a dropped link still disables after the 450 ms grace).
pub const RELAXED: &str = "[rt]\npolicy = \"off\"\noverrun_streak_limit = 0\n\n\
    [control]\nstall_fault_ms = 250.0\ncomm_timeout_ms = 200.0\n\n[mock]\nwatchdog_timeout_ms = 250.0\n";

/// A running daemon binary.
pub struct Daemon {
    child: Child,
    /// Its listen address.
    pub addr: String,
}

impl Daemon {
    /// Starts the daemon with a 0600 key file and the relaxed settings, plus
    /// `server_extra` lines in `[server]` and `extra` TOML after it.
    pub fn spawn(dir: &Path, fpga: &str, server_extra: &str, extra: &str) -> Daemon {
        let key = write_key(dir, 0o600);
        Self::spawn_with(dir, fpga, &key, server_extra, extra).expect("daemon starts")
    }

    /// Like [`Daemon::spawn`] with a given key file; `Err(stderr)` when the daemon
    /// exits instead of listening.
    pub fn spawn_with(
        dir: &Path,
        fpga: &str,
        key_file: &Path,
        server_extra: &str,
        extra: &str,
    ) -> Result<Daemon, String> {
        let cfg = format!(
            "[server]\nbind = \"127.0.0.1:0\"\nkey_file = \"{}\"\n{server_extra}\n\n{RELAXED}\n{extra}",
            key_file.display()
        );
        let cfg_path = dir.join("hps.toml");
        std::fs::write(&cfg_path, cfg).expect("config");
        let addr_file = dir.join("addr");
        let _ = std::fs::remove_file(&addr_file);
        let mut child = Command::new(daemon_binary())
            .arg("--config")
            .arg(&cfg_path)
            .arg("--fpga")
            .arg(fpga)
            .arg("--addr-file")
            .arg(&addr_file)
            .env_remove("HPS_CONTROLLER_KEY")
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
            if let Some(status) = child.try_wait().expect("wait") {
                let mut err = String::new();
                if let Some(mut e) = child.stderr.take() {
                    let _ = e.read_to_string(&mut err);
                }
                return Err(format!("exited with {status}: {err}"));
            }
            assert!(Instant::now() < deadline, "daemon did not start");
            std::thread::sleep(Duration::from_millis(20));
        };
        Ok(Daemon { child, addr })
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits (bounded) for the daemon to exit by itself; returns its status and stderr.
    pub fn wait_exit(mut self, secs: u64) -> (ExitStatus, String) {
        let deadline = Instant::now() + Duration::from_secs(secs);
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                break s;
            }
            assert!(Instant::now() < deadline, "daemon did not exit");
            std::thread::sleep(Duration::from_millis(10));
        };
        let mut err = String::new();
        if let Some(mut e) = self.child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        (status, err)
    }

    /// SIGTERM, then wait for a clean exit; returns stderr.
    pub fn terminate(self) -> String {
        // SAFETY: kill(2) on our own child's pid.
        let r = unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        assert_eq!(r, 0, "kill");
        let (status, err) = self.wait_exit(10);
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

/// Connection options of the system tests.
pub fn opts(role: Role) -> ClientOptions {
    ClientOptions {
        role,
        status_rate_hz: 100,
        timeout: Duration::from_secs(5),
    }
}

/// Connects and authenticates with the test key.
pub fn try_connect(addr: &str, role: Role) -> Result<Client, ClientError> {
    Client::connect(addr, &key(), opts(role))
}

/// Connects and authenticates with the test key, or panics.
pub fn connect(addr: &str, role: Role) -> Client {
    try_connect(addr, role).expect("connect and authenticate")
}

/// Connects as commander once the lease is free, retrying for up to 3 s. The daemon
/// frees the lease when it reads the previous commander's close; on a busy machine a
/// connect right after that close can come first and get the observer role. Panics if
/// the lease is still held after 3 s.
pub fn connect_commander(addr: &str) -> Client {
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        let c = connect(addr, Role::Commander);
        if c.role() == Role::Commander {
            return c;
        }
        assert!(
            Instant::now() < deadline,
            "the commander lease is still held after 3 s"
        );
        drop(c);
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits (bounded) for a status satisfying `pred`; a commander keeps the communication
/// watchdog alive meanwhile.
pub fn wait_status(c: &mut Client, secs: u64, mut pred: impl FnMut(&Status) -> bool) -> Status {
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

/// Moves in joint units from `from` to `to` in `steps` setpoints, one every 2 ms (the
/// board refuses larger steps than its velocity limits allow).
pub fn ramp_joints(c: &mut Client, from: [f64; 7], to: [f64; 7], steps: usize) {
    for k in 1..=steps {
        let f = k as f64 / steps as f64;
        let mut v = [0.0; 8];
        for i in 0..7 {
            v[i] = from[i] + f * (to[i] - from[i]);
        }
        c.send_setpoints(protocol::Units::Joint, 0x7F, v)
            .expect("setpoints");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Motor counts of joint positions `q` on the paper's robot.
pub fn counts_of(q: [f64; 7]) -> [i64; 7] {
    kinematics::mixing::counts_from_joints(
        &kinematics::RobotModel::paper(),
        &kinematics::JointVector::from_column_slice(&q),
    )
    .expect("counts")
}
