//! `ctbot`: the command-line program of the teleoperation host. It parses and dispatches;
//! every subcommand's flags and run live with the job (`teleop_host::cli`, and the
//! analyses' crates for `plan`, `workspace` and `experiments`).

use clap::Parser;
use teleop_host::cli::{self, Cli, Command};

fn main() -> anyhow::Result<()> {
    let Cli { global: g, command } = Cli::parse();
    match &command {
        Command::Demo(a) => cli::demo(&g, a),
        Command::Teleop(a) => cli::teleop(&g, a),
        Command::Replay(a) => cli::replay(&g, a),
        Command::Plan(a) => imaging::cli::run(a),
        Command::Register(a) => cli::register(&g, a),
        Command::Calibrate(a) => cli::calibrate(&g, a),
        Command::Workspace(a) => collision::cli::run(a),
        Command::Experiments(a) => experiments::cli::run(a),
        Command::Sweep(a) => cli::sweep(&g, a),
        Command::Urdf(a) => cli::urdf(&g, a),
        Command::Config(a) => cli::config(&g, a),
        Command::RecordInput(a) => cli::record_input(&g, a),
        Command::Receive(a) => procedure::cli::receive(a, cli::stop_on_signals()?),
        Command::LocateNeedle(a) => procedure::cli::locate(a),
        Command::Procedure(a) => procedure::cli::procedure(a),
        Command::Surrogate(a) => procedure::cli::surrogate(a),
    }
}
