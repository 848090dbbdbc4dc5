//! The fault-injection table of docs/CONTROLLER.md, measured on the control core with the
//! mock plant in simulated time (1 kHz): for each injected fault, the time from the
//! injection to its detection (the fault latched) and from detection to the safe state
//! (PWM zero and the drives disabled, at the plant). `cargo test -p hps-controller --test
//! integration fault_table -- --nocapture` prints the rows.

use crate::{armed_at_rest, test_config};
use hps_controller::mock::Injection;
use hps_controller::sim::{FaultInjection, board_fault_injections};
use protocol::FaultCode;

#[test]
fn fault_table() {
    // The plant-independent rows, then those that need the mock's motors and encoders.
    let mut rows: Vec<FaultInjection> = board_fault_injections().to_vec();
    rows.extend::<[FaultInjection; 3]>([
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
            "loop stall (a cycle 16 ms late)",
            FaultCode::Watchdog,
            |s| {
                s.timing.lateness_ns = 16_000_000;
            },
        ),
    ]);
    println!("| fault | latched as | injection -> detection | detection -> PWM 0, drives off |");
    println!("|---|---|---|---|");
    for (name, code, setup) in rows {
        let mut sim = armed_at_rest(&test_config());
        setup(&mut sim);
        let (detect, safe) = sim.time_to_safe(2_000).expect(name);
        assert_eq!(sim.last().status.fault, code, "{name}");
        // The safe state follows detection within 20 ms (here: in the same cycle).
        assert!(
            safe <= 20,
            "{name}: {safe} ms from detection to the safe state"
        );
        println!("| {name} | {code:?} | {detect} ms | {safe} ms |");
    }
}
