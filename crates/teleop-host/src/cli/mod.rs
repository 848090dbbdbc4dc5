//! The `ctbot` command line: one flag struct per subcommand (clap derive), the analyses'
//! flags owned by their crates and flattened in, and the run of each host subcommand.
//! `main.rs` only parses and dispatches.
//!
//! Output conventions: results on standard output, progress and the live status line on
//! standard error (redrawn in place only on a terminal), Display (never Debug) for
//! people, output folders created before any long work (or an error naming them).

mod session;
mod tools;

#[allow(unused_imports)]
use std::io::Write as _;

pub use session::{DemoArgs, ReplayArgs, TeleopArgs, demo, replay, teleop};
pub use tools::{
    CalibrateArgs, ConfigArgs, RecordDevice, RecordInputArgs, RegisterArgs, SweepArgs,
    SweepCommand, UrdfArgs, calibrate, config, record_input, register, sweep, urdf,
};

use crate::config::{Config, load_config};
use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};

/// `ctbot`'s flags: the global configuration, then one subcommand.
#[derive(Parser, Debug)]
#[command(
    name = "ctbot",
    version,
    about = "Teleoperation host of the CT-bore needle robot"
)]
pub struct Cli {
    /// The session configuration and its overrides.
    #[command(flatten)]
    pub global: Global,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The flags every subcommand takes: the session configuration.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct Global {
    /// Configuration file (TOML); defaults apply when omitted.
    #[arg(long, short = 'c', global = true)]
    pub config: Option<PathBuf>,
    /// Override a configuration key, e.g. --set devices.spacenav.deadzone=0.1 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", global = true)]
    pub set: Vec<String>,
}

impl Global {
    /// The configuration: the file (if any) with the overrides applied, validated.
    pub fn load(&self) -> Result<Config> {
        load_config(self.config.as_deref(), &self.set).map_err(|e| anyhow::anyhow!("{e}"))
    }
}

/// The subcommands.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// The main job: a scripted, simulated biopsy approach on the MIRD phantom (plan a
    /// needle path to the right upper lobe between two ribs, align, insert to depth,
    /// retract) through the real board daemon with its mock FPGA; prints the result and
    /// where the MCAP recording is.
    Demo(DemoArgs),
    /// Teleoperate: the real board (robot), the real board mirrored by the simulation
    /// (mirror), or the board daemon with its mock FPGA (sim).
    Teleop(TeleopArgs),
    /// Replay a session recording through the teleoperation loop and check that it
    /// reproduces the recorded commanded joints.
    Replay(ReplayArgs),
    /// Plan needle paths to a target in a CT scan (DICOM folder, NRRD or NIfTI).
    Plan(imaging::cli::Args),
    /// Robot-to-CT registration from paired fiducials: a CSV with one pair a line,
    /// robot x,y,z (needle tip from FK, base frame, m) then image x,y,z (LPS mm); prints
    /// FRE, leave-one-out TRE and outliers and writes the `[registration]` section of the
    /// session configuration (refused when a fiducial is an outlier).
    Register(RegisterArgs),
    /// Kinematic calibration from measured tip positions (an optical tracker's CSV: one
    /// sample a line, q1..q7 in m and rad, then the tip x,y,z in m in the tracker's
    /// frame): fits the DH rows, joint offsets, tool and tracker frame by
    /// Levenberg-Marquardt and writes the corrected `[robot]` section.
    Calibrate(CalibrateArgs),
    /// The collision-free workspace analysis (the paper's experiment 1).
    Workspace(collision::cli::Args),
    /// The paper's experiments on the dynamic twin (repeatability, accuracy, loads,
    /// workspace, cones).
    Experiments(experiments::cli::Args),
    /// Design and placement sweeps: runs the Python module `ctbot.sweep` (docs/SWEEPS.md).
    Sweep(SweepArgs),
    /// Write the robot as URDF (kinematic chain, joint limits, collision geometry).
    Urdf(UrdfArgs),
    /// Print the documented default configuration, or check a configuration (--check).
    Config(ConfigArgs),
    /// Record live input into a script file (the scripted-input format).
    RecordInput(RecordInputArgs),
    /// A DICOM storage node (C-ECHO, C-STORE of CT images): writes each series under
    /// `OUT/<SeriesInstanceUID>/` and prints one line per completed series.
    Receive(procedure::cli::ReceiveArgs),
    /// Find an inserted needle in a check scan: tip, axis, skin entry (JSON).
    LocateNeedle(procedure::cli::LocateArgs),
    /// A simulated CT-guided biopsy end to end: planning scan, alignment, insertion in
    /// steps, check scans over DICOM, needle localisation, correction, confirmation
    /// (docs/PROCEDURE.md).
    Procedure(procedure::cli::ProcedureArgs),
    /// Read a respiratory surrogate (a tracked marker over OpenIGTLink, a UDP stream, a
    /// CSV file) through the online estimator and the gate: the breath's period and
    /// amplitude, and the gate opening at end-expiration.
    Surrogate(procedure::cli::SurrogateArgs),
}

/// SIGINT and SIGTERM as a flag the session polls (it stops at its next cycle, flushing
/// the recording).
pub fn stop_on_signals() -> Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone()).context("installing a signal handler")?;
    }
    Ok(stop)
}

/// Creates the folder `dir` (and its parents) for the output of `flag`, or says which
/// folder could not be made and why.
pub fn output_dir(flag: &str, dir: &Path) -> Result<()> {
    if dir.as_os_str().is_empty() {
        return Ok(());
    }
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{flag}: cannot create the folder {}", dir.display()))
}

/// Writes `text` to `out` ("-" or `None`: standard output), creating its folder first;
/// says what it wrote on standard error, with `what` after the path.
pub fn write_text(flag: &str, out: Option<&Path>, text: &str, what: &str) -> Result<()> {
    match out {
        Some(p) if p.as_os_str() != "-" => {
            if let Some(d) = p.parent() {
                output_dir(flag, d)?;
            }
            std::fs::write(p, text).with_context(|| format!("writing {}", p.display()))?;
            eprintln!("wrote {}{what}", p.display());
        }
        _ => print!("{text}"),
    }
    Ok(())
}

/// `--json FILE`: a command's results as JSON beside the summary for people.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct JsonArg {
    /// Also write the results as JSON to this file ("-": standard output; the summary
    /// for people then goes to standard error).
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

impl JsonArg {
    /// Creates the JSON file's folder now, before any long work.
    pub fn prepare(&self) -> Result<()> {
        match self.json.as_deref().and_then(Path::parent) {
            Some(d) if self.json.as_deref() != Some(Path::new("-")) => output_dir("--json", d),
            _ => Ok(()),
        }
    }

    /// Where the summary for people goes: standard error when the JSON takes standard
    /// output, otherwise standard output.
    pub fn human(&self) -> Box<dyn std::io::Write> {
        if self.json.as_deref() == Some(Path::new("-")) {
            Box::new(std::io::stderr())
        } else {
            Box::new(std::io::stdout())
        }
    }

    /// Writes `v` (pretty) if `--json` was given.
    pub fn write(&self, v: &serde_json::Value) -> Result<()> {
        let Some(p) = &self.json else {
            return Ok(());
        };
        let text = serde_json::to_string_pretty(v)? + "\n";
        write_text("--json", Some(p), &text, " (results as JSON)")
    }
}

/// `writeln!` for a command's summary; a closed output (a pipe that went away) is not an
/// error of the command.
macro_rules! say {
    ($w:expr, $($arg:tt)*) => {{
        let _ = writeln!($w, $($arg)*);
    }};
}
pub(crate) use say;

/// A positive, finite number of seconds for `--duration`.
pub fn positive_seconds(s: &str) -> std::result::Result<f64, String> {
    let d: f64 = s.parse().map_err(|e| format!("{s:?}: {e}"))?;
    if d.is_finite() && d > 0.0 {
        Ok(d)
    } else {
        Err(format!("must be a positive number of seconds, got {s}"))
    }
}
