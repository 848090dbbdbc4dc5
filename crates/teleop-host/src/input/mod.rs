//! Input devices, device-independent.
//!
//! Every source ([`spacenav::SpacenavClient`], [`hid::HidSource`], [`keyboard::KeyboardSource`],
//! [`script::ScriptPlayer`]) implements [`InputSource`]: a non-blocking `poll` that returns
//! the latest [`InputReading`] (the state: six axes and the buttons) and appends the
//! [`InputEvent`]s that arrived since the previous poll. [`guard::InputGuard`] turns readings
//! and events into gated motion for the teleoperation loop.
//!
//! Axis convention of a reading: `axes = [x, y, z, rx, ry, rz]` in the device's own frame
//! and sign (as the device reports them), normalised by the device's full-scale deflection
//! so that a full push is about 1.0 (readings may exceed 1 slightly). Scaling to m/s and
//! rad/s, sign flips and the deadzone are the guard's job, from the configuration.
//!
//! Time: sources never read the wall clock for their semantics; the caller passes `now`
//! (seconds on a monotonic clock of its choice) to `poll`, and readings and events carry
//! that time.

pub mod guard;
pub mod hid;
pub mod keyboard;
pub mod script;
pub mod spacenav;

pub use guard::{GuardConfig, GuardOutput, Inhibit, InputGuard};

pub use host_data::input::*;

/// Why an input source failed.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// Could not connect to or open the device; names it.
    #[error("cannot open input {what}: {source}")]
    Open {
        /// What was being opened (socket path, HID device).
        what: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// An I/O error while talking to the device.
    #[error("input I/O error on {what}: {source}")]
    Io {
        /// The device.
        what: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The peer broke the protocol.
    #[error("input protocol error on {what}: {detail}")]
    Protocol {
        /// The device.
        what: String,
        /// What was wrong.
        detail: String,
    },
    /// No device of a supported kind was found.
    #[error("no input device found: {0}")]
    NotFound(String),
    /// The device backend is not built into this binary.
    #[error("input backend not available: {0}")]
    Unavailable(String),
}

/// A source of input: polled without blocking by the teleoperation loop.
pub trait InputSource {
    /// A short name for messages ("spacenav", "hid", "keyboard", "script").
    fn name(&self) -> &str;

    /// Reads everything available without blocking. Appends the events that arrived since
    /// the previous poll to `events` (in order) and returns the latest state. `now` is the
    /// caller's monotonic time in seconds, used to stamp what arrives.
    ///
    /// A device that goes away is reported once as [`InputEvent::Disconnected`]; after that
    /// the reading has `connected == false` and zero axes. `Err` is for failures that are
    /// not a clean unplug (a protocol violation).
    fn poll(&mut self, now: f64, events: &mut Vec<InputEvent>) -> Result<InputReading, InputError>;
}
