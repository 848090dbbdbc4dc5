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
fn every_subcommand_prints_its_help_and_exits_zero() {
    use clap::CommandFactory;
    let cli = teleop_host::cli::Cli::command();
    let mut names: Vec<Vec<String>> = Vec::new();
    for sub in cli.get_subcommands() {
        names.push(vec![sub.get_name().to_string()]);
        for inner in sub.get_subcommands() {
            names.push(vec![
                sub.get_name().to_string(),
                inner.get_name().to_string(),
            ]);
        }
    }
    assert!(names.len() >= 11, "{names:?}");
    for name in &names {
        // Without the Python module too: `sweep --help` is answered here.
        let out = ctbot()
            .args(name)
            .arg("--help")
            .env("CTBOT_PYTHON", "/nonexistent/python3")
            .output()
            .expect("run");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert_eq!(out.status.code(), Some(0), "{name:?}: {stdout}");
        assert!(
            stdout.contains(&format!("Usage: ctbot {}", name.join(" "))),
            "{name:?}: {stdout}"
        );
        assert!(
            out.stderr.is_empty(),
            "{name:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // A bad flag is still an error, with clap's usage exit code.
    let out = ctbot()
        .args(["workspace", "--bogus"])
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
    let out = ctbot().args(["plan", "--bogus"]).output().expect("run");
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn sweep_flags_reach_the_python_module_as_its_parser_reads_them() {
    use clap::Parser;
    use teleop_host::cli::{Cli, Command};
    let argv = |args: &[&str]| match Cli::try_parse_from(
        std::iter::once("ctbot").chain(args.iter().copied()),
    )
    .expect("parses")
    .command
    {
        Command::Sweep(a) => a
            .python_argv()
            .iter()
            .map(|s| s.to_string_lossy().into_owned())
            .collect::<Vec<_>>(),
        other => panic!("{other:?}"),
    };
    assert_eq!(
        argv(&[
            "sweep",
            "s.toml",
            "--workers",
            "0",
            "--dry-run",
            "--ray",
            "auto"
        ]),
        ["s.toml", "--ray", "auto", "--workers", "0", "--dry-run"]
    );
    assert_eq!(
        argv(&["sweep", "bench", "--points", "2"]),
        [
            "bench", "--points", "2", "--n", "20000", "--noop", "200", "--ray", "local"
        ]
    );
    assert!(
        Cli::try_parse_from(["ctbot", "sweep"]).is_err(),
        "a spec is required"
    );
    assert!(Cli::try_parse_from(["ctbot", "sweep", "s.toml", "--ray", "x", "--local"]).is_err());
}

#[test]
fn workspace_honours_its_own_scene_file() {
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
        .args(["workspace", "-n", "10", "--scene"])
        .arg(&scene)
        .arg("--out")
        .arg(dir.join("out"))
        .output()
        .expect("run");
    // The analysis read the scene file: it asks for the patient mesh of that file.
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no-such-body.stl"), "{err}");
}

#[test]
fn the_workspace_command_warns_about_a_body_wider_than_the_bore() {
    let dir = temp_dir("wide-body");
    let body = collision::mesh::RawMesh::cuboid([-0.5, -0.1, 0.0], [0.5, 0.1, 1.2]);
    let mut obj = String::new();
    for p in &body.vertices {
        obj.push_str(&format!("v {} {} {}\n", p[0], p[1], p[2]));
    }
    for q in &body.polygons {
        let idx: Vec<String> = q.iter().map(|i| (i + 1).to_string()).collect();
        obj.push_str(&format!("f {}\n", idx.join(" ")));
    }
    let mesh = dir.join("wide.obj");
    std::fs::write(&mesh, obj).expect("write obj");
    let out = ctbot()
        .args(["workspace", "-n", "0", "--units", "metres", "--mesh"])
        .arg(&mesh)
        .arg("--out")
        .arg(dir.join("out"))
        .output()
        .expect("run ctbot workspace");
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("warning: the patient mesh is 1.000 m wide (x)"),
        "{stderr}"
    );
    // The mesh repairs in words, not as a Debug struct.
    assert!(stderr.contains("mesh repairs: "), "{stderr}");
    assert!(
        !stderr.contains("RepairReport") && !stderr.contains(" { "),
        "{stderr}"
    );
    // Nothing was sampled: the summary says so in words.
    for bad in ["inf", "NaN", "-0.0"] {
        assert!(!stdout.contains(bad), "{bad} in {stdout}");
    }
    assert!(
        stdout.contains("colliding          none (no samples)"),
        "{stdout}"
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
