//! `ctbot`: the command-line program of the teleoperation host.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use teleop_host::config::{Config, load_config};
use teleop_host::input::keyboard::KeyboardSource;
use teleop_host::input::script::ScriptRecorder;
use teleop_host::input::spacenav::SpacenavClient;
use teleop_host::input::{InputEvent, InputSource, KeyAction};

#[derive(Parser, Debug)]
#[command(
    name = "ctbot",
    version,
    about = "Teleoperation host of the CT-bore needle robot"
)]
struct Cli {
    /// Configuration file (TOML); defaults apply when omitted.
    #[arg(long, short = 'c', global = true)]
    config: Option<PathBuf>,
    /// Override a configuration key, e.g. --set devices.spacenav.deadzone=0.1 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", global = true)]
    set: Vec<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The main job: a scripted, simulated biopsy approach on the MIRD phantom (plan a
    /// needle path to the right upper lobe between two ribs, align, insert to depth,
    /// retract) through the real board daemon with its mock FPGA; prints the result and
    /// where the MCAP recording is.
    Demo {
        /// Directory for the recording (default: recording.directory of the config).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Do not print the live status line.
        #[arg(long)]
        quiet: bool,
        /// Serve 3D Slicer over OpenIGTLink (default address 127.0.0.1:18944).
        #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = teleop_host::slicer::DEFAULT_ADDRESS)]
        igtl: Option<String>,
        /// Stream the session live to Foxglove over its WebSocket protocol (default
        /// address 127.0.0.1:8765).
        #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = teleop_host::app::DEFAULT_LIVE_ADDRESS)]
        live: Option<String>,
        /// A CT scan as the patient instead of the phantom.
        #[command(flatten)]
        ct: teleop_host::ct::CtDemoArgs,
    },
    /// Robot-to-CT registration from paired fiducials: a CSV with one pair a line,
    /// robot x,y,z (needle tip from FK, base frame, m) then image x,y,z (LPS mm); prints
    /// FRE, leave-one-out TRE and outliers and writes the `[registration]` section of the
    /// session configuration (refused when a fiducial is an outlier).
    Register {
        /// The CSV of paired points.
        #[arg(long)]
        points: PathBuf,
        /// Write the `[registration]` TOML snippet here ("-" or omitted: standard output).
        #[arg(long, short = 'o')]
        out: Option<PathBuf>,
    },
    /// Teleoperate: the real board (robot), the real board mirrored by the simulation
    /// (mirror), or the board daemon with its mock FPGA (sim).
    Teleop {
        /// Where the board is.
        #[arg(long, value_enum, default_value_t = ModeArg::Sim)]
        mode: ModeArg,
        /// Input: spacenav, hid, keyboard or script:FILE.
        #[arg(long, default_value = "keyboard")]
        input: String,
        /// Also read command keys from the terminal with spacenav or hid input.
        #[arg(long)]
        keys: bool,
        /// Board address host:port (robot and mirror; default link.address:link.port).
        #[arg(long)]
        address: Option<String>,
        /// Stop after this many seconds.
        #[arg(long)]
        duration: Option<f64>,
        /// Recording directory (default recording.directory).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Do not record.
        #[arg(long)]
        no_record: bool,
        /// Serve 3D Slicer over OpenIGTLink (default address 127.0.0.1:18944).
        #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = teleop_host::slicer::DEFAULT_ADDRESS)]
        igtl: Option<String>,
        /// Stream the session live to Foxglove over its WebSocket protocol (default
        /// address 127.0.0.1:8765).
        #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = teleop_host::app::DEFAULT_LIVE_ADDRESS)]
        live: Option<String>,
    },
    /// Replay a session recording through the teleoperation loop and check that it
    /// reproduces the recorded commanded joints.
    Replay {
        /// The session's MCAP file.
        file: PathBuf,
        /// Then stream the recording to Foxglove at its recorded pace, once a client
        /// connected (default address 127.0.0.1:8765).
        #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = teleop_host::app::DEFAULT_LIVE_ADDRESS)]
        live: Option<String>,
    },
    /// The collision-free workspace analysis (the paper's experiment 1); the flags are
    /// those of ctbot-workspace (see `ctbot workspace --help`).
    #[command(disable_help_flag = true)]
    Workspace {
        /// Flags passed to the analysis.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Plan needle paths to a target in a CT scan (DICOM folder, NRRD or NIfTI); the
    /// flags are those of the imaging crate's plan command (see `ctbot plan --help`).
    #[command(disable_help_flag = true)]
    Plan {
        /// Flags passed to the planner.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// The paper's experiments on the dynamic twin (repeatability, accuracy, loads); the
    /// flags are those of the twin crate's command (see `ctbot experiments --help`).
    #[command(disable_help_flag = true)]
    Experiments {
        /// The experiment's name and flags.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Write the robot as URDF (kinematic chain, joint limits, collision geometry).
    Urdf {
        /// Output file ("-" or omitted: standard output).
        #[arg(long, short = 'o')]
        out: Option<PathBuf>,
    },
    /// Print the documented default configuration, or check a configuration (--check).
    Config {
        /// Validate the configuration given with --config (and --set) instead of printing.
        #[arg(long)]
        check: bool,
    },
    /// Design and placement sweeps: the Python module `ctbot.sweep` (docs/SWEEPS.md);
    /// every argument is passed on (`ctbot sweep --help` shows its flags).
    #[command(disable_help_flag = true)]
    Sweep {
        /// Arguments passed to `python3 -m ctbot.sweep`.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Record live input into a script file (the scripted-input format).
    RecordInput {
        /// Device to record.
        #[arg(long, value_enum, default_value_t = RecordDevice::Spacenav)]
        input: RecordDevice,
        /// Also read command keys from the terminal (raw mode).
        #[arg(long)]
        keys: bool,
        /// Output script file ("-" for standard output).
        #[arg(long, short = 'o')]
        out: PathBuf,
        /// Stop after this many seconds (default: until the stop key or the device is gone).
        #[arg(long)]
        duration: Option<f64>,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum ModeArg {
    /// The board daemon with its mock FPGA plant, in this process.
    Sim,
    /// A real board.
    Robot,
    /// A real board, with the simulation following the measurement.
    Mirror,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum RecordDevice {
    /// spacenavd socket.
    Spacenav,
    /// Direct HID.
    Hid,
    /// Keyboard only.
    Keyboard,
}

/// Where `ctbot workspace` starts in `argv`: the index of the first argument after the
/// subcommand name, or `None` for every other subcommand. The workspace analysis has its
/// own flags (its `--config` is a scene file), so its arguments never go through ctbot's
/// global `--config`/`--set`.
fn workspace_args(argv: &[std::ffi::OsString]) -> Option<usize> {
    let mut i = 1;
    while i < argv.len() {
        let a = argv[i].to_string_lossy();
        match a.as_ref() {
            "--config" | "-c" | "--set" => i += 2,
            s if s.starts_with('-') => i += 1,
            "workspace" => return Some(i + 1),
            _ => return None,
        }
    }
    None
}

/// `ctbot workspace ARGS`: the collision crate's analysis CLI. `--help` and `--version`
/// print and exit 0; a flag error prints the usage and exits 2 (clap's convention).
fn workspace(argv: &[std::ffi::OsString], start: usize) -> Result<()> {
    if start > 2 {
        bail!(
            "ctbot workspace takes its own flags (its --config is a scene file): put them after `workspace`"
        );
    }
    let argv = std::iter::once(std::ffi::OsString::from("ctbot workspace"))
        .chain(argv[start..].iter().cloned());
    match collision::cli::parse_args(argv).unwrap_or_else(|e| e.exit()) {
        collision::cli::Invocation::Print(text) => {
            print!("{text}");
            Ok(())
        }
        collision::cli::Invocation::Run(a) => collision::cli::run(&a),
    }
}

fn main() -> Result<()> {
    let argv: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if let Some(start) = workspace_args(&argv) {
        return workspace(&argv, start);
    }
    let cli = Cli::parse_from(&argv);
    match cli.command {
        Command::Demo {
            out,
            quiet,
            ct,
            igtl,
            live,
        } => demo(
            &cli_config(&cli.config, &cli.set)?,
            out,
            quiet,
            &ct,
            teleop_host::app::Serve { igtl, live },
        ),
        Command::Register { points, out } => register(&points, out),
        Command::Teleop {
            mode,
            input,
            keys,
            address,
            duration,
            out,
            no_record,
            igtl,
            live,
        } => teleop(
            &cli_config(&cli.config, &cli.set)?,
            mode,
            &input,
            keys,
            address,
            duration,
            if no_record { None } else { Some(out) },
            &teleop_host::app::Serve { igtl, live },
        ),
        Command::Replay { file, live } => {
            let cfg = cli_config(&cli.config, &cli.set)?;
            let r = teleop_host::app::replay(&cfg, &file)?;
            println!("replayed {} cycles of {}", r.cycles, file.display());
            if r.missing > 0 {
                println!(
                    "{} cycle(s) missing (the recorder dropped them): the replay re-started at the recorded command after each gap",
                    r.missing
                );
            }
            if r.reseeds > 0 {
                println!(
                    "the command re-started from the measured configuration in {} cycle(s), as recorded",
                    r.reseeds
                );
            }
            println!(
                "largest difference to the recorded commanded joints: {:.3e}{}",
                r.max_difference,
                r.worst_cycle
                    .map_or(String::new(), |k| format!(" (first at cycle {k})"))
            );
            if r.max_difference > 1e-9 {
                bail!(
                    "the replay does not reproduce the recording (difference {:.3e})",
                    r.max_difference
                );
            }
            println!("the replay reproduces the recorded commanded joints");
            if let Some(addr) = live {
                let server = teleop_host::app::start_live(&addr)?;
                eprintln!("waiting up to 120 s for a Foxglove client ...");
                let n =
                    teleop_host::app::stream_recording(&file, &server, Duration::from_secs(120))?;
                println!("streamed {n} messages of {}", file.display());
            }
            Ok(())
        }
        // Dispatched before the parse (see `workspace_args`); reached through `ctbot help`
        // only.
        Command::Workspace { args } => {
            let argv: Vec<std::ffi::OsString> = std::iter::once("ctbot".into())
                .chain(std::iter::once("workspace".into()))
                .chain(args.into_iter().map(Into::into))
                .collect();
            workspace(&argv, 2)
        }
        Command::Plan { args } => imaging::cli::run(&imaging::cli::Args::try_parse_from(
            std::iter::once("ctbot plan".to_string()).chain(args),
        )?),
        Command::Experiments { args } => twin::cli::run(&twin::cli::Args::try_parse_from(
            std::iter::once("ctbot experiments".to_string()).chain(args),
        )?),
        Command::Urdf { out } => {
            let cfg = cli_config(&cli.config, &cli.set)?;
            let text = teleop_host::app::urdf(&cfg)?;
            match out {
                Some(p) if p.as_os_str() != "-" => {
                    std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
                    eprintln!("wrote {}", p.display());
                }
                _ => print!("{text}"),
            }
            Ok(())
        }
        Command::Config { check } => {
            if check {
                load_config(cli.config.as_deref(), &cli.set)?;
                println!(
                    "configuration OK{}",
                    cli.config
                        .as_ref()
                        .map(|p| format!(": {}", p.display()))
                        .unwrap_or_default()
                );
            } else {
                print!("{}", teleop_host::config::default_toml());
            }
            Ok(())
        }
        Command::Sweep { args } => sweep(&args),
        Command::RecordInput {
            input,
            keys,
            out,
            duration,
        } => {
            let cfg = load_config(cli.config.as_deref(), &cli.set)?;
            record_input(&cfg, input, keys, &out, duration)
        }
    }
}

/// `ctbot sweep ARGS`: runs `python3 -m ctbot.sweep ARGS` (or `$CTBOT_PYTHON`), after
/// checking that the interpreter can import the module, and exits with its status.
fn sweep(args: &[String]) -> Result<()> {
    use std::process::{Command as Proc, Stdio};
    let py = std::env::var_os("CTBOT_PYTHON").unwrap_or_else(|| "python3".into());
    let importable = Proc::new(&py)
        .args(["-c", "import ctbot.sweep"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !importable {
        bail!(
            "`ctbot sweep` runs the Python module ctbot.sweep, which {} cannot import: install it with `pip install './crates/py-bindings[sweep]'` (or point CTBOT_PYTHON at the interpreter that has it)",
            py.to_string_lossy()
        );
    }
    let status = Proc::new(&py)
        .args(["-m", "ctbot.sweep"])
        .args(args)
        .status()
        .with_context(|| format!("running {} -m ctbot.sweep", py.to_string_lossy()))?;
    std::process::exit(status.code().unwrap_or(1));
}

fn open_device(cfg: &Config, input: RecordDevice) -> Result<Option<Box<dyn InputSource>>> {
    Ok(match input {
        RecordDevice::Spacenav => {
            let c = SpacenavClient::connect(&teleop_host::app::settings(cfg)?.spacenav)
                .context("connecting to spacenavd (is it running? see devices.spacenav.socket)")?;
            let info = c.info();
            eprintln!(
                "spacenavd protocol {}, device {:?}, {} axes, {} buttons",
                c.protocol(),
                info.name.as_deref().unwrap_or("unknown"),
                info.axes
                    .map(|a| a.to_string())
                    .unwrap_or_else(|| "?".into()),
                info.buttons
                    .map(|a| a.to_string())
                    .unwrap_or_else(|| "?".into()),
            );
            Some(Box::new(c))
        }
        RecordDevice::Hid => Some(open_hid(cfg)?),
        RecordDevice::Keyboard => None,
    })
}

#[cfg(feature = "hid")]
fn open_hid(cfg: &Config) -> Result<Box<dyn InputSource>> {
    use teleop_host::input::hid::{HidOptions, HidSource};
    let h = &cfg.devices.hid;
    let opts = HidOptions {
        usb_id: (h.vendor_id != 0).then_some((h.vendor_id, h.product_id)),
    };
    let src = HidSource::open(&opts)?;
    eprintln!("HID device: {}", src.spec().name);
    Ok(Box::new(src))
}

#[cfg(not(feature = "hid"))]
fn open_hid(_cfg: &Config) -> Result<Box<dyn InputSource>> {
    bail!("this ctbot was built without the `hid` feature")
}

fn record_input(
    cfg: &Config,
    input: RecordDevice,
    keys: bool,
    out: &PathBuf,
    duration: Option<f64>,
) -> Result<()> {
    if let Some(d) = duration
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration must be a positive number of seconds, got {d}");
    }
    let writer: Box<dyn Write> = if out.as_os_str() == "-" {
        Box::new(std::io::stdout())
    } else {
        Box::new(std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?)
    };
    let mut device = open_device(cfg, input)?;
    let mut keyboard = if keys || input == RecordDevice::Keyboard {
        let s = teleop_host::app::settings(cfg)?;
        Some(KeyboardSource::open(s.key_map, s.keyboard_hold_s)?)
    } else {
        None
    };
    let clock = Instant::now();
    let now = || clock.elapsed().as_secs_f64();
    let mut rec = ScriptRecorder::new(writer, now())?;
    eprint!(
        "recording input to {}; {}\r\n",
        out.display(),
        if keyboard.is_some() {
            "press Esc/Space/Ctrl-C to stop"
        } else {
            "Ctrl-C or --duration to stop"
        }
    );
    let mut events = Vec::new();
    let mut count = 0usize;
    'outer: loop {
        let t = now();
        if duration.is_some_and(|d| t >= d) {
            break;
        }
        events.clear();
        if let Some(d) = device.as_mut() {
            d.poll(t, &mut events)?;
        }
        if let Some(k) = keyboard.as_mut() {
            k.poll(t, &mut events)?;
        }
        for ev in &events {
            rec.record(t, ev)?;
            count += 1;
            if matches!(
                ev,
                InputEvent::KeyDown(KeyAction::Stop) | InputEvent::Disconnected { .. }
            ) {
                rec.flush()?;
                break 'outer;
            }
        }
        if !events.is_empty() {
            // Flush per batch: a Ctrl-C (SIGINT) without a keyboard loses nothing.
            rec.flush()?;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    rec.finish(now())?;
    drop(keyboard);
    eprintln!("recorded {count} events to {}", out.display());
    Ok(())
}

fn cli_config(path: &Option<PathBuf>, set: &[String]) -> Result<Config> {
    load_config(path.as_deref(), set).map_err(|e| anyhow::anyhow!("{e}"))
}

fn ctrl_c() -> Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())
        .context("SIGINT handler")?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())
        .context("SIGTERM handler")?;
    Ok(stop)
}

fn register(points: &std::path::Path, out: Option<PathBuf>) -> Result<()> {
    let (r, section) = teleop_host::ct::register_csv(points)?;
    eprintln!(
        "registration of {} fiducials: FRE {:.2} mm, leave-one-out TRE {}, no outliers",
        r.residuals_mm.len(),
        r.fre_mm,
        r.tre_loo_mm
            .map(|t| format!("{t:.2} mm"))
            .unwrap_or("n/a (3 points)".into())
    );
    let text = section.to_toml_snippet();
    match out {
        Some(p) if p.as_os_str() != "-" => {
            std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
            eprintln!(
                "wrote {} (add it to the session configuration)",
                p.display()
            );
        }
        _ => print!("{text}"),
    }
    Ok(())
}

fn demo(
    cfg: &Config,
    out: Option<PathBuf>,
    quiet: bool,
    ct: &teleop_host::ct::CtDemoArgs,
    serve: teleop_host::app::Serve,
) -> Result<()> {
    use teleop_host::app;
    let dir = out.unwrap_or_else(|| cfg.recording.directory.clone());
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = app::recording_path(&dir, "demo");
    if ct.is_ct(cfg) {
        let (cfg, target) = ct.apply(cfg);
        eprintln!("ctbot demo: loading, segmenting and placing the scan, planning ...");
        let run = app::DemoRun {
            record: Some(path),
            print_status: !quiet,
            stop: ctrl_c()?,
            ct_registration: None,
            serve,
            t0: Instant::now(),
        };
        let sp = spinner(quiet);
        let o = teleop_host::ct::run_demo(&cfg, target.as_ref(), run, &sp);
        sp.finish_and_clear();
        let o = o?;
        println!("plan");
        for line in o.summary() {
            println!("{line}");
        }
        return demo_result(&o.demo);
    }
    eprintln!(
        "ctbot demo: building the MIRD phantom scene and planning a right-upper-lobe biopsy ..."
    );
    let o = app::run_demo_serving(cfg, Some(path), !quiet, ctrl_c()?, &serve)?;
    let p = &o.plan;
    let mm = |v: f64| v * 1e3;
    println!("plan");
    println!(
        "  target            ({:.1}, {:.1}, {:.1}) mm (right upper lobe, MIRD frame)",
        mm(p.target.x),
        mm(p.target.y),
        mm(p.target.z)
    );
    println!(
        "  skin entry        ({:.1}, {:.1}, {:.1}) mm, between ribs 8 and 9",
        mm(p.entry.x),
        mm(p.entry.y),
        mm(p.entry.z)
    );
    println!(
        "  needle tilt       {:.1} deg from the anterior-posterior axis",
        p.tilt.to_degrees()
    );
    println!(
        "  depth             {:.1} mm through {}",
        mm(p.depth),
        p.crossed.join(", ")
    );
    println!(
        "  bone clearance    {:.1} mm (path to ribs, spine, heart, scapulae)",
        mm(p.bone_clearance)
    );
    demo_result(&o)
}

fn spinner(quiet: bool) -> indicatif::ProgressBar {
    if quiet {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new_spinner()
        .with_message("reading, segmenting and placing the CT");
    pb.enable_steady_tick(Duration::from_millis(100));
    pb
}

/// The result lines of a demo session.
fn demo_result(o: &teleop_host::app::DemoOutcome) -> Result<()> {
    let mm = |v: f64| v * 1e3;
    println!("result");
    match o.pilot.tip_error {
        Some(e) => println!(
            "  final tip error   {:.3} mm (measured encoders -> FK vs target)",
            mm(e)
        ),
        None => println!("  final tip error   not reached"),
    }
    if let Some(e) = o.pilot.commanded_error {
        println!("  commanded error   {:.4} mm", mm(e));
    }
    if let Some(d) = o.pilot.depth {
        println!("  depth reached     {:.1} mm below the skin", mm(d));
    }
    println!("  path clearance    {}", o.session.clearance_text());
    println!(
        "  time              {:.1} s session ({} cycles at 400 Hz, {} late), {:.1} s setup",
        o.session.duration, o.session.cycles, o.session.overruns, o.setup_s
    );
    println!(
        "  loop compute      mean {:.0} us, max {:.0} us; link latency {}",
        o.session.mean_compute_us,
        o.session.max_compute_us,
        o.session.latency_text()
    );
    if o.session.dropped_records > 0 {
        println!(
            "  recorder          {} loop records dropped (queue full)",
            o.session.dropped_records
        );
    }
    println!(
        "  board             {:?}, fault {:?}; faults seen: {}",
        o.session.board_state.unwrap_or(protocol::State::Disabled),
        o.session.board_fault.unwrap_or(protocol::FaultCode::None),
        if o.session.faults.is_empty() {
            "none".to_string()
        } else {
            o.session.faults.join("; ")
        }
    );
    for (ph, t) in &o.pilot.phases {
        println!("  phase {:12} at {t:6.2} s", format!("{ph:?}"));
    }
    if let Some(r) = &o.session.recording {
        println!("recording           {}", r.display());
    }
    if o.pilot.tip_error.is_none() {
        bail!("the demo did not reach the target");
    }
    Ok(())
}

// The flags of `ctbot teleop`, one argument each.
#[allow(clippy::too_many_arguments)]
fn teleop(
    cfg: &Config,
    mode: ModeArg,
    input: &str,
    keys: bool,
    address: Option<String>,
    duration: Option<f64>,
    out: Option<Option<PathBuf>>,
    serve: &teleop_host::app::Serve,
) -> Result<()> {
    use teleop_host::app;
    use teleop_host::input::InputGuard;
    use teleop_host::input::script::{ScriptPlayer, load_script};
    use teleop_host::session::{Mode, MultiDriver};
    if let Some(d) = duration
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration must be a positive number of seconds, got {d}");
    }
    let settings = app::settings(cfg)?;
    let mut sources: Vec<Box<dyn InputSource>> = Vec::new();
    let mut end = None;
    match input {
        "spacenav" => sources.extend(open_device(cfg, RecordDevice::Spacenav)?),
        "hid" => sources.extend(open_device(cfg, RecordDevice::Hid)?),
        "keyboard" => {}
        s if s.starts_with("script:") => {
            let path = PathBuf::from(&s["script:".len()..]);
            let script = load_script(&path)?;
            end = script.end;
            sources.push(Box::new(ScriptPlayer::new(script)));
        }
        other => bail!("--input must be spacenav, hid, keyboard or script:FILE, got '{other}'"),
    }
    if input == "keyboard" || keys {
        sources.push(Box::new(KeyboardSource::open(
            settings.key_map.clone(),
            settings.keyboard_hold_s,
        )?));
    }
    eprintln!("ctbot teleop: building the collision scene ...");
    let app::SessionScene {
        scene,
        ct_registration,
        planner,
    } = app::build_session(cfg)?;
    let (mode, board, addr, key) = match mode {
        ModeArg::Sim => {
            let key = app::random_key()?;
            let b = app::start_sim_board(&key)?;
            let a = b.local_addr().to_string();
            (Mode::Sim, Some(b), a, key)
        }
        m => {
            let key = app::link_key(cfg)?;
            let a = address.unwrap_or_else(|| format!("{}:{}", cfg.link.address, cfg.link.port));
            (
                if m == ModeArg::Robot {
                    Mode::Robot
                } else {
                    Mode::Mirror
                },
                None,
                a,
                key,
            )
        }
    };
    let record = match out {
        None => None,
        Some(dir) => {
            let dir = dir.unwrap_or_else(|| cfg.recording.directory.clone());
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            Some(app::recording_path(&dir, "session"))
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
            max_duration: duration.unwrap_or(f64::INFINITY),
            print_status: true,
            stop: ctrl_c()?,
        },
    );
    opts.ct_registration = ct_registration;
    let mut driver = MultiDriver::new(sources, end);
    let guard = InputGuard::new(settings.guard.clone());
    eprintln!("arm with the arm key, hold the deadman, stop with Esc/Space/Ctrl-C");
    let r = app::run_session(opts, &mut driver, guard, planner, serve)?;
    drop(board);
    println!(
        "session {:.1} s, {} cycles ({} late), min clearance {}, link latency {}",
        r.duration,
        r.cycles,
        r.overruns,
        r.clearance_text(),
        r.latency_text()
    );
    if r.dropped_records > 0 {
        println!(
            "recorder: {} loop records dropped (queue full)",
            r.dropped_records
        );
    }
    for f in &r.faults {
        println!("fault: {f}");
    }
    if let Some(p) = &r.recording {
        println!("recording {}", p.display());
    }
    Ok(())
}
