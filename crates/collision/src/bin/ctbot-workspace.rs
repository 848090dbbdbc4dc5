//! `ctbot-workspace`: the collision-free workspace analysis of the paper (experiment 1)
//! on the MIRD phantom or a user's mesh, with a progress bar and a summary.
//!
//! ```text
//! ctbot-workspace --out out/ws                 # default N = 1.77e6, MIRD phantom
//! ctbot-workspace -n 100000 --mesh body.stl --units millimetres --bore-radius 0.35
//! ctbot-workspace --print-config > scene.toml  # then --config scene.toml
//! ```

fn main() -> std::process::ExitCode {
    collision::cli::main_with(std::env::args_os())
}
