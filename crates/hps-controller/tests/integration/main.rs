//! Integration tests of the board daemon, all against the mock plant.
//!
//! - `control`: step response, setpoint shaping, homing, re-arming, in simulated time.
//! - `fault_table`: the fault-injection table of docs/CONTROLLER.md, measured.
//! - `faults`: every supervisor fault: safe state, how fast (simulated time), what was
//!   reported, and that the encoder positions survived.
//! - `server`: the network server in-process (real time, loopback): handshake,
//!   authentication, lease, malformed input.

// Per-axis checks index status and plant arrays side by side.
#![allow(clippy::needless_range_loop)]

mod control;
mod fault_table;
mod faults;
mod server;

use hps_controller::config::{Config, RtPolicy};
use hps_controller::shared::Action;
use hps_controller::sim::Sim;
use protocol::{FaultCode, State};

/// The default configuration, made deterministic for tests.
pub fn test_config() -> Config {
    let mut c = Config::default();
    c.rt.policy = RtPolicy::Off;
    c.server.bind = "127.0.0.1:0".into();
    c
}

/// The key as bytes.
pub fn key() -> Vec<u8> {
    (0..32u8).collect()
}

/// An armed simulation of `cfg` that has moved axes 0..6 to distinct positions and holds
/// them.
pub fn armed_at_rest(cfg: &Config) -> Sim {
    let mut sim = Sim::new(cfg);
    sim.action(Action::Arm);
    sim.targets([5_000, -4_000, 3_000, -2_000, 1_000, 2_000, 4_000, 0], 0xFF);
    sim.run(300);
    assert_eq!(sim.state(), (State::Active, FaultCode::None));
    sim
}
