//! Board daemon of the CT-bore needle robot: 1 kHz synchronised PID of 8 axes over the
//! DE0-Nano-SoC FPGA registers, safety supervision, and the network server.
//!
//! Layers, bottom up:
//! - [`fpga`]: the register map (the only module naming registers) and
//!   [`fpga::FpgaBoard`], over `/dev/mem` or a shared register file ([`fpga::mmap`]).
//! - [`hal::Board`]: the board's capabilities; [`mock::MockBoard`] simulates the motor
//!   plant behind the same trait, with fault injection.
//! - [`clock`]: injected time ([`clock::MockClock`] for tests).
//! - [`control::Controller`]: one call per cycle (read, supervise, shape + PID, write,
//!   pet the watchdog), the state machine, homing and the latched faults.
//! - [`rt`]: the real-time thread; [`shared`]: wait-free snapshot exchange.
//! - [`server`]: the tokio TCP server (handshake pool, authenticated sessions, board-side
//!   setpoint limits, one command lease); [`daemon`]: start everything, including the in-process simulation
//!   ([`daemon::start_sim`]) used by the host's sim mode.
//!
//! The client lives in [`protocol::client`] (blocking, std).

// Per-axis loops index several parallel arrays (config, state, inputs, outputs).
#![allow(clippy::needless_range_loop)]

pub mod clock;
pub mod config;
pub mod control;
pub mod daemon;
pub mod encoder;
pub mod fpga;
pub mod hal;
pub mod joints;
pub mod mock;
pub mod pid;
pub mod rt;
pub mod server;
pub mod shared;
pub mod sim;
#[cfg(feature = "rapier")]
pub mod twin_plant;

pub use protocol::{N_AUX, N_AXES};

/// A parameter value outside its range.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
#[error("parameter {id:?}: value {value} out of range")]
pub struct ParamError {
    /// Parameter.
    pub id: protocol::ParamId,
    /// Refused value.
    pub value: f64,
}

/// Why a SetParam was refused.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum SetParamError {
    /// The value is outside the parameter's natural range.
    #[error(transparent)]
    Range(#[from] ParamError),
    /// The value lies beyond the ceiling from the configuration file (a safety limit
    /// can only be narrowed; a gain only raised up to its factor).
    #[error("parameter {id:?}: {value} beyond the configured ceiling {ceiling}")]
    BeyondCeiling {
        /// Parameter.
        id: protocol::ParamId,
        /// Refused value.
        value: f64,
        /// The ceiling.
        ceiling: f64,
    },
    /// Safety limits change only while the drives are disabled.
    #[error("parameter {0:?} is a safety limit: change it only while disarmed")]
    Armed(protocol::ParamId),
}

impl SetParamError {
    /// The Nack code the board answers with.
    pub fn nack_code(&self) -> protocol::NackCode {
        match self {
            SetParamError::Range(_) => protocol::NackCode::InvalidValue,
            SetParamError::BeyondCeiling { .. } => protocol::NackCode::BeyondCeiling,
            SetParamError::Armed(_) => protocol::NackCode::InvalidState,
        }
    }
}
