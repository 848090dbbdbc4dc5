//! `ctbot experiments <name>`: runs one of the paper's experiments on the twin and
//! writes its report.

use crate::{Options, run as run_experiment};
use clap::Parser;
use std::path::PathBuf;

/// Flags of `ctbot experiments`.
#[derive(Parser, Debug)]
#[command(about = "The paper's experiments on the dynamic twin")]
pub struct Args {
    /// repeatability, accuracy, loads, workspace, cones or fit.
    pub name: String,
    /// Report root; the report goes to `OUT/<name>/`.
    #[arg(long, short = 'o', default_value = "experiments")]
    pub out: PathBuf,
    /// Poses (repeatability, <= 64), grid side (accuracy) or samples (loads, workspace,
    /// cones).
    #[arg(long)]
    pub size: Option<usize>,
    /// Repetitions (repeatability).
    #[arg(long)]
    pub reps: Option<usize>,
    /// Seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Transmission compliance scale (1: the twin's numbers; 0: rigid).
    #[arg(long)]
    pub compliance: Option<f64>,
    /// Skin vertices over the lungs of the exact map (cones; default all).
    #[arg(long)]
    pub vertices: Option<usize>,
    /// Direction bins of the exact map (cones; default all 71).
    #[arg(long)]
    pub bins: Option<usize>,
    /// Skip the error budget (repeatability, accuracy): the experiment once, not once per
    /// source.
    #[arg(long)]
    pub no_budget: bool,
}

/// Runs the command.
pub fn run(a: &Args) -> anyhow::Result<()> {
    let opts = Options {
        size: a.size,
        reps: a.reps,
        seed: a.seed,
        compliance: a.compliance,
        vertices: a.vertices,
        bins: a.bins,
        budget: a.no_budget.then_some(false),
    };
    run_experiment(&a.name, &a.out, &opts)?;
    let dir = a.out.join(&a.name);
    print!(
        "{}",
        std::fs::read_to_string(dir.join("report.md")).unwrap_or_default()
    );
    eprintln!("report in {}", dir.display());
    Ok(())
}
