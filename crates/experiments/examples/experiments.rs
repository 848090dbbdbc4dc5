//! `ctbot experiments` without the host: `cargo run -p experiments --example experiments --
//! cones --vertices 40`.

use clap::Parser;

fn main() -> anyhow::Result<()> {
    experiments::cli::run(&experiments::cli::Args::parse())
}
