//! One control cycle for 8 axes (read, supervise, shape + PID, write, pet).
//!
//! - `cycle/registers`: the controller over `FpgaBoard` on an in-memory register file
//!   (what the real board costs, minus the bus latency of the LW bridge).
//! - `cycle/mock_plant`: the same cycle on the simulated board, including 1 ms of plant
//!   simulation (10 sub-steps x 8 motors).
#![allow(missing_docs)]

use criterion::{Criterion, criterion_group, criterion_main};
use hps_controller::clock::{Clock, MockClock};
use hps_controller::config::Config;
use hps_controller::control::{Controller, CycleTiming};
use hps_controller::fpga::{FpgaBoard, MemoryRegisters, RegisterIo};
use hps_controller::mock::MockBoard;
use hps_controller::shared::{Action, CommandSnapshot};
use protocol::State;
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let mut cfg = Config::default();
    cfg.control.enabled_mask = 0xFF;
    cfg.control.comm_timeout_ms = 1.0e9;
    let mut g = c.benchmark_group("cycle");

    // Register-backed board; armed and following moving targets on all axes.
    let mut regs = MemoryRegisters::default();
    // No limit switch active (the active-low lines read high).
    regs.write32(
        hps_controller::fpga::LIMIT_PIO,
        cfg.limit_wiring.encode(0) as u32,
    );
    let mut board = FpgaBoard::new(regs, false).expect("board");
    let mut ctl = Controller::new(&cfg);
    let mut cmd = CommandSnapshot {
        lease_active: true,
        action_seq: 1,
        action: Action::Arm,
        ..Default::default()
    };
    let timing = CycleTiming::default();
    let mut now = 1_000_000_000u64;
    ctl.step(&mut board, now, &cmd, &timing);
    let mut k = 0i64;
    g.bench_function("registers", |b| {
        b.iter(|| {
            now += 1_000_000;
            k += 1;
            cmd.alive = cmd.alive.wrapping_add(1);
            if k % 100 == 0 {
                cmd.targets = [k % 1000; 8];
                cmd.target_mask = 0xFF;
                cmd.setpoint_seq += 1;
            }
            black_box(ctl.step(&mut board, now, &cmd, &timing));
        })
    });
    // The measured cycles were real work: armed and following, not a faulted fast path.
    assert!(
        matches!(ctl.state(), State::Active | State::Enabled),
        "{:?} {:?}",
        ctl.state(),
        ctl.fault()
    );

    // Simulated board.
    let clock = MockClock::new(1_000_000_000);
    let mut board = MockBoard::new(clock.clone(), cfg.mock.clone(), cfg.limit_wiring);
    let mut ctl = Controller::new(&cfg);
    let mut cmd = CommandSnapshot {
        lease_active: true,
        action_seq: 1,
        action: Action::Arm,
        ..Default::default()
    };
    ctl.step(&mut board, clock.now_ns(), &cmd, &timing);
    let mut k = 0i64;
    g.bench_function("mock_plant", |b| {
        b.iter(|| {
            clock.advance(1_000_000);
            k += 1;
            cmd.alive = cmd.alive.wrapping_add(1);
            if k % 2000 == 0 {
                let t = if (k / 2000) % 2 == 0 { 20_000 } else { 0 };
                cmd.targets = [t; 8];
                cmd.target_mask = 0xFF;
                cmd.setpoint_seq += 1;
            }
            black_box(ctl.step(&mut board, clock.now_ns(), &cmd, &timing));
        })
    });
    assert!(
        matches!(ctl.state(), State::Active | State::Enabled),
        "{:?} {:?}",
        ctl.state(),
        ctl.fault()
    );
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
