//! Closed-loop behaviour in simulated time.

use crate::test_config;
use hps_controller::mock::Injection;
use hps_controller::shared::{Action, ActionResult};
use hps_controller::sim::{Sim, step_response};
use kinematics::{JointVector, RobotModel, mixing};
use protocol::{FaultCode, State};

#[test]
fn default_gains_give_a_well_damped_step_on_every_axis() {
    let cfg = test_config();
    for axis in 0..7 {
        let r = step_response(&cfg, axis, 1000.0, 300);
        assert!(
            r.overshoot < 0.05,
            "axis {axis}: overshoot {:.1} %",
            r.overshoot * 100.0
        );
        assert!(
            r.rise_time_s < 0.02,
            "axis {axis}: rise {} s",
            r.rise_time_s
        );
        assert!(
            r.settling_time_s < 0.1,
            "axis {axis}: settling {} s",
            r.settling_time_s
        );
        assert!(
            r.steady_state_error <= 2.0,
            "axis {axis}: error {}",
            r.steady_state_error
        );
    }
    let big = step_response(&cfg, 0, 10_000.0, 300);
    assert!(big.overshoot < 0.02 && big.settling_time_s < 0.1, "{big:?}");
}

#[test]
fn shaped_move_of_all_axes_settles_without_following_error() {
    let mut sim = Sim::new(&test_config());
    assert_eq!(sim.action(Action::Arm), ActionResult::Ok);
    assert_eq!(sim.state(), (State::Enabled, FaultCode::None));
    let goal = [
        100_000, -80_000, 60_000, -40_000, 30_000, -20_000, 50_000, 0,
    ];
    sim.targets(goal, 0xFF);
    let mut max_fe = 0i64;
    let took = sim.run_until(1500, |s, _| {
        for i in 0..7 {
            max_fe = max_fe.max((s.status.setpoint[i] - s.status.position[i]).abs());
        }
        (0..7).all(|i| (s.status.position[i] - goal[i]).abs() <= 5)
    });
    let took = took.expect("all axes reach their goal");
    // 100 000 counts at 250 000 counts/s with 2.5e6 counts/s^2 ramps: 0.5 s minimum.
    assert!((500..800).contains(&took), "took {took} ms");
    assert!(max_fe < 1_000, "largest following error {max_fe} counts");
    assert_eq!(sim.state(), (State::Active, FaultCode::None));
    // The plant agrees with the encoder-derived positions.
    let o = sim.observe();
    for i in 0..7 {
        assert!((o.true_counts[i] - sim.last().status.position[i]).abs() <= 1);
    }
}

#[test]
fn rate_limiter_bounds_a_one_metre_setpoint_jump() {
    let mut cfg = test_config();
    let model = RobotModel::paper();
    let mut q = JointVector::zeros();
    q[0] = 1.0; // 1 m on the q1 stage: far outside its travel, but let through
    let counts = mixing::counts_from_joints(&model, &q).expect("counts");
    cfg.axes[0].soft_min = -1.0e8;
    cfg.axes[0].soft_max = 1.0e8;
    let (v, a) = (cfg.axes[0].velocity_limit, cfg.axes[0].acceleration_limit);
    let mut sim = Sim::new(&cfg);
    sim.action(Action::Arm);
    let mut t = [0i64; 8];
    t[0] = counts[0];
    assert!(t[0] > 20_000_000, "1 m of q1 is {} counts", t[0]);
    sim.targets(t, 0x01);
    let (mut prev_sp, mut prev_v, mut prev_pos) = (
        sim.last().status.setpoint[0] as f64,
        0.0f64,
        sim.last().status.position[0],
    );
    let mut max_speed = 0i64;
    let mut max_duty = 0i16;
    for _ in 0..500 {
        let s = sim.step().status;
        let sp = s.setpoint[0] as f64;
        let vel = (sp - prev_sp) / 1e-3;
        assert!(vel.abs() <= v + 1000.0, "setpoint speed {vel}");
        assert!(
            (vel - prev_v).abs() <= a * 1e-3 + 2000.0,
            "setpoint acceleration"
        );
        max_speed = max_speed.max((s.position[0] - prev_pos).abs());
        max_duty = max_duty.max(s.pwm[0].abs());
        prev_sp = sp;
        prev_v = vel;
        prev_pos = s.position[0];
    }
    let s = sim.last().status;
    assert_eq!(s.state, State::Active, "no fault: {:?}", s.fault);
    assert!(
        max_speed as f64 <= v * 1e-3 * 1.05,
        "motor moved {max_speed} counts in one ms"
    );
    assert!(max_duty < 2047, "PWM never saturated ({max_duty})");
    // After 0.5 s the motor has covered at most v * t, nowhere near the 1 m target.
    assert!(
        s.position[0] <= (v * 0.5) as i64 && s.position[0] > (v * 0.3) as i64,
        "{}",
        s.position[0]
    );
    assert_eq!(s.target[0], t[0]);
}

#[test]
fn setpoints_outside_soft_limits_are_refused_by_the_loop() {
    let cfg = test_config();
    let mut sim = Sim::new(&cfg);
    sim.action(Action::Arm);
    let mut t = [0i64; 8];
    t[1] = cfg.axes[1].soft_max as i64 + 1;
    sim.targets(t, 0xFF);
    sim.run(50);
    let s = sim.last().status;
    assert_eq!(s.state, State::Enabled, "refused targets do not activate");
    assert_eq!(s.target, [0; 8]);
    assert!(
        s.position.iter().all(|p| p.abs() <= 2),
        "no motion: {:?}",
        s.position
    );
}

#[test]
fn rearm_after_fault_reseeds_from_measured_positions_without_a_jump() {
    let mut sim = Sim::new(&test_config());
    sim.action(Action::Arm);
    sim.targets([40_000, 20_000, 0, 0, 0, 0, 0, 0], 0xFF);
    sim.run(150); // mid-move
    sim.inject(Injection::EStop(true));
    sim.step();
    assert_eq!(sim.state(), (State::Fault, FaultCode::EStop));
    assert_eq!(sim.last().status.pwm, [0; 8], "PWM zero in the fault cycle");
    assert!(!sim.observe().powered);
    sim.run(200); // the motor brakes to a stop, unpowered
    let o = sim.observe();
    let pos = sim.last().status.position;
    assert!(
        sim.last().status.encoder_resets >= 1,
        "the FPGA counter reset was seen"
    );
    // The counters were zeroed by the e-stop; positions were preserved, up to the
    // braking distance covered while the FPGA held the counters at zero.
    for i in 0..2 {
        assert!(
            (o.true_counts[i] - pos[i]).abs() < 2_000,
            "axis {i}: {} vs {}",
            o.true_counts[i],
            pos[i]
        );
        assert!(pos[i] > 10_000, "axis {i} kept its position {}", pos[i]);
    }
    assert_eq!(
        sim.action(Action::Arm),
        ActionResult::Refused(protocol::NackCode::InvalidState)
    );
    assert_eq!(
        sim.action(Action::ResetFault),
        ActionResult::Refused(protocol::NackCode::FaultActive),
        "e-stop still pressed"
    );
    sim.inject(Injection::EStop(false));
    assert_eq!(sim.action(Action::ResetFault), ActionResult::Ok);
    assert_eq!(sim.state().0, State::Disabled);
    let before = sim.last().status.position;
    assert_eq!(sim.action(Action::Arm), ActionResult::Ok);
    let s = sim.last().status;
    assert_eq!(
        s.setpoint, s.position,
        "setpoints re-seeded from the measured positions"
    );
    assert_eq!(s.target, s.position);
    let mut max_duty = 0;
    let mut max_move = 0;
    for _ in 0..200 {
        let s = sim.step().status;
        max_duty = max_duty.max(s.pwm.iter().map(|d| d.abs()).max().unwrap_or(0));
        max_move = max_move.max(
            (0..8)
                .map(|i| (s.position[i] - before[i]).abs())
                .max()
                .unwrap_or(0),
        );
    }
    assert!(max_duty < 60, "no kick on re-arm: duty {max_duty}");
    assert!(max_move <= 5, "no jump on re-arm: moved {max_move} counts");
    assert_eq!(sim.state(), (State::Enabled, FaultCode::None));
}

fn homing_config() -> hps_controller::config::Config {
    let mut cfg = test_config();
    for i in 0..8 {
        // The robot powers up 30 000 counts short of its switches.
        cfg.mock.initial_counts[i] = cfg.axes[i].home_position as i64 - 30_000;
    }
    cfg.control.homing_timeout_s = 3.0;
    cfg
}

#[test]
fn homing_finds_every_switch_and_references_positions() {
    let cfg = homing_config();
    let mut sim = Sim::new(&cfg);
    assert_eq!(sim.last().status.position[0], 0, "unreferenced at power-up");
    sim.action(Action::Arm);
    assert_eq!(sim.action(Action::Home(0x7F)), ActionResult::Ok);
    assert_eq!(sim.state().0, State::Homing);
    let took = sim
        .run_until(3000, |s, _| s.status.state != State::Homing)
        .expect("homing ends");
    let s = sim.last().status;
    assert_eq!((s.state, s.fault), (State::Enabled, FaultCode::None));
    assert_eq!(s.homed_mask, 0x7F);
    assert!(took < 2000, "homing took {took} ms");
    // The switches sit beyond the soft limits: the axes travel back inside and rest at
    // their upper soft limit, without tripping the switch or soft-limit checks.
    sim.run(500);
    let o = sim.observe();
    let s = sim.last().status;
    assert_eq!((s.state, s.fault), (State::Enabled, FaultCode::None));
    assert_eq!(s.limit_switches, 0, "off the switches");
    for i in 0..7 {
        assert!(
            (s.position[i] - o.true_counts[i]).abs() <= 3,
            "axis {i}: {} vs true {}",
            s.position[i],
            o.true_counts[i]
        );
        assert!(
            (s.position[i] - cfg.axes[i].soft_max as i64).abs() <= 5,
            "axis {i} rests at its soft limit"
        );
    }
}

#[test]
fn homing_times_out_when_a_switch_is_broken() {
    let cfg = homing_config();
    let mut sim = Sim::new(&cfg);
    sim.inject(Injection::Switch {
        axis: 2,
        forced: Some(false),
    });
    sim.action(Action::Arm);
    sim.action(Action::Home(0x7F));
    let took = sim
        .run_until(5000, |s, _| s.status.state == State::Fault)
        .expect("fault");
    let s = sim.last().status;
    // Motor 3's endless search turns the coupled joint q4 out of its range before the
    // 3 s timeout: the joint-limit check stops it first.
    assert_eq!((s.fault, s.fault_axis), (FaultCode::JointLimit, 3));
    assert!(took < 3000, "stopped after {took} ms");
    assert_eq!(s.pwm, [0; 8]);
    assert!(!sim.observe().powered);
    assert_eq!(s.homed_mask & (1 << 2), 0, "the broken axis is not homed");
}

/// Homing one motor from the zero pose (the counts are the pose): its search toward the
/// switch would drive a coupled joint beyond its limit (measured before the check: q6 at
/// 1.18 rad, 0.30 rad beyond). The loop stops it at the limit with a fault of its own, PWM
/// zero in the same cycle, and the joint ends within the tolerance plus the stopping
/// distance.
#[test]
fn homing_never_drives_a_coupled_joint_beyond_its_limit() {
    let model = kinematics::RobotModel::paper();
    let hi = model.upper_limits();
    let lo = model.lower_limits();
    for axis in 0..7u8 {
        let cfg = test_config();
        let mut sim = Sim::new(&cfg);
        sim.action(Action::Arm);
        assert_eq!(sim.action(Action::Home(1 << axis)), ActionResult::Ok);
        let mut worst: f64 = 0.0;
        for _ in 0..6000 {
            let st = *sim.step();
            let o = sim.observe();
            let mut m = [0i64; 7];
            m.copy_from_slice(&o.true_counts[..7]);
            let q = kinematics::mixing::joints_from_counts(&model, &m);
            for j in 0..7 {
                worst = worst.max((lo[j] - q[j]).max(q[j] - hi[j]));
            }
            if st.status.state != State::Homing {
                break;
            }
        }
        let s = sim.last().status;
        assert!(
            matches!(s.fault, FaultCode::None | FaultCode::JointLimit),
            "axis {axis}: {:?}",
            s.fault
        );
        if s.fault == FaultCode::JointLimit {
            assert_eq!(s.pwm, [0; 8]);
            assert!(!sim.observe().powered);
        }
        assert!(
            worst < 0.03,
            "axis {axis}: a joint went {worst} beyond its limit"
        );
    }
}
