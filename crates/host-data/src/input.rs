//! The input vocabulary, device-independent: the state of a device ([`InputReading`]: six
//! axes and the buttons), what happens on it ([`InputEvent`]) and the host's command keys
//! ([`KeyAction`]). The devices themselves (spacenavd, HID, the terminal, scripts) are the
//! host's; the configuration, the recorder and the Python module share these types.
//!
//! Axis convention of a reading: `axes = [x, y, z, rx, ry, rz]` in the device's own frame
//! and sign (as the device reports them), normalised by the device's full-scale deflection
//! so that a full push is about 1.0 (readings may exceed 1 slightly). Scaling to m/s and
//! rad/s, sign flips and the deadzone are the input guard's job, from the configuration.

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
