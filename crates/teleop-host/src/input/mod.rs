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

use std::fmt;

/// Number of device axes: x, y, z, rx, ry, rz.
pub const N_AXES: usize = 6;

/// Names of the axes, in reading order.
pub const AXIS_NAMES: [&str; N_AXES] = ["x", "y", "z", "rx", "ry", "rz"];

crate::schema_struct! {
    /// The latest state of an input device.
    #[derive(Clone, Copy, Debug, PartialEq)]
    message = "ctbot.InputReading", "Input device state: axes [x, y, z, rx, ry, rz] normalised to about [-1, 1]";
    pub struct InputReading {
        /// `[x, y, z, rx, ry, rz]`, normalised to about [-1, 1] (full-scale deflection = 1).
        pub axes: [f64; N_AXES],
        /// Buttons held, bit `n` = button `n` (device numbering, 0-based).
        pub buttons: u32,
        /// Time of the last change of this state (seconds, the caller's clock).
        pub t: f64,
        /// False once the device is gone (unplugged, daemon closed the socket).
        pub connected: bool,
    }
}

impl Default for InputReading {
    fn default() -> Self {
        Self {
            axes: [0.0; N_AXES],
            buttons: 0,
            t: 0.0,
            connected: true,
        }
    }
}

impl InputReading {
    /// Whether button `n` is held.
    pub fn button(&self, n: u8) -> bool {
        n < 32 && self.buttons & (1 << n) != 0
    }
}

/// A command key of the host, independent of which physical key or button produced it.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum KeyAction {
    /// Insert the needle by one step (0.1 mm by default) along its axis (q7 +).
    Insert,
    /// Retract the needle by one step (q7 -).
    Retract,
    /// Increase gamma (motion scale) by one step, at most 1.
    GammaUp,
    /// Decrease gamma by one step, never to 0.
    GammaDown,
    /// Arm: allow motion (the loop's state machine decides).
    Arm,
    /// Disarm: hold position, no motion commands.
    Disarm,
    /// Stop now. Always mapped on the keyboard (Esc, Space, Ctrl-C) whatever the key map.
    Stop,
    /// Clutch: toggles whether device motion moves the target (dVRK-style clutch).
    Clutch,
    /// Deadman: motion is allowed only while this is held (when the deadman is a key).
    Deadman,
}

impl KeyAction {
    /// All actions, in a fixed order.
    pub const ALL: [KeyAction; 9] = [
        KeyAction::Insert,
        KeyAction::Retract,
        KeyAction::GammaUp,
        KeyAction::GammaDown,
        KeyAction::Arm,
        KeyAction::Disarm,
        KeyAction::Stop,
        KeyAction::Clutch,
        KeyAction::Deadman,
    ];

    /// The name used in scripts and in the configuration (`insert`, `gamma_up`, ...).
    pub fn name(self) -> &'static str {
        match self {
            KeyAction::Insert => "insert",
            KeyAction::Retract => "retract",
            KeyAction::GammaUp => "gamma_up",
            KeyAction::GammaDown => "gamma_down",
            KeyAction::Arm => "arm",
            KeyAction::Disarm => "disarm",
            KeyAction::Stop => "stop",
            KeyAction::Clutch => "clutch",
            KeyAction::Deadman => "deadman",
        }
    }

    /// Parses a name written by [`KeyAction::name`].
    pub fn from_name(s: &str) -> Option<KeyAction> {
        KeyAction::ALL.into_iter().find(|a| a.name() == s)
    }
}

impl fmt::Display for KeyAction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Something that happened on an input device.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum InputEvent {
    /// New axis values (normalised, see [`InputReading::axes`]).
    Motion {
        /// `[x, y, z, rx, ry, rz]`.
        axes: [f64; N_AXES],
        /// spacenavd's `period`: milliseconds since the daemon's previous motion event, if
        /// the source reports one.
        period_ms: Option<u32>,
    },
    /// Device button `n` pressed.
    ButtonPress(u8),
    /// Device button `n` released.
    ButtonRelease(u8),
    /// A command key went down (or repeated).
    KeyDown(KeyAction),
    /// A command key went up (only meaningful for held actions: deadman).
    KeyUp(KeyAction),
    /// The device is gone; motion must stop. Carries a human-readable reason.
    Disconnected {
        /// Why, e.g. "spacenavd closed the socket".
        reason: String,
    },
}

/// An event with the time (seconds, caller's clock) at which the source saw it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TimedEvent {
    /// Seconds.
    pub t: f64,
    /// The event.
    pub event: InputEvent,
}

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

/// Applies `event` to `reading` (what every source does to keep its state): motion replaces
/// the axes, buttons set or clear their bit, a disconnect zeroes the state.
pub fn apply_event(reading: &mut InputReading, event: &InputEvent, t: f64) {
    match event {
        InputEvent::Motion { axes, .. } => {
            reading.axes = *axes;
            reading.t = t;
        }
        InputEvent::ButtonPress(n) if *n < 32 => {
            reading.buttons |= 1 << n;
            reading.t = t;
        }
        InputEvent::ButtonRelease(n) if *n < 32 => {
            reading.buttons &= !(1 << n);
            reading.t = t;
        }
        InputEvent::Disconnected { .. } => {
            reading.axes = [0.0; N_AXES];
            reading.buttons = 0;
            reading.connected = false;
            reading.t = t;
        }
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_action_names_round_trip() {
        for a in KeyAction::ALL {
            assert_eq!(KeyAction::from_name(a.name()), Some(a));
        }
        assert_eq!(KeyAction::from_name("jump"), None);
    }

    #[test]
    fn apply_event_tracks_state() {
        let mut r = InputReading::default();
        apply_event(&mut r, &InputEvent::ButtonPress(3), 1.0);
        assert!(r.button(3));
        assert_eq!(r.t, 1.0);
        apply_event(
            &mut r,
            &InputEvent::Motion {
                axes: [0.5, 0.0, 0.0, 0.0, 0.0, -0.25],
                period_ms: Some(8),
            },
            2.0,
        );
        assert_eq!(r.axes[0], 0.5);
        assert_eq!(r.axes[5], -0.25);
        apply_event(&mut r, &InputEvent::ButtonRelease(3), 3.0);
        assert!(!r.button(3));
        apply_event(
            &mut r,
            &InputEvent::Disconnected { reason: "x".into() },
            4.0,
        );
        assert!(!r.connected);
        assert_eq!(r.axes, [0.0; 6]);
        // Out-of-range buttons are ignored, not a panic.
        apply_event(&mut r, &InputEvent::ButtonPress(40), 5.0);
        assert_eq!(r.buttons, 0);
        assert!(!r.button(40));
    }
}
