//! System test of the board daemon: the real `hps-controller` binary on loopback.
//!
//! The harness (finding the binary, key file, relaxed settings) is
//! [`system_tests::daemon`].
//!
//! Scenarios:
//! 1. `--fpga mock`: a commander authenticates, arms, moves all axes, reads status, then
//!    drops the link without disarming; a second (observer) connection sees the board
//!    end disabled with PWM zero, and SIGTERM ends the daemon cleanly.
//! 2. `--fpga file:PATH`: the register file is observed from this process: the disable
//!    mask, heartbeat and PWM registers while armed, after the link drops, and after
//!    shutdown.

use hps_controller::fpga::mmap::MappedRegisters;
use hps_controller::fpga::{self, RegisterIo};
use protocol::{FaultCode, Role, State};
use std::time::Duration;
use system_tests::daemon::{Daemon, connect, counts_of, ramp_joints, scratch, wait_status};

#[test]
fn mock_board_ends_disabled_with_zero_pwm_after_the_link_drops() {
    let dir = scratch("mock");
    let d = Daemon::spawn(&dir, "mock", "", "");
    let mut c = connect(&d.addr, Role::Commander);
    assert_eq!(c.role(), Role::Commander);
    c.arm().expect("arm");
    let q = [0.001, -0.001, 0.02, -0.02, 0.01, -0.01, 0.005];
    ramp_joints(&mut c, [0.0; 7], q, 150);
    let want = counts_of(q);
    let goal: [i64; 8] = core::array::from_fn(|i| if i < 7 { want[i] } else { 0 });
    let s = wait_status(&mut c, 15, |s| {
        (0..7).all(|i| (s.position[i] - goal[i]).abs() <= 20)
    });
    assert_eq!((s.state, s.fault), (State::Active, FaultCode::None));
    assert!(s.outputs_enabled && s.lease_held);
    assert!(
        s.timing.cycles > 100
            && s.timing.period_mean_ns > 900_000
            && s.timing.period_mean_ns < 1_100_000
    );

    let mut obs = connect(&d.addr, Role::Observer);
    assert_eq!(obs.role(), Role::Observer);
    assert!(obs.arm().is_err(), "an observer cannot command");
    drop(c); // the link drops: no disarm, no goodbye

    let s = wait_status(&mut obs, 10, |s| s.state == State::Fault);
    assert_eq!(s.fault, FaultCode::CommTimeout);
    assert!(!s.outputs_enabled, "drives disabled");
    assert!(!s.lease_held, "lease released");
    assert_eq!(s.pwm, [0; 8], "PWM zero");
    for (i, (p, g)) in s.position.iter().zip(goal.iter()).enumerate().take(7) {
        assert!((p - g).abs() <= 50, "axis {i} position kept: {}", p);
    }
    drop(obs);
    let log = d.terminate();
    assert!(log.contains("commander left; lease released"), "{log}");
    assert!(log.contains("PWM [0, 0, 0, 0, 0, 0, 0, 0]"), "{log}");
}

#[test]
fn register_file_shows_pwm_and_disable_mask_from_outside() {
    let dir = scratch("file");
    let regs_path = dir.join("regs.bin");
    let d = Daemon::spawn(&dir, &format!("file:{}", regs_path.display()), "", "");
    let mut regs = MappedRegisters::file(&regs_path).expect("map the register file");
    assert_eq!(
        regs.read32(fpga::QUAD_RESET_PIO),
        fpga::reset_mask::DISABLE,
        "starts disabled"
    );
    // Play the FPGA's inputs: no limit switch active (active-low lines high).
    let idle = hps_controller::hal::LimitWiring::default().encode(0);
    regs.write32(fpga::LIMIT_PIO, idle as u32);

    let mut c = connect(&d.addr, Role::Commander);
    c.arm().expect("arm");
    // Nobody plays the encoders here: axis 0 stays at 0 counts while its target is
    // 1000, so the controller drives it forward with a steady duty.
    c.send_counts([1000, 0, 0, 0, 0, 0, 0, 0])
        .expect("setpoints");
    let s = wait_status(&mut c, 5, |s| s.pwm[0] > 500);
    assert_eq!(s.state, State::Active);
    assert_eq!(
        regs.read32(fpga::QUAD_RESET_PIO),
        0,
        "mask cleared while armed"
    );
    let pwm0 = regs.read32(fpga::PWM_PIO[0]);
    assert!(pwm0 > 500 && pwm0 <= 2047, "PWM register of axis 0: {pwm0}");
    let dir_bits = regs.read32(fpga::GPIO_PIO_1) as u8;
    assert_eq!(
        fpga::signs_from_direction_bits(dir_bits)[0],
        1,
        "forward direction bit"
    );
    // The loop toggles the heartbeat bit every cycle.
    let mut seen = [false; 2];
    for _ in 0..50 {
        seen[(regs.read32(fpga::HEARTBEAT) & 1) as usize] = true;
        std::thread::sleep(Duration::from_micros(700));
    }
    assert_eq!(seen, [true, true], "heartbeat bit toggles");
    c.heartbeat().expect("heartbeat");

    let mut obs = connect(&d.addr, Role::Observer);
    drop(c);
    let s = wait_status(&mut obs, 10, |s| s.state == State::Fault);
    assert_eq!(s.fault, FaultCode::CommTimeout);
    for (i, &o) in fpga::PWM_PIO.iter().enumerate() {
        assert_eq!(
            regs.read32(o),
            0,
            "PWM register {i} zero after the link dropped"
        );
    }
    assert_eq!(
        regs.read32(fpga::QUAD_RESET_PIO),
        fpga::reset_mask::DISABLE,
        "disable mask applied"
    );
    drop(obs);
    d.terminate();
    for &o in &fpga::PWM_PIO {
        assert_eq!(regs.read32(o), 0);
    }
    assert_eq!(
        regs.read32(fpga::QUAD_RESET_PIO),
        fpga::reset_mask::DISABLE,
        "disabled at exit"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
