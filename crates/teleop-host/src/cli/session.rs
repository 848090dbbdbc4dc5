//! `ctbot demo`, `ctbot teleop` and `ctbot replay`: the subcommands that run a session.

use super::{Global, JsonArg, output_dir, positive_seconds, say, stop_on_signals};
use crate::app;
use crate::config::Config;
use crate::input::InputSource;
use crate::input::keyboard::KeyboardSource;
use anyhow::{Result, bail};
use clap::ValueEnum;
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The servers a session can start, as flags.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ServeArgs {
    /// Serve 3D Slicer over OpenIGTLink (default address 127.0.0.1:18944).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = crate::slicer::DEFAULT_ADDRESS)]
    pub igtl: Option<String>,
    /// Stream the session live to Foxglove over its WebSocket protocol (default
    /// address 127.0.0.1:8765).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = app::DEFAULT_LIVE_ADDRESS)]
    pub live: Option<String>,
}

impl ServeArgs {
    fn serve(&self) -> app::Serve {
        app::Serve {
            igtl: self.igtl.clone(),
            live: self.live.clone(),
        }
    }
}

/// Flags of `ctbot demo`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct DemoArgs {
    /// Directory for the recording (default: recording.directory of the config).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Do not print the status line or progress.
    #[arg(long)]
    pub quiet: bool,
    /// The servers.
    #[command(flatten)]
    pub serve: ServeArgs,
    /// A CT scan as the patient instead of the phantom.
    #[command(flatten)]
    pub ct: CtDemoArgs,
    /// The results as JSON.
    #[command(flatten)]
    pub json: JsonArg,
}

/// The CT flags of `ctbot demo`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct CtDemoArgs {
    /// A CT scan as the patient (DICOM folder, .nrrd/.nhdr or .nii/.nii.gz): sets
    /// `[scene.patient] kind = "ct"` with this path; the demo goes to the best plan of the
    /// imaging planner.
    #[arg(long)]
    pub ct: Option<PathBuf>,
    /// The target in LPS mm: X,Y,Z.
    #[arg(long, value_parser = imaging::cli::parse_point, conflicts_with = "target_label", allow_hyphen_values = true)]
    pub target: Option<[f64; 3]>,
    /// A label map (.nrrd/.nii); the target is the centroid of label --label.
    #[arg(long)]
    pub target_label: Option<PathBuf>,
    /// The label id of the target in --target-label.
    #[arg(long, default_value_t = 1)]
    pub label: u32,
}

impl CtDemoArgs {
    /// Whether the demo runs on a scan (the flag or the configuration).
    pub fn is_ct(&self, cfg: &Config) -> bool {
        self.ct.is_some() || cfg.scene.ct.is_some()
    }

    /// The configuration with the scan of `--ct` as the patient, and the target.
    pub fn apply(&self, cfg: &Config) -> (Config, Option<crate::ct::CtTarget>) {
        let mut cfg = cfg.clone();
        if let Some(p) = &self.ct {
            let mut ct = cfg.scene.ct.take().unwrap_or_default();
            ct.path = p.clone();
            cfg.scene.scene.patient = collision::scene::PatientConfig::None;
            cfg.scene.ct = Some(ct);
        }
        let target = match (&self.target, &self.target_label) {
            (Some(t), _) => Some(crate::ct::CtTarget::Point(*t)),
            (None, Some(f)) => Some(crate::ct::CtTarget::Label {
                path: f.clone(),
                label: self.label,
            }),
            (None, None) => None,
        };
        (cfg, target)
    }
}

/// Where `ctbot teleop` finds the board.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Default)]
pub enum ModeArg {
    /// The board daemon with its mock FPGA plant, in this process.
    #[default]
    Sim,
    /// A real board.
    Robot,
    /// A real board, with the simulation following the measurement.
    Mirror,
}

/// Flags of `ctbot teleop`.
#[derive(clap::Args, Debug, Clone)]
pub struct TeleopArgs {
    /// Where the board is.
    #[arg(long, value_enum, default_value_t = ModeArg::Sim)]
    pub mode: ModeArg,
    /// Input: spacenav, hid, keyboard or script:FILE.
    #[arg(long, default_value = "keyboard")]
    pub input: String,
    /// Also read command keys from the terminal with spacenav or hid input.
    #[arg(long)]
    pub keys: bool,
    /// Board address host:port (robot and mirror; default link.address:link.port).
    #[arg(long)]
    pub address: Option<String>,
    /// Stop after this many seconds.
    #[arg(long, value_parser = positive_seconds)]
    pub duration: Option<f64>,
    /// Recording directory (default recording.directory).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Do not record.
    #[arg(long)]
    pub no_record: bool,
    /// Do not print the status line.
    #[arg(long)]
    pub quiet: bool,
    /// The servers.
    #[command(flatten)]
    pub serve: ServeArgs,
    /// The results as JSON.
    #[command(flatten)]
    pub json: JsonArg,
}

/// Flags of `ctbot replay`.
#[derive(clap::Args, Debug, Clone)]
pub struct ReplayArgs {
    /// The session's MCAP file, or a procedure's record (`procedure.json` of `ctbot
    /// procedure --keep-scans`: its check scans are read again and the host's detections
    /// and decisions must come out as recorded).
    pub file: PathBuf,
    /// Then stream the recording to Foxglove at its recorded pace, once a client
    /// connected (default address 127.0.0.1:8765).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = app::DEFAULT_LIVE_ADDRESS)]
    pub live: Option<String>,
    /// The results as JSON.
    #[command(flatten)]
    pub json: JsonArg,
}

/// `ctbot demo`: the scripted simulated session (on the phantom, or on a scan).
pub fn demo(g: &Global, a: &DemoArgs) -> Result<()> {
    let cfg = g.load()?;
    a.json.prepare()?;
    let mut w = a.json.human();
    let dir = a
        .out
        .clone()
        .unwrap_or_else(|| cfg.recording.directory.clone());
    output_dir("--out", &dir)?;
    let path = app::recording_path(&dir, "demo");
    let serve = a.serve.serve();
    if a.ct.is_ct(&cfg) {
        let (cfg, target) = a.ct.apply(&cfg);
        eprintln!("ctbot demo: loading, segmenting and placing the scan, planning ...");
        let run = app::DemoRun {
            record: Some(path),
            print_status: !a.quiet,
            stop: stop_on_signals()?,
            ct_registration: None,
            serve,
            t0: Instant::now(),
        };
        let sp = spinner(a.quiet);
        let o = crate::ct_demo::run_demo(&cfg, target.as_ref(), run, &sp);
        sp.finish_and_clear();
        let o = o?;
        say!(w, "plan");
        let lines = o.summary();
        for line in &lines {
            say!(w, "{line}");
        }
        let best = &o.plans.plans[0];
        let plan = serde_json::json!({
            "summary": lines.iter().map(|l| l.trim()).collect::<Vec<_>>(),
            "entry_lps_mm": best.entry_lps_mm,
            "target_lps_mm": best.target_lps_mm,
            "depth_m": best.depth_mm * 1e-3,
        });
        return demo_result(&mut w, &o.demo, plan, &a.json);
    }
    eprintln!(
        "ctbot demo: building the MIRD phantom scene and planning a right-upper-lobe biopsy ..."
    );
    let o = app::run_demo_serving(&cfg, Some(path), !a.quiet, stop_on_signals()?, &serve)?;
    let p = &o.plan;
    let mm = |v: f64| v * 1e3;
    say!(w, "plan");
    say!(
        w,
        "  target            ({:.1}, {:.1}, {:.1}) mm (right upper lobe, MIRD frame)",
        mm(p.target.x),
        mm(p.target.y),
        mm(p.target.z)
    );
    say!(
        w,
        "  skin entry        ({:.1}, {:.1}, {:.1}) mm, between ribs 8 and 9",
        mm(p.entry.x),
        mm(p.entry.y),
        mm(p.entry.z)
    );
    say!(
        w,
        "  needle tilt       {:.1} deg from the anterior-posterior axis",
        p.tilt.to_degrees()
    );
    say!(
        w,
        "  depth             {:.1} mm through {}",
        mm(p.depth),
        p.crossed.join(", ")
    );
    say!(
        w,
        "  bone clearance    {:.1} mm (path to ribs, spine, heart, scapulae)",
        mm(p.bone_clearance)
    );
    let plan = serde_json::json!({
        "target_m": p.target.as_slice(),
        "entry_m": p.entry.as_slice(),
        "direction": p.direction.as_slice(),
        "tilt_rad": p.tilt,
        "depth_m": p.depth,
        "crossed": p.crossed,
        "bone_clearance_m": p.bone_clearance,
    });
    demo_result(&mut w, &o, plan, &a.json)
}

/// A spinner on standard error while the scan is read and planned (only on a terminal:
/// indicatif draws nothing elsewhere).
fn spinner(quiet: bool) -> indicatif::ProgressBar {
    if quiet {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new_spinner()
        .with_message("reading, segmenting and placing the CT");
    pb.enable_steady_tick(Duration::from_millis(100));
    pb
}

/// The result lines of a demo session, and its JSON.
fn demo_result(
    w: &mut dyn Write,
    o: &app::DemoOutcome,
    plan: serde_json::Value,
    json: &JsonArg,
) -> Result<()> {
    let mm = |v: f64| v * 1e3;
    say!(w, "result");
    match o.pilot.tip_error {
        Some(e) => say!(
            w,
            "  final tip error   {:.3} mm (measured encoders -> FK vs target)",
            mm(e)
        ),
        None => say!(w, "  final tip error   not reached"),
    }
    if let Some(e) = o.pilot.commanded_error {
        say!(w, "  commanded error   {:.4} mm", mm(e));
    }
    if let Some(d) = o.pilot.depth {
        say!(w, "  depth reached     {:.1} mm below the skin", mm(d));
    }
    say!(w, "  path clearance    {}", o.session.clearance_text());
    say!(
        w,
        "  time              {:.1} s session ({} cycles at 400 Hz, {} late), {:.1} s setup",
        o.session.duration,
        o.session.cycles,
        o.session.overruns,
        o.setup_s
    );
    say!(
        w,
        "  loop compute      mean {:.0} us, max {:.0} us; link latency {}",
        o.session.mean_compute_us,
        o.session.max_compute_us,
        o.session.latency_text()
    );
    if o.session.dropped_records > 0 {
        say!(
            w,
            "  recorder          {} loop records dropped (queue full)",
            o.session.dropped_records
        );
    }
    say!(
        w,
        "  board             {}, fault {}; faults seen: {}",
        o.session.board_state.unwrap_or(protocol::State::Disabled),
        o.session.board_fault.unwrap_or(protocol::FaultCode::None),
        if o.session.faults.is_empty() {
            "none".to_string()
        } else {
            o.session.faults.join("; ")
        }
    );
    for (ph, t) in &o.pilot.phases {
        say!(w, "  phase {:12} at {t:6.2} s", ph.to_string());
    }
    if let Some(r) = &o.session.recording {
        say!(w, "recording           {}", r.display());
    }
    json.write(&serde_json::json!({
        "plan": plan,
        "pilot": {
            "tip_error_m": o.pilot.tip_error,
            "commanded_error_m": o.pilot.commanded_error,
            "depth_m": o.pilot.depth,
            "phases": o.pilot.phases.iter().map(|(ph, t)| {
                serde_json::json!({"phase": ph.to_string(), "t_s": t})
            }).collect::<Vec<_>>(),
        },
        "setup_s": o.setup_s,
        "session": o.session.to_json(),
    }))?;
    if o.pilot.tip_error.is_none() {
        bail!("the demo did not reach the target");
    }
    Ok(())
}

/// `ctbot teleop`: a session driven by a person (or a script) on the simulated, mirrored
/// or real board.
pub fn teleop(g: &Global, a: &TeleopArgs) -> Result<()> {
    use super::tools::{RecordDevice, open_device};
    use crate::input::InputGuard;
    use crate::input::script::{ScriptPlayer, load_script};
    use crate::session::{Mode, MultiDriver};
    let cfg = g.load()?;
    a.json.prepare()?;
    let mut w = a.json.human();
    let settings = app::settings(&cfg)?;
    let mut sources: Vec<Box<dyn InputSource>> = Vec::new();
    let mut end = None;
    match a.input.as_str() {
        "spacenav" => sources.extend(open_device(&cfg, RecordDevice::Spacenav)?),
        "hid" => sources.extend(open_device(&cfg, RecordDevice::Hid)?),
        "keyboard" => {}
        s if s.starts_with("script:") => {
            let path = PathBuf::from(&s["script:".len()..]);
            let script = load_script(&path)?;
            end = script.end;
            sources.push(Box::new(ScriptPlayer::new(script)));
        }
        other => bail!("--input must be spacenav, hid, keyboard or script:FILE, got '{other}'"),
    }
    if a.input == "keyboard" || a.keys {
        sources.push(Box::new(KeyboardSource::open(
            settings.key_map.clone(),
            settings.keyboard_hold_s,
        )?));
    }
    let record = if a.no_record {
        None
    } else {
        let dir = a
            .out
            .clone()
            .unwrap_or_else(|| cfg.recording.directory.clone());
        output_dir("--out", &dir)?;
        Some(app::recording_path(&dir, "session"))
    };
    // The scanner's series arrive here during the session.
    let _dicom = crate::serve::start_dicom(&cfg.dicom)?;
    eprintln!("ctbot teleop: building the collision scene ...");
    let app::SessionScene {
        scene,
        ct_registration,
        planner,
    } = app::build_session(&cfg)?;
    let (mode, board, addr, key) = match a.mode {
        ModeArg::Sim => {
            let key = app::random_key()?;
            let b = app::start_sim_board(&key)?;
            let addr = b.local_addr().to_string();
            (Mode::Sim, Some(b), addr, key)
        }
        m => {
            let key = app::link_key(&cfg)?;
            let addr = a
                .address
                .clone()
                .unwrap_or_else(|| format!("{}:{}", cfg.link.address, cfg.link.port));
            let mode = if m == ModeArg::Robot {
                Mode::Robot
            } else {
                Mode::Mirror
            };
            (mode, None, addr, key)
        }
    };
    let link = settings.link_options(addr, key);
    let mut opts = app::session_options(
        &settings,
        scene.clone(),
        link,
        app::SessionRun {
            mode,
            record,
            auto_arm: false,
            max_duration: a.duration.unwrap_or(f64::INFINITY),
            print_status: !a.quiet,
            stop: stop_on_signals()?,
        },
    );
    opts.ct_registration = ct_registration;
    let mut driver = MultiDriver::new(sources, end);
    let guard = InputGuard::new(settings.guard.clone());
    eprintln!("arm with the arm key, hold the deadman, stop with Esc/Space/Ctrl-C");
    let r = app::run_session(opts, &mut driver, guard, planner, &a.serve.serve())?;
    drop(board);
    say!(
        w,
        "session {:.1} s, {} cycles ({} late), min clearance {}, link latency {}",
        r.duration,
        r.cycles,
        r.overruns,
        r.clearance_text(),
        r.latency_text()
    );
    if r.dropped_records > 0 {
        say!(
            w,
            "recorder: {} loop records dropped (queue full)",
            r.dropped_records
        );
    }
    for f in &r.faults {
        say!(w, "fault: {f}");
    }
    if let Some(p) = &r.recording {
        say!(w, "recording {}", p.display());
    }
    a.json.write(&r.to_json())
}

/// `ctbot replay`: re-runs a recording's cycles through the loop law and compares.
pub fn replay(g: &Global, a: &ReplayArgs) -> Result<()> {
    if a.file.extension().is_some_and(|e| e == "json") {
        return procedure::cli::replay_procedure(&a.file);
    }
    let cfg = g.load()?;
    a.json.prepare()?;
    let mut w = a.json.human();
    let file = &a.file;
    let r = app::replay(&cfg, file)?;
    say!(w, "replayed {} cycles of {}", r.cycles, file.display());
    if r.missing > 0 {
        say!(
            w,
            "{} cycle(s) missing (the recorder dropped them): the replay re-started at the recorded command after each gap",
            r.missing
        );
    }
    if r.reseeds > 0 {
        say!(
            w,
            "the command re-started from the measured configuration in {} cycle(s), as recorded",
            r.reseeds
        );
    }
    say!(
        w,
        "largest difference to the recorded commanded joints: {:.3e}{}",
        r.max_difference,
        r.worst_cycle
            .map_or(String::new(), |k| format!(" (first at cycle {k})"))
    );
    a.json.write(&serde_json::json!({
        "file": file,
        "cycles": r.cycles,
        "missing": r.missing,
        "reseeds": r.reseeds,
        "max_difference": r.max_difference,
        "worst_cycle": r.worst_cycle,
        "reproduces": r.max_difference <= 1e-9,
    }))?;
    if r.max_difference > 1e-9 {
        bail!(
            "the replay does not reproduce the recording (difference {:.3e})",
            r.max_difference
        );
    }
    say!(w, "the replay reproduces the recorded commanded joints");
    if let Some(addr) = &a.live {
        let server = app::start_live(addr)?;
        eprintln!("waiting up to 120 s for a Foxglove client ...");
        let n = app::stream_recording(file, &server, Duration::from_secs(120))?;
        say!(w, "streamed {n} messages of {}", file.display());
    }
    Ok(())
}
