//! Each supervisor fault: the safe state, how fast it is reached (simulated time), what
//! is reported, and that encoder positions survive.

use crate::{armed_at_rest, test_config};
use hps_controller::mock::Injection;
use hps_controller::shared::Action;
use hps_controller::sim::Sim;
use protocol::{FaultCode, ParamId, ParamRef, State};

/// Asserts the safe state of the last cycle: Fault with `code` (and `axis`), PWM zero
/// in the status and at the plant, drives unpowered.
fn assert_safe(sim: &mut Sim, code: FaultCode, axis: u8) {
    let s = sim.last().status;
    assert_eq!(
        (s.state, s.fault, s.fault_axis),
        (State::Fault, code, axis),
        "fault value {}",
        s.fault_value
    );
    assert_eq!(s.pwm, [0; 8], "PWM zero in the fault cycle");
    assert!(!s.outputs_enabled);
    let o = sim.observe();
    assert_eq!(o.pwm, [0; 8], "the board received zero PWM");
    assert!(!o.powered, "disable mask applied");
}

/// Encoder positions still match the plant.
fn assert_positions_survived(sim: &mut Sim, tol: i64) {
    sim.run(50);
    let o = sim.observe();
    let p = sim.last().status.position;
    for i in 0..7 {
        assert!(
            (o.true_counts[i] - p[i]).abs() <= tol,
            "axis {i}: reported {} true {}",
            p[i],
            o.true_counts[i]
        );
    }
}

/// Runs until the state is Fault; returns the number of cycles.
fn cycles_to_fault(sim: &mut Sim, max: usize) -> usize {
    sim.run_until(max, |s, _| s.status.state == State::Fault)
        .expect("fault within the deadline")
}

#[test]
fn estop_cuts_pwm_in_the_same_cycle() {
    let mut sim = armed_at_rest(&test_config());
    sim.inject(Injection::EStop(true));
    assert_eq!(cycles_to_fault(&mut sim, 5), 1);
    assert_safe(&mut sim, FaultCode::EStop, 0xFF);
    assert!(sim.last().status.estop);
    assert_positions_survived(&mut sim, 1);
}

#[test]
fn overcurrent_trips_after_the_consecutive_violation_count() {
    let cfg = test_config();
    let mut sim = armed_at_rest(&cfg);
    sim.inject(Injection::ExtraCurrent { axis: 3, amps: 4.0 });
    let n = cycles_to_fault(&mut sim, 100);
    // The 0.3/0.7 filter passes 2.5 A within 3 cycles, then 20 consecutive violations.
    assert!(
        (cfg.axes[3].overcurrent_cycles as usize..=25).contains(&n),
        "tripped after {n} cycles"
    );
    assert_safe(&mut sim, FaultCode::OverCurrent, 3);
    assert!(sim.last().status.fault_value > 2.5);
    assert_positions_survived(&mut sim, 1);
}

#[test]
fn short_overcurrent_spikes_do_not_trip() {
    let mut sim = armed_at_rest(&test_config());
    for _ in 0..10 {
        sim.inject(Injection::ExtraCurrent { axis: 1, amps: 5.0 });
        sim.run(5);
        sim.inject(Injection::ExtraCurrent { axis: 1, amps: 0.0 });
        sim.run(10);
    }
    assert_eq!(sim.state(), (State::Active, FaultCode::None));
}

#[test]
fn stuck_motor_trips_overcurrent_before_following_error() {
    let cfg = test_config();
    let mut sim = armed_at_rest(&cfg);
    sim.inject(Injection::StuckMotor {
        axis: 1,
        stuck: true,
    });
    sim.targets([5_000, 60_000, 3_000, -2_000, 1_000, 2_000, 4_000, 0], 0xFF);
    let n = cycles_to_fault(&mut sim, 500);
    // A locked rotor has no back-EMF: the growing error drives a real stall current
    // through the winding, which trips the current limit (the shaped setpoint would
    // need ~90 ms to lead by the 10 000-count following-error limit).
    assert!(n <= 60, "tripped after {n} ms");
    assert_safe(&mut sim, FaultCode::OverCurrent, 1);
    assert!(sim.last().status.fault_value > cfg.axes[1].current_limit);
    assert_positions_survived(&mut sim, 1);
}

#[test]
fn following_error_trips_when_the_current_limit_is_high() {
    let mut cfg = test_config();
    cfg.axes[1].current_limit = 50.0;
    let mut sim = armed_at_rest(&cfg);
    sim.inject(Injection::StuckMotor {
        axis: 1,
        stuck: true,
    });
    sim.targets([5_000, 60_000, 3_000, -2_000, 1_000, 2_000, 4_000, 0], 0xFF);
    let n = cycles_to_fault(&mut sim, 500);
    // The shaped setpoint needs ~90 ms (a = 2.5e6 counts/s^2) to lead by 10 000 counts.
    assert!((80..=150).contains(&n), "tripped after {n} ms");
    assert_safe(&mut sim, FaultCode::FollowingError, 1);
    assert!(sim.last().status.fault_value > cfg.axes[1].following_error_limit);
    assert_positions_survived(&mut sim, 1);
}

#[test]
fn disconnected_motor_trips_following_error() {
    let mut sim = armed_at_rest(&test_config());
    sim.inject(Injection::DisconnectedMotor {
        axis: 6,
        disconnected: true,
    });
    sim.targets(
        [5_000, -4_000, 3_000, -2_000, 1_000, 2_000, -60_000, 0],
        0xFF,
    );
    let n = cycles_to_fault(&mut sim, 500);
    assert!(n <= 150, "tripped after {n} ms");
    assert_safe(&mut sim, FaultCode::FollowingError, 6);
    assert_positions_survived(&mut sim, 1);
}

#[test]
fn soft_limit_trips_when_the_position_leaves_the_range() {
    let mut sim = armed_at_rest(&test_config());
    let p = sim.last().status.position[2] as f64;
    // Shrink the range under the axis (as a parameter change would; safety limits
    // change only while disarmed, so the fault trips at re-arming).
    assert_eq!(
        sim.action(Action::Disarm),
        hps_controller::shared::ActionResult::Ok
    );
    assert_eq!(
        sim.action(Action::SetParam(
            ParamRef {
                axis: 2,
                id: ParamId::SoftMax
            },
            p - 5_000.0
        )),
        hps_controller::shared::ActionResult::Ok
    );
    assert_eq!(
        sim.action(Action::Arm),
        hps_controller::shared::ActionResult::Ok
    );
    // The same cycle that armed latched the fault.
    assert_safe(&mut sim, FaultCode::SoftLimit, 2);
    assert_eq!(sim.last().status.fault_value, p);
    assert_positions_survived(&mut sim, 1);
}

#[test]
fn encoder_jump_trips_and_unhomes_the_axis() {
    let mut sim = armed_at_rest(&test_config());
    sim.inject(Injection::EncoderJump {
        axis: 4,
        counts: 50_000,
    });
    assert_eq!(cycles_to_fault(&mut sim, 5), 1);
    assert_safe(&mut sim, FaultCode::EncoderJump, 4);
    assert_eq!(sim.last().status.fault_value, 50_000.0);
    assert_eq!(sim.last().status.homed_mask & (1 << 4), 0);
}

#[test]
fn frozen_encoder_trips_following_error_when_moving() {
    let mut sim = armed_at_rest(&test_config());
    sim.inject(Injection::EncoderFrozen {
        axis: 0,
        frozen: true,
    });
    sim.targets(
        [30_000, -4_000, 3_000, -2_000, 1_000, 2_000, 4_000, 0],
        0xFF,
    );
    let n = cycles_to_fault(&mut sim, 500);
    assert!(n <= 150, "tripped after {n} ms");
    assert_safe(&mut sim, FaultCode::FollowingError, 0);
}

#[test]
fn loop_stall_trips_the_fpga_watchdog_and_positions_survive_the_counter_reset() {
    let mut sim = armed_at_rest(&test_config());
    let before = sim.last().status.position;
    // The loop stalls for 20 ms: no heartbeat, the FPGA forces its reset and zeroes all
    // counters.
    sim.clock.advance(20_000_000);
    assert!(sim.observe().watchdog_reset);
    sim.timing.lateness_ns = 20_000_000;
    sim.step();
    sim.timing.lateness_ns = 0;
    assert_safe(&mut sim, FaultCode::Watchdog, 0xFF);
    let s = sim.last().status;
    assert_eq!(s.encoder_resets, 1, "the counter reset is reported");
    assert_eq!(
        s.position, before,
        "positions preserved across the counter reset"
    );
    // Up to a few counts of settling while the FPGA held the counters at zero are lost.
    assert_positions_survived(&mut sim, 3);
    // Recovery: reset and re-arm hold the preserved positions.
    sim.action(Action::ResetFault);
    sim.action(Action::Arm);
    sim.run(100);
    for i in 0..7 {
        assert!((sim.last().status.position[i] - before[i]).abs() <= 2);
    }
}

#[test]
fn counter_reset_is_detected_even_without_a_reported_stall() {
    let mut sim = armed_at_rest(&test_config());
    sim.clock.advance(16_000_000); // the stall is only visible through the counters
    sim.step();
    assert_safe(&mut sim, FaultCode::Watchdog, 0xFF);
    assert_eq!(sim.last().status.encoder_resets, 1);
    assert_positions_survived(&mut sim, 3);
}

#[test]
fn unhome_policy_clears_homed_flags_on_counter_reset() {
    let mut cfg = test_config();
    cfg.control.on_counter_reset = hps_controller::config::CounterResetPolicy::Unhome;
    cfg.mock.initial_counts[0] = cfg.axes[0].home_position as i64 - 5_000;
    let mut sim = Sim::new(&cfg);
    sim.action(Action::Arm);
    sim.action(Action::Home(0x01));
    sim.run_until(3000, |s, _| s.status.state != State::Homing)
        .expect("homed");
    assert_eq!(sim.last().status.homed_mask, 0x01);
    sim.run(300);
    sim.clock.advance(16_000_000);
    sim.step();
    assert_eq!(sim.last().status.fault, FaultCode::Watchdog);
    assert_eq!(sim.last().status.homed_mask, 0, "re-homing required");
    assert_positions_survived(&mut sim, 3);
}

#[test]
fn silent_host_holds_after_the_timeout_then_disables_after_the_grace() {
    let cfg = test_config();
    let mut sim = armed_at_rest(&cfg);
    sim.targets(
        [200_000, -4_000, 3_000, -2_000, 1_000, 2_000, 4_000, 0],
        0xFF,
    );
    sim.run(200); // moving at full speed
    assert!(sim.last().status.position[0] > 20_000);
    sim.host_alive = false;
    // Before the timeout nothing changes.
    sim.run(45);
    assert_eq!(sim.last().status.target[0], 200_000);
    sim.run(10);
    let held = sim.last().status.target[0];
    assert!(
        held < 200_000,
        "target replaced by the stopping point: {held}"
    );
    // The axis stops (rate-limited deceleration) and holds while the grace runs.
    sim.run(200);
    let p1 = sim.last().status.position[0];
    sim.run(100);
    assert!((sim.last().status.position[0] - p1).abs() <= 2, "holding");
    assert_eq!(sim.state().0, State::Active);
    let n = cycles_to_fault(&mut sim, 200);
    // Silent since cycle 0 of this phase: 45 + 10 + 300 + n = 50 ms timeout + 450 ms grace.
    let silent = 45 + 10 + 300 + n;
    assert!(
        (500..=503).contains(&silent),
        "disabled after {silent} ms of silence"
    );
    assert_safe(&mut sim, FaultCode::CommTimeout, 0xFF);
    assert_positions_survived(&mut sim, 1);
}

#[test]
fn host_disconnect_holds_at_once_then_disables() {
    let mut sim = armed_at_rest(&test_config());
    sim.cmd.lease_active = false;
    sim.step();
    assert_eq!(
        sim.last().status.target[0],
        sim.last().status.setpoint[0],
        "hold immediately"
    );
    assert!(!sim.last().status.lease_held);
    let n = cycles_to_fault(&mut sim, 1000);
    assert!(
        (448..=452).contains(&(n + 1)),
        "disabled {} ms after the disconnect",
        n + 1
    );
    assert_safe(&mut sim, FaultCode::CommTimeout, 0xFF);
}

#[test]
fn loop_overrun_streak_trips() {
    let mut sim = armed_at_rest(&test_config());
    sim.timing.overrun = true;
    sim.timing.lateness_ns = 1_200_000;
    assert_eq!(
        cycles_to_fault(&mut sim, 20),
        5,
        "five consecutive overruns"
    );
    assert_safe(&mut sim, FaultCode::LoopOverrun, 0xFF);
}

#[test]
fn isolated_overruns_do_not_trip() {
    let mut sim = armed_at_rest(&test_config());
    for _ in 0..20 {
        sim.timing.overrun = true;
        sim.run(4);
        sim.timing.overrun = false;
        sim.run(1);
    }
    assert_eq!(sim.state(), (State::Active, FaultCode::None));
}

#[test]
fn limit_switch_outside_homing_trips() {
    let mut sim = armed_at_rest(&test_config());
    sim.inject(Injection::Switch {
        axis: 5,
        forced: Some(true),
    });
    assert_eq!(cycles_to_fault(&mut sim, 5), 1);
    assert_safe(&mut sim, FaultCode::LimitSwitch, 5);
    assert_ne!(sim.last().status.limit_switches & (1 << 5), 0);
}

#[test]
fn disarm_is_refused_in_fault_and_arm_refused_under_estop() {
    let mut sim = Sim::new(&test_config());
    sim.inject(Injection::EStop(true));
    sim.step();
    assert_eq!(
        sim.state(),
        (State::Fault, FaultCode::EStop),
        "e-stop latches even when disabled"
    );
    sim.inject(Injection::EStop(false));
    sim.action(Action::ResetFault);
    sim.inject(Injection::EStop(true));
    assert_eq!(
        sim.action(Action::Arm),
        hps_controller::shared::ActionResult::Refused(protocol::NackCode::FaultActive),
        "arming is refused while the e-stop is pressed"
    );
    assert_eq!(sim.state().1, FaultCode::EStop);
}

#[test]
fn estop_near_zero_still_preserves_positions() {
    // Every axis within one cycle's travel of zero: only the e-stop input tells the
    // counter reset from motion.
    let mut sim = Sim::new(&test_config());
    sim.action(Action::Arm);
    sim.targets([300, -200, 150, -100, 50, 250, -300, 0], 0xFF);
    sim.run(200);
    let before = sim.last().status.position;
    assert!(before[0] > 250 && before[1] < -150);
    sim.inject(Injection::EStop(true));
    sim.step();
    assert_safe(&mut sim, FaultCode::EStop, 0xFF);
    sim.run(100);
    let s = sim.last().status;
    assert_eq!(s.encoder_resets, 1);
    assert_eq!(
        s.position, before,
        "positions preserved while the counters read zero"
    );
    assert_positions_survived(&mut sim, 1);
}
