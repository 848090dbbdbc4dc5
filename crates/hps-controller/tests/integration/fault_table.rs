//! The fault-injection table of docs/CONTROLLER.md, measured on the control core with the
//! mock plant in simulated time (1 kHz): for each injected fault, the time from the
//! injection to its detection (the fault latched) and from detection to the safe state
//! (PWM zero and the drives disabled, at the plant). `cargo test -p hps-controller --test
//! integration fault_table -- --nocapture` prints the rows.

use crate::test_config;
use hps_controller::mock::Injection;
use hps_controller::shared::Action;
use hps_controller::sim::Sim;
use protocol::{FaultCode, State};

/// An armed simulation holding distinct positions on axes 0..6.
fn armed() -> Sim {
    let mut sim = Sim::new(&test_config());
    sim.action(Action::Arm);
    sim.targets([5_000, -4_000, 3_000, -2_000, 1_000, 2_000, 4_000, 0], 0xFF);
    sim.run(300);
    assert_eq!(sim.state(), (State::Active, FaultCode::None));
    sim
}

/// Cycles (ms) from now until the fault latches, and from then until the plant sees zero
/// PWM with the drives disabled.
fn measure(sim: &mut Sim, max: usize) -> (usize, usize) {
    let mut detect = None;
    for k in 1..=max {
        let st = *sim.step();
        let o = sim.observe();
        if detect.is_none() && st.status.state == State::Fault {
            detect = Some(k);
        }
        if let Some(d) = detect
            && o.pwm == [0; 8]
            && !o.powered
        {
            return (d, k - d);
        }
    }
    panic!("no safe state within {max} ms");
}

#[test]
fn fault_table() {
    type Setup = fn(&mut Sim);
    let rows: [(&str, FaultCode, Setup); 11] = [
        ("FPGA register read error", FaultCode::BoardIo, |s| {
            s.inject(Injection::ReadError(true))
        }),
        (
            "encoder jump (50 000 counts on axis 4)",
            FaultCode::EncoderJump,
            |s| {
                s.inject(Injection::EncoderJump {
                    axis: 4,
                    counts: 50_000,
                })
            },
        ),
        (
            "stuck encoder (axis 0 frozen while moving)",
            FaultCode::FollowingError,
            |s| {
                s.inject(Injection::EncoderFrozen {
                    axis: 0,
                    frozen: true,
                });
                s.targets(
                    [30_000, -4_000, 3_000, -2_000, 1_000, 2_000, 4_000, 0],
                    0xFF,
                );
            },
        ),
        (
            "over-current (4 A on axis 3)",
            FaultCode::OverCurrent,
            |s| s.inject(Injection::ExtraCurrent { axis: 3, amps: 4.0 }),
        ),
        (
            "stuck motor (axis 1 locked while moving)",
            FaultCode::OverCurrent,
            |s| {
                s.inject(Injection::StuckMotor {
                    axis: 1,
                    stuck: true,
                });
                s.targets([5_000, 60_000, 3_000, -2_000, 1_000, 2_000, 4_000, 0], 0xFF);
            },
        ),
        (
            "limit switch (axis 5, outside homing)",
            FaultCode::LimitSwitch,
            |s| {
                s.inject(Injection::Switch {
                    axis: 5,
                    forced: Some(true),
                })
            },
        ),
        ("e-stop", FaultCode::EStop, |s| {
            s.inject(Injection::EStop(true))
        }),
        (
            "loop overrun (every cycle 1.2 ms late)",
            FaultCode::LoopOverrun,
            |s| {
                s.timing.overrun = true;
                s.timing.lateness_ns = 1_200_000;
            },
        ),
        ("loop stall (woke 16 ms late)", FaultCode::Watchdog, |s| {
            s.timing.lateness_ns = 16_000_000;
        }),
        (
            "host killed mid-move (heartbeats stop)",
            FaultCode::CommTimeout,
            |s| {
                s.targets(
                    [200_000, -4_000, 3_000, -2_000, 1_000, 2_000, 4_000, 0],
                    0xFF,
                );
                s.run(200);
                s.host_alive = false;
            },
        ),
        (
            "host link closed mid-move (lease lost)",
            FaultCode::CommTimeout,
            |s| {
                s.targets(
                    [200_000, -4_000, 3_000, -2_000, 1_000, 2_000, 4_000, 0],
                    0xFF,
                );
                s.run(200);
                s.cmd.lease_active = false;
            },
        ),
    ];
    println!("| fault | latched as | injection -> detection | detection -> PWM 0, drives off |");
    println!("|---|---|---|---|");
    for (name, code, setup) in rows {
        let mut sim = armed();
        setup(&mut sim);
        let (detect, safe) = measure(&mut sim, 2_000);
        let s = sim.last().status;
        assert_eq!(s.fault, code, "{name}");
        // The safe state follows detection within 20 ms (here: in the same cycle).
        assert!(
            safe <= 20,
            "{name}: {safe} ms from detection to the safe state"
        );
        println!("| {name} | {code:?} | {detect} ms | {safe} ms |");
    }
}
