//! The `ctbot` binary: `config` prints the default TOML, `config --check` validates,
//! `record-input` records a live spacenavd session into a script.

use crate::common::temp_dir;
use std::io::{Read, Write};
use std::os::unix::net::UnixListener;
use std::process::Command;
use teleop_host::config::{Config, parse_config};
use teleop_host::input::script::load_script;
use teleop_host::input::{InputEvent, KeyAction};

fn ctbot() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ctbot"))
}

#[test]
fn config_prints_the_default_toml() {
    let out = ctbot().arg("config").output().expect("run ctbot");
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).expect("utf8");
    assert_eq!(
        parse_config(&text, &[], "").expect("parses"),
        Config::default()
    );
    assert!(text.contains("[devices.spacenav]"));
    assert!(text.contains("stuck_timeout_s"));
}

#[test]
fn config_check_reports_the_bad_key() {
    let dir = temp_dir("cfg");
    let p = dir.join("bad.toml");
    std::fs::write(&p, "[devices.spacenav]\ndeadzone = 1.5\n").expect("write");
    let out = ctbot()
        .args(["config", "--check", "--config"])
        .arg(&p)
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("devices.spacenav.deadzone: must be in [0, 1), got 1.5"),
        "{err}"
    );

    std::fs::write(&p, "[devices.spacenav]\ndeadzone = 0.1\n").expect("write");
    let out = ctbot()
        .args(["config", "--check", "--config"])
        .arg(&p)
        .output()
        .expect("run");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A flag override is validated too.
    let out = ctbot()
        .args(["config", "--check", "--config"])
        .arg(&p)
        .args(["--set", "link.port=0"])
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("link.port"));
}

#[test]
fn record_input_from_a_spacenavd_session() {
    let dir = temp_dir("rec");
    let sock = dir.join("spnav.sock");
    let out_path = dir.join("session.script");
    let listener = UnixListener::bind(&sock).expect("bind");
    let server = std::thread::spawn(move || {
        let (mut s, _) = listener.accept().expect("accept");
        let mut w = [0u8; 4];
        s.read_exact(&mut w).expect("proto word");
        // Answer "protocol 0": the client stays on the event stream only.
        s.write_all(&(0x7faa_5500u32 as i32).to_ne_bytes())
            .expect("write");
        let pkt = |w: [i32; 8]| -> Vec<u8> { w.iter().flat_map(|x| x.to_ne_bytes()).collect() };
        s.write_all(&pkt([0, 175, 0, -35, 0, 0, 0, 8]))
            .expect("write");
        s.write_all(&pkt([1, 1, 0, 0, 0, 0, 0, 0])).expect("write");
        s.write_all(&pkt([2, 1, 0, 0, 0, 0, 0, 0])).expect("write");
        std::thread::sleep(std::time::Duration::from_millis(50));
        // Closing the socket ends the recording (device gone).
    });
    let out = ctbot()
        .args([
            "record-input",
            "--input",
            "spacenav",
            "--duration",
            "20",
            "--out",
        ])
        .arg(&out_path)
        .arg("--set")
        .arg(format!("devices.spacenav.socket={}", sock.display()))
        .output()
        .expect("run");
    server.join().expect("server");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let script = load_script(&out_path).expect("recorded script parses");
    let kinds: Vec<&InputEvent> = script.events.iter().map(|e| &e.event).collect();
    assert_eq!(kinds.len(), 4, "{kinds:?}");
    assert!(
        matches!(kinds[0], InputEvent::Motion { axes, period_ms: Some(8) } if axes[0] == 0.5 && axes[2] == -0.1)
    );
    assert_eq!(kinds[1], &InputEvent::ButtonPress(1));
    assert_eq!(kinds[2], &InputEvent::ButtonRelease(1));
    assert!(matches!(kinds[3], InputEvent::Disconnected { .. }));
    assert!(script.end.is_some());
    // Not a key event anywhere: keys were not requested.
    assert!(
        !script
            .events
            .iter()
            .any(|e| matches!(e.event, InputEvent::KeyDown(KeyAction::Stop)))
    );
}

#[test]
fn workspace_help_and_version_exit_zero() {
    for flag in ["--help", "--version"] {
        let out = ctbot().args(["workspace", flag]).output().expect("run");
        assert!(
            out.status.success(),
            "{flag}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("ctbot"), "{flag}: {text}");
        assert!(!String::from_utf8_lossy(&out.stderr).contains("Error"));
    }
    let out = ctbot().args(["workspace", "--help"]).output().expect("run");
    assert!(String::from_utf8_lossy(&out.stdout).contains("--config"));
    // A bad flag is still an error.
    let out = ctbot()
        .args(["workspace", "--bogus"])
        .output()
        .expect("run");
    assert!(!out.status.success());
}

#[test]
fn workspace_honours_its_own_config_file() {
    let dir = temp_dir("ws");
    let scene = dir.join("scene.toml");
    let mesh = dir.join("no-such-body.stl");
    std::fs::write(
        &scene,
        format!(
            "[scene.patient]\nkind = \"mesh\"\npath = \"{}\"\n",
            mesh.display()
        ),
    )
    .expect("write");
    let out = ctbot()
        .args(["workspace", "-n", "10", "--config"])
        .arg(&scene)
        .arg("--out")
        .arg(dir.join("out"))
        .output()
        .expect("run");
    // The analysis read the scene file: it asks for the patient mesh of that file.
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no-such-body.stl"), "{err}");
    // ctbot's own flags before the subcommand are refused, not silently applied.
    let out = ctbot()
        .arg("--config")
        .arg(&scene)
        .args(["workspace", "-n", "10"])
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("after `workspace`"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn sweep_without_the_python_module_says_how_to_install_it() {
    let out = ctbot()
        .args(["sweep", "spec.toml", "--dry-run"])
        .env("CTBOT_PYTHON", "/nonexistent/python3")
        .output()
        .expect("run ctbot");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("ctbot.sweep"), "{err}");
    assert!(err.contains("pip install"), "{err}");
    assert!(err.contains("/nonexistent/python3"), "{err}");
}
