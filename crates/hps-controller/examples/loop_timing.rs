//! Real-time loop timing over N seconds (default 10) at 1 kHz on the simulated board:
//! `cargo run --release -p hps-controller --example loop_timing -- [seconds] [enforce|best-effort|off]`.
//! Prints mean period, lateness p50/p99/p99.9/max, overruns and the largest compute
//! time of a cycle.

use hps_controller::config::{Config, RtPolicy};
use hps_controller::control::Controller;
use hps_controller::daemon::sim_board;
use hps_controller::rt::spawn_loop;
use hps_controller::shared::{Action, CommandSnapshot, LoopStatus, triple_buffer};
use std::time::Duration;

fn main() {
    let mut args = std::env::args().skip(1);
    let secs: f64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(10.0);
    let policy = match args.next().as_deref() {
        Some("enforce") => RtPolicy::Enforce,
        Some("off") => RtPolicy::Off,
        _ => RtPolicy::BestEffort,
    };
    let mut cfg = Config::default();
    cfg.rt.policy = policy;
    cfg.rt.overrun_streak_limit = 0;
    cfg.control.comm_timeout_ms = 1.0e9;
    let (mut board, sim) = sim_board(&cfg);
    let mut ctl = Controller::new(&cfg);
    ctl.calibrate_currents(&mut board).expect("calibration");
    let (mut cmd_w, cmd_r) = triple_buffer(CommandSnapshot::default());
    let (st_w, mut st_r) = triple_buffer(LoopStatus::default());
    let handle = match spawn_loop(board, ctl, cfg.rt.clone(), cmd_r, st_w, Some(sim.clock)) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("loop_timing: {e}");
            std::process::exit(1);
        }
    };
    let rt = handle.rt;
    // Arm and keep all axes moving between two targets, so every cycle does real work.
    let mut snap = CommandSnapshot {
        lease_active: true,
        action_seq: 1,
        action: Action::Arm,
        ..Default::default()
    };
    cmd_w.publish(&snap);
    let steps = (secs * 2.0).ceil() as usize;
    for k in 0..steps {
        std::thread::sleep(Duration::from_millis(500));
        snap.alive += 1;
        snap.targets = [if k % 2 == 0 { 50_000 } else { 0 }; 8];
        snap.target_mask = 0xFF;
        snap.setpoint_seq += 1;
        cmd_w.publish(&snap);
    }
    let last = *st_r.read();
    let exit = handle.stop().expect("loop exit");
    let s = &exit.stats;
    println!(
        "policy {:?} (SCHED_FIFO {}, mlockall {}, affinity {}) state {:?} fault {:?}",
        policy, rt.fifo, rt.mlock, rt.affinity, last.status.state, last.status.fault
    );
    println!(
        "cycles {} | mean period {:.3} us | lateness p50 {} us, p99 {} us, p99.9 {} us, max {:.1} us | overruns {} | max compute {:.1} us",
        s.cycles(),
        s.mean_period_ns() / 1e3,
        s.lateness_quantile_ns(0.5) / 1000,
        s.lateness_quantile_ns(0.99) / 1000,
        s.lateness_quantile_ns(0.999) / 1000,
        s.lateness_max_ns() as f64 / 1e3,
        s.overruns(),
        s.snapshot().compute_max_ns as f64 / 1e3,
    );
}
