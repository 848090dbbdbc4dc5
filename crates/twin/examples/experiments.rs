//! `ctbot experiments` without the host: `cargo run -p twin --example experiments --
//! cones --vertices 40`.

use clap::Parser;

fn main() -> anyhow::Result<()> {
    twin::cli::run(&twin::cli::Args::parse())
}
