//! Step response of every axis with the default gains on the mock plant (simulated
//! time): `cargo run --release -p hps-controller --example step_response`.
#![allow(clippy::needless_range_loop)]

use hps_controller::config::Config;
use hps_controller::sim::step_response;

fn main() {
    let mut cfg = Config::default();
    // Measure the spare axis too.
    cfg.control.enabled_mask = 0xFF;
    println!(
        "| axis | step (counts) | rise 10-90 % (ms) | overshoot (%) | settling 2 % (ms) | steady-state error (counts) |"
    );
    println!("|---|---|---|---|---|---|");
    for axis in 0..8 {
        for step in [100.0, 1000.0, 10_000.0] {
            let r = step_response(&cfg, axis, step, 1000);
            println!(
                "| {} | {} | {:.1} | {:.1} | {:.1} | {:.0} |",
                axis + 1,
                step,
                r.rise_time_s * 1e3,
                r.overshoot * 100.0,
                r.settling_time_s * 1e3,
                r.steady_state_error
            );
        }
    }
    shaped_move(&cfg);
}

/// A 100 000-count move of all axes through the setpoint rate limiter.
fn shaped_move(cfg: &Config) {
    use hps_controller::shared::Action;
    use hps_controller::sim::Sim;
    let mut sim = Sim::new(cfg);
    sim.action(Action::Arm);
    let goal = [100_000i64; 8];
    sim.targets(goal, 0xFF);
    let mut max_fe = [0i64; 8];
    let mut done = [None; 8];
    for k in 1..=2000 {
        let s = sim.step().status;
        for i in 0..8 {
            max_fe[i] = max_fe[i].max((s.setpoint[i] - s.position[i]).abs());
            if done[i].is_none() && (s.position[i] - goal[i]).abs() <= 5 {
                done[i] = Some(k);
            }
        }
    }
    println!();
    println!(
        "| axis | 100 000-count shaped move: time to within 5 counts (ms) | largest following error (counts) |"
    );
    println!("|---|---|---|");
    for i in 0..8 {
        println!(
            "| {} | {} | {} |",
            i + 1,
            done[i].map(|k| k.to_string()).unwrap_or("-".into()),
            max_fe[i]
        );
    }
}
