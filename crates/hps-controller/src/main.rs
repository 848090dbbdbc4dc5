//! `hps-controller`: the board daemon.
//!
//! ```text
//! hps-controller print-default-config > /etc/ctbot/hps.toml
//! hps-controller --config /etc/ctbot/hps.toml --fpga devmem
//! HPS_CONTROLLER_KEY=$(cat psk.hex) hps-controller --fpga mock   # laptop sim
//! ```
//!
//! The pre-shared key comes from `server.key_file` (mode 0600) or the environment
//! variable `HPS_CONTROLLER_KEY`, never from the command line. Exit status 70 after a
//! panic in the real-time thread (the PWM was cut in that cycle).

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use hps_controller::config::{Config, RtPolicy};
use hps_controller::daemon::{DaemonHandle, SimParts, sim_board, start};
use hps_controller::fpga::FpgaBoard;
use hps_controller::fpga::mmap::MappedRegisters;
use hps_controller::hal::Board;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "hps-controller",
    version,
    about = "Board daemon of the CT-bore needle robot"
)]
struct Cli {
    /// TOML configuration (defaults apply to missing fields).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Register backend: devmem, file:PATH or mock.
    #[arg(long, default_value = "devmem")]
    fpga: String,
    /// What the mock FPGA's motors drive: lumped (an inertia per axis) or rapier (the
    /// robot's dynamic twin; needs the `rapier` feature).
    #[arg(long, default_value = "lumped")]
    plant: String,
    /// Listen address (overrides server.bind).
    #[arg(long)]
    bind: Option<String>,
    /// Real-time policy (overrides rt.policy).
    #[arg(long, value_enum)]
    rt: Option<RtArg>,
    /// Write the bound address to this file once listening (for scripts and tests).
    #[arg(long)]
    addr_file: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Option<Cmd>,
}

/// Exit status after a panic in the real-time thread.
const EXIT_RT_PANIC: i32 = 70;

#[derive(Clone, Copy, clap::ValueEnum)]
enum RtArg {
    Enforce,
    BestEffort,
    Off,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the default configuration as TOML and exit.
    PrintDefaultConfig,
}

fn run<B: Board + Send + 'static>(
    cfg: &Config,
    key: Vec<u8>,
    board: B,
    sim: Option<SimParts>,
    cli: &Cli,
) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    // The handlers only set a flag (async-signal-safe); all work happens below.
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())
        .context("SIGINT handler")?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())
        .context("SIGTERM handler")?;
    let handle: DaemonHandle<B> = start(cfg, key, board, sim).context("starting the daemon")?;
    let rt = handle.rt();
    eprintln!(
        "hps-controller: listening on {} (SCHED_FIFO {}, mlockall {}, affinity {})",
        handle.local_addr(),
        rt.fifo,
        rt.mlock,
        rt.affinity
    );
    if let Some(p) = &cli.addr_file {
        std::fs::write(p, handle.local_addr().to_string())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    while !stop.load(Ordering::Relaxed) {
        if let Some(end) = handle.wait_loop_end(Duration::from_millis(20)) {
            eprintln!(
                "hps-controller: real-time thread ended ({end:?}); PWM cut and drives disabled, exiting"
            );
            std::process::exit(EXIT_RT_PANIC);
        }
    }
    eprintln!("hps-controller: signal received, shutting down");
    let exit = handle
        .shutdown()
        .context("control loop did not exit cleanly")?;
    let s = &exit.stats;
    eprintln!(
        "hps-controller: stopped after {} cycles; mean period {:.1} us, p99 lateness {} us, max lateness {} us, {} overruns; final state {:?}, PWM {:?}",
        s.cycles(),
        s.mean_period_ns() / 1e3,
        s.lateness_quantile_ns(0.99) / 1000,
        s.lateness_max_ns() / 1000,
        s.overruns(),
        exit.last.status.state,
        exit.last.status.pwm
    );
    // Registers are unmapped here, after every thread has been joined.
    drop(exit);
    Ok(())
}

#[cfg(feature = "rapier")]
fn rapier_board(cfg: &Config) -> Result<(hps_controller::daemon::SimBoard, SimParts)> {
    let plant = hps_controller::twin_plant::TwinPlant::new(&cfg.mock).context("the twin")?;
    Ok(hps_controller::daemon::sim_board_with_plant(
        cfg,
        Box::new(plant),
    ))
}

#[cfg(not(feature = "rapier"))]
fn rapier_board(_cfg: &Config) -> Result<(hps_controller::daemon::SimBoard, SimParts)> {
    bail!(
        "--plant rapier: this hps-controller was built without the `rapier` feature (cargo build -p hps-controller --features rapier)"
    )
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    if let Some(Cmd::PrintDefaultConfig) = cli.cmd {
        print!("{}", Config::default_toml());
        return Ok(());
    }
    let mut cfg = match &cli.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    if let Some(b) = &cli.bind {
        cfg.server.bind = b.clone();
    }
    if let Some(r) = cli.rt {
        cfg.rt.policy = match r {
            RtArg::Enforce => RtPolicy::Enforce,
            RtArg::BestEffort => RtPolicy::BestEffort,
            RtArg::Off => RtPolicy::Off,
        };
    }
    cfg.validate()?;
    let key = cfg.load_key()?;
    match cli.fpga.as_str() {
        "devmem" => {
            let board = FpgaBoard::new(MappedRegisters::devmem()?, true)?;
            run(&cfg, key, board, None, &cli)
        }
        "mock" => {
            let (board, sim) = match cli.plant.as_str() {
                "lumped" => sim_board(&cfg),
                "rapier" => rapier_board(&cfg)?,
                other => bail!("--plant must be lumped or rapier (got {other:?})"),
            };
            run(&cfg, key, board, Some(sim), &cli)
        }
        other => match other.strip_prefix("file:") {
            Some(path) => {
                let board = FpgaBoard::new(MappedRegisters::file(path.as_ref())?, false)?;
                run(&cfg, key, board, None, &cli)
            }
            None => bail!("--fpga must be devmem, file:PATH or mock (got {other:?})"),
        },
    }
}
