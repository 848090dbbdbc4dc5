//! `ctbot register`, `calibrate`, `urdf`, `config`, `sweep` and `record-input`.

use super::{Global, positive_seconds, write_text};
use crate::config::{Config, default_toml};
use crate::input::keyboard::KeyboardSource;
use crate::input::script::ScriptRecorder;
use crate::input::spacenav::SpacenavClient;
use crate::input::{InputEvent, InputSource, KeyAction};
use anyhow::{Context, Result, bail};
use clap::{Subcommand, ValueEnum};
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Flags of `ctbot register`.
#[derive(clap::Args, Debug, Clone)]
pub struct RegisterArgs {
    /// The CSV of paired points.
    #[arg(long)]
    pub points: PathBuf,
    /// Write the `[registration]` TOML snippet here ("-" or omitted: standard output).
    #[arg(long, short = 'o')]
    pub out: Option<PathBuf>,
}

/// Flags of `ctbot calibrate`.
#[derive(clap::Args, Debug, Clone)]
pub struct CalibrateArgs {
    /// The measurements: a CSV with one sample a line, q1..q7 (m, rad; the robot's
    /// encoders) then the needle tip x, y, z (m, in the tracker's frame).
    #[arg(long)]
    pub samples: PathBuf,
    /// Write the corrected `[robot]` section here ("-" or omitted: standard output).
    #[arg(long, short = 'o')]
    pub out: Option<PathBuf>,
    /// Also write the fit as JSON: every parameter's correction, held or identified, the
    /// tracker transform and the residuals.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Flags of `ctbot urdf`.
#[derive(clap::Args, Debug, Clone)]
pub struct UrdfArgs {
    /// Output file ("-" or omitted: standard output).
    #[arg(long, short = 'o')]
    pub out: Option<PathBuf>,
}

/// Flags of `ctbot config`.
#[derive(clap::Args, Debug, Clone)]
pub struct ConfigArgs {
    /// Validate the configuration given with --config (and --set) instead of printing.
    #[arg(long)]
    pub check: bool,
}

/// Flags of `ctbot sweep`, those of the Python module `ctbot.sweep` (checked there too).
#[derive(clap::Args, Debug, Clone)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct SweepArgs {
    /// `bench`: the executors' throughput instead of a sweep.
    #[command(subcommand)]
    pub command: Option<SweepCommand>,
    /// The sweep spec (TOML).
    #[arg(required = true)]
    pub spec: Option<PathBuf>,
    /// Output directory (default: SPEC without .toml + '-sweep').
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Run as Ray tasks: 'local', 'auto' or a cluster address (default: $RAY_ADDRESS).
    #[arg(long, value_name = "ADDRESS", conflicts_with = "local")]
    pub ray: Option<String>,
    /// Local worker processes even when RAY_ADDRESS is set.
    #[arg(long)]
    pub local: bool,
    /// Local worker processes (default: cores / sweep.threads).
    #[arg(long, allow_negative_numbers = true)]
    pub workers: Option<i64>,
    /// Rerun the points recorded as failed.
    #[arg(long)]
    pub retry_failed: bool,
    /// Run at most this many new points.
    #[arg(long, allow_negative_numbers = true)]
    pub limit: Option<i64>,
    /// List the design points and exit.
    #[arg(long)]
    pub dry_run: bool,
    /// Skip the plots and the best points' outputs.
    #[arg(long)]
    pub no_report: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// The subcommand of `ctbot sweep`.
#[derive(Subcommand, Debug, Clone)]
pub enum SweepCommand {
    /// Throughput per core and overhead per task of the local and the Ray executor, side
    /// by side.
    Bench {
        /// Processes / Ray CPUs (default: all cores).
        #[arg(long)]
        workers: Option<u32>,
        /// Design points per executor.
        #[arg(long, default_value_t = 8)]
        points: u32,
        /// Workspace samples per point.
        #[arg(long, default_value_t = 20_000)]
        n: u64,
        /// Empty tasks for the overhead.
        #[arg(long, default_value_t = 200)]
        noop: u32,
        /// Ray cluster (default: start one here).
        #[arg(long, value_name = "ADDRESS", default_value = "local")]
        ray: String,
    },
}

impl SweepArgs {
    /// The arguments of `python3 -m ctbot.sweep`, as its own parser reads them.
    pub fn python_argv(&self) -> Vec<std::ffi::OsString> {
        let mut v: Vec<std::ffi::OsString> = Vec::new();
        let opt = |v: &mut Vec<std::ffi::OsString>, flag: &str, value: Option<String>| {
            if let Some(x) = value {
                v.push(flag.into());
                v.push(x.into());
            }
        };
        if let Some(SweepCommand::Bench {
            workers,
            points,
            n,
            noop,
            ray,
        }) = &self.command
        {
            v.push("bench".into());
            opt(&mut v, "--workers", workers.map(|w| w.to_string()));
            opt(&mut v, "--points", Some(points.to_string()));
            opt(&mut v, "--n", Some(n.to_string()));
            opt(&mut v, "--noop", Some(noop.to_string()));
            opt(&mut v, "--ray", Some(ray.clone()));
            return v;
        }
        if let Some(s) = &self.spec {
            v.push(s.into());
        }
        if let Some(o) = &self.out {
            v.push("--out".into());
            v.push(o.into());
        }
        opt(&mut v, "--ray", self.ray.clone());
        opt(&mut v, "--workers", self.workers.map(|w| w.to_string()));
        opt(&mut v, "--limit", self.limit.map(|w| w.to_string()));
        for (on, flag) in [
            (self.local, "--local"),
            (self.retry_failed, "--retry-failed"),
            (self.dry_run, "--dry-run"),
            (self.no_report, "--no-report"),
            (self.quiet, "--quiet"),
        ] {
            if on {
                v.push(flag.into());
            }
        }
        v
    }
}

/// Flags of `ctbot record-input`.
#[derive(clap::Args, Debug, Clone)]
pub struct RecordInputArgs {
    /// Device to record.
    #[arg(long, value_enum, default_value_t = RecordDevice::Spacenav)]
    pub input: RecordDevice,
    /// Also read command keys from the terminal (raw mode).
    #[arg(long)]
    pub keys: bool,
    /// Output script file ("-" for standard output).
    #[arg(long, short = 'o')]
    pub out: PathBuf,
    /// Stop after this many seconds (default: until the stop key or the device is gone).
    #[arg(long, value_parser = positive_seconds)]
    pub duration: Option<f64>,
}

/// The input device of `ctbot record-input`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum RecordDevice {
    /// spacenavd socket.
    Spacenav,
    /// Direct HID.
    Hid,
    /// Keyboard only.
    Keyboard,
}

/// `ctbot register`: the registration from paired fiducials, as a config section.
pub fn register(_g: &Global, a: &RegisterArgs) -> Result<()> {
    let (r, section) = crate::ct::register_csv(&a.points)?;
    eprintln!(
        "registration of {} fiducials: FRE {:.2} mm, leave-one-out TRE {}, no outliers",
        r.residuals_mm.len(),
        r.fre_mm,
        r.tre_loo_mm
            .map(|t| format!("{t:.2} mm"))
            .unwrap_or("n/a (3 points)".into())
    );
    write_text(
        "--out",
        a.out.as_deref(),
        &section.to_toml_snippet(),
        " (add it to the session configuration)",
    )
}

/// `ctbot calibrate`: the configured robot model fitted to measured tip positions
/// (`calibration`); writes the corrected `[robot]` section.
pub fn calibrate(g: &Global, a: &CalibrateArgs) -> Result<()> {
    let cfg = g.load()?;
    let samples = calibration::read_samples(&a.samples)?;
    let o = calibration::CalibrationOptions::default();
    let c = calibration::calibrate(&cfg.robot, &samples, &o)
        .with_context(|| a.samples.display().to_string())?;
    let identified = c.parameters.iter().filter(|p| p.identified).count();
    eprintln!(
        "calibration of {} samples: tip RMS {:.3} mm with the configured model (best tracker frame), {:.3} mm after (max {:.3} mm); {identified} of {} parameters identified",
        samples.len(),
        c.rms_before_mm,
        c.rms_after_mm,
        c.max_after_mm,
        c.parameters.len()
    );
    let mut dh: Vec<&calibration::Parameter> = c
        .parameters
        .iter()
        .filter(|p| {
            p.identified && !p.name.starts_with("tracker") && !p.name.ends_with("compliance")
        })
        .collect();
    dh.sort_by(|x, y| {
        calibration::as_mm(y, o.lever_m)
            .abs()
            .total_cmp(&calibration::as_mm(x, o.lever_m).abs())
    });
    let show = |p: &calibration::Parameter| {
        if p.name.ends_with("alpha") || p.name.ends_with("theta") {
            format!("{} {:+.4} deg", p.name, p.correction.to_degrees())
        } else {
            format!("{} {:+.4} mm", p.name, p.correction * 1e3)
        }
    };
    eprintln!(
        "largest corrections: {}",
        dh.iter()
            .take(8)
            .map(|p| show(p))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let held: Vec<&str> = c
        .parameters
        .iter()
        .filter(|p| !p.identified && !p.name.ends_with("compliance"))
        .map(|p| p.name.as_str())
        .collect();
    eprintln!(
        "held at the configured values (tip positions cannot tell them apart from the others): {}",
        held.join(", ")
    );
    let compliances: Vec<String> = c
        .parameters
        .iter()
        .filter(|p| p.identified && p.name.ends_with("compliance"))
        .map(|p| format!("{} {:.4e}", p.name, p.correction))
        .collect();
    if compliances.is_empty() {
        eprintln!("no joint efforts in the samples: the joints' compliances are not fitted");
    } else {
        eprintln!(
            "joint compliances (m/N, rad/Nm; the encoders read q + c tau): {}",
            compliances.join(", ")
        );
    }
    if let Some(j) = &a.json {
        let doc = serde_json::json!({
            "samples": samples.len(),
            "rms_before_mm": c.rms_before_mm,
            "rms_after_mm": c.rms_after_mm,
            "max_after_mm": c.max_after_mm,
            "evaluations": c.evaluations,
            "tracker_rotation_vector": c.tracker_rotation.scaled_axis().as_slice(),
            "tracker_translation_m": c.tracker_translation.as_slice(),
            "compliance": c.compliance,
            "parameters": c.parameters,
        });
        write_text(
            "--json",
            Some(j.as_path()),
            &serde_json::to_string_pretty(&doc)?,
            "",
        )?;
    }
    #[derive(serde::Serialize)]
    struct Robot {
        robot: kinematics::ModelParams,
    }
    let text = format!(
        "# ctbot calibrate: {} samples of {}, tip RMS {:.3} mm -> {:.3} mm\n{}",
        samples.len(),
        a.samples.display(),
        c.rms_before_mm,
        c.rms_after_mm,
        toml::to_string(&Robot { robot: c.params })?
    );
    write_text(
        "--out",
        a.out.as_deref(),
        &text,
        " (replace the configuration's [robot] section with it)",
    )
}

/// `ctbot urdf`: the configured robot as URDF.
pub fn urdf(g: &Global, a: &UrdfArgs) -> Result<()> {
    let text = crate::app::urdf(&g.load()?)?;
    write_text("--out", a.out.as_deref(), &text, "")
}

/// `ctbot config`: the default configuration, or a check of the given one.
pub fn config(g: &Global, a: &ConfigArgs) -> Result<()> {
    if a.check {
        g.load()?;
        println!(
            "configuration OK{}",
            g.config
                .as_ref()
                .map(|p| format!(": {}", p.display()))
                .unwrap_or_default()
        );
    } else {
        print!("{}", default_toml());
    }
    Ok(())
}

/// `ctbot sweep ARGS`: runs `python3 -m ctbot.sweep ARGS` (or `$CTBOT_PYTHON`), after
/// checking that the interpreter can import the module, and exits with its status.
pub fn sweep(_g: &Global, a: &SweepArgs) -> Result<()> {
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
    let mut cmd = Proc::new(&py);
    // A [procedure] spec runs this binary's `procedure` (ctbot.sweep.procedure).
    if std::env::var_os("CTBOT_BIN").is_none()
        && let Ok(exe) = std::env::current_exe()
    {
        cmd.env("CTBOT_BIN", exe);
    }
    let status = cmd
        .args(["-m", "ctbot.sweep"])
        .args(a.python_argv())
        .status()
        .with_context(|| format!("running {} -m ctbot.sweep", py.to_string_lossy()))?;
    std::process::exit(status.code().unwrap_or(1));
}

/// Opens the input device (none for the keyboard alone), saying what it found.
pub(super) fn open_device(
    cfg: &Config,
    input: RecordDevice,
) -> Result<Option<Box<dyn InputSource>>> {
    Ok(match input {
        RecordDevice::Spacenav => {
            let c = SpacenavClient::connect(&crate::app::settings(cfg)?.spacenav)
                .context("connecting to spacenavd (is it running? see devices.spacenav.socket)")?;
            let info = c.info();
            let count = |n: Option<i32>| n.map_or_else(|| "?".to_string(), |a| a.to_string());
            eprintln!(
                "spacenavd protocol {}, device {}, {} axes, {} buttons",
                c.protocol(),
                info.name.as_deref().unwrap_or("unknown"),
                count(info.axes),
                count(info.buttons),
            );
            Some(Box::new(c))
        }
        RecordDevice::Hid => Some(open_hid(cfg)?),
        RecordDevice::Keyboard => None,
    })
}

#[cfg(feature = "hid")]
fn open_hid(cfg: &Config) -> Result<Box<dyn InputSource>> {
    use crate::input::hid::{HidOptions, HidSource};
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

/// `ctbot record-input`: live input written as a script until the stop key, the device's
/// end or `--duration`.
pub fn record_input(g: &Global, a: &RecordInputArgs) -> Result<()> {
    let cfg = g.load()?;
    let out = &a.out;
    let writer: Box<dyn Write> = if out.as_os_str() == "-" {
        Box::new(std::io::stdout())
    } else {
        if let Some(d) = out.parent() {
            super::output_dir("--out", d)?;
        }
        Box::new(std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?)
    };
    let mut device = open_device(&cfg, a.input)?;
    let mut keyboard = if a.keys || a.input == RecordDevice::Keyboard {
        let s = crate::app::settings(&cfg)?;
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
        if a.duration.is_some_and(|d| t >= d) {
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
