//! Input safety: from raw readings and events to gated motion.
//!
//! Per update, [`InputGuard::update`] takes the source's latest [`InputReading`] and the
//! events of this poll, and returns a [`GuardOutput`]: the twist the target may move with
//! (or zero), gamma, the reason motion is inhibited (if it is), the momentary command
//! actions to execute and human-readable messages.
//!
//! Semantics (the safety contract the teleoperation loop relies on):
//!
//! - **Scaling.** Per axis `i`: `a = sign[i] * axes[i]`; inside the deadzone (`|a| <= dz`)
//!   the axis is 0, outside it is rescaled continuously, `(|a| - dz) / (1 - dz)` with the
//!   sign of `a`, then multiplied by `scale[i]` (m/s for x y z, rad/s for rx ry rz at full
//!   deflection). The twist is not multiplied by gamma: the loop applies
//!   `p += gamma * v * dt`.
//! - **No event means unchanged.** spacenavd sends events only when the reading changes, so
//!   a constant deflection produces no events; the guard holds the last reading, it does not
//!   decay it to zero.
//! - **Stuck axis.** Because a held reading could also be a stuck sensor or a lost event
//!   stream, an axis outside the deadzone whose value has not changed for longer than
//!   `stuck_timeout_s` (host receive time, per axis) is treated as stuck: motion stops with a
//!   message. A hand on a real SpaceMouse never holds a count exactly constant for
//!   seconds. (spacenavd's `period` field is measured by the daemon between its own events
//!   and cannot announce a silence in progress, so it is recorded but not used here.)
//! - **Deadman.** Motion (and needle insertion/retraction) passes only while the deadman is
//!   held: a device button, or a key (`KeyDown`/`KeyUp` of `deadman`), or `none` (scripts,
//!   simulation).
//! - **Clutch.** The clutch key toggles a clutched state in which device motion is ignored.
//! - **Latched stops.** The stop key, a stuck axis and a disconnect (`Disconnected` event,
//!   socket EOF, HID read error, or a reading with `connected == false`) latch motion off.
//!   Motion resumes only after an `arm` key while the device is connected and every axis is
//!   back inside the deadzone (so the robot never jumps on re-arm).
//! - **Gamma** steps by `gamma_step` within `[gamma_min, 1]`, `gamma_min > 0`, with the two
//!   side buttons (`gamma_down_button`, `gamma_up_button`) or the `gamma_down`/`gamma_up`
//!   keys, as in the paper.

use super::{AXIS_NAMES, InputEvent, InputReading, KeyAction, N_AXES};

/// What holds the deadman.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeadmanSource {
    /// No deadman (scripted input, simulation only).
    None,
    /// A device button, held.
    Button(u8),
    /// The `deadman` command key, held.
    Key,
}

/// The guard's parameters (from the `devices` section of the configuration).
#[derive(Clone, Debug, PartialEq)]
pub struct GuardConfig {
    /// Deadzone in normalised units, `[0, 1)`.
    pub deadzone: f64,
    /// Full-deflection rate per axis: m/s (x y z), rad/s (rx ry rz).
    pub scale: [f64; N_AXES],
    /// +1 or -1 per axis.
    pub sign: [f64; N_AXES],
    /// Deadman source.
    pub deadman: DeadmanSource,
    /// Seconds an axis outside the deadzone may hold one value before it counts as stuck.
    pub stuck_timeout_s: f64,
    /// Initial gamma, in `[gamma_min, 1]`.
    pub gamma_default: f64,
    /// Gamma step per button/key press.
    pub gamma_step: f64,
    /// Smallest gamma (> 0).
    pub gamma_min: f64,
    /// Device button that decreases gamma (left side button, 0 on SpaceMice).
    pub gamma_down_button: Option<u8>,
    /// Device button that increases gamma (right side button, 1).
    pub gamma_up_button: Option<u8>,
}

impl Default for GuardConfig {
    fn default() -> Self {
        Self {
            deadzone: 0.05,
            scale: [0.01, 0.01, 0.01, 0.2, 0.2, 0.2],
            sign: [1.0; N_AXES],
            deadman: DeadmanSource::Key,
            stuck_timeout_s: 5.0,
            gamma_default: 0.5,
            gamma_step: 0.1,
            gamma_min: 0.1,
            gamma_down_button: Some(0),
            gamma_up_button: Some(1),
        }
    }
}

/// Why motion is inhibited, most severe first.
#[derive(Clone, Debug, PartialEq)]
pub enum Inhibit {
    /// The device is gone (latched until re-armed on a connected device).
    Disconnected(String),
    /// The stop key was pressed (latched).
    Stopped,
    /// An axis held one non-zero value too long (latched).
    StuckAxis {
        /// Axis index (0..6, see [`AXIS_NAMES`]).
        axis: usize,
        /// The value it is stuck at.
        value: f64,
    },
    /// The clutch is engaged.
    Clutched,
    /// The deadman is not held.
    NoDeadman,
}

impl Inhibit {
    /// A one-line description for the status display and the log.
    pub fn describe(&self) -> String {
        match self {
            Inhibit::Disconnected(r) => format!("input device lost: {r}"),
            Inhibit::Stopped => "stopped by the operator".into(),
            Inhibit::StuckAxis { axis, value } => format!(
                "axis {} stuck at {value:.3}: motion stopped; centre the device and arm again",
                AXIS_NAMES[*axis]
            ),
            Inhibit::Clutched => "clutch engaged".into(),
            Inhibit::NoDeadman => "deadman not held".into(),
        }
    }

    /// Whether this inhibit is latched (needs an arm to clear).
    pub fn is_latched(&self) -> bool {
        matches!(
            self,
            Inhibit::Disconnected(_) | Inhibit::Stopped | Inhibit::StuckAxis { .. }
        )
    }
}

/// The guard's answer for one update.
#[derive(Clone, Debug, PartialEq)]
pub struct GuardOutput {
    /// `[vx vy vz wx wy wz]`: m/s and rad/s, signed, deadzoned, scaled; all zero when
    /// inhibited. Not multiplied by gamma.
    pub twist: [f64; N_AXES],
    /// Current gamma.
    pub gamma: f64,
    /// Why motion is inhibited, if it is.
    pub inhibit: Option<Inhibit>,
    /// Momentary actions to execute, in order: `insert`, `retract` (only while motion is
    /// allowed), `arm`, `disarm`, `stop`.
    pub actions: Vec<KeyAction>,
    /// New messages for the operator (transitions into an inhibit, refused arm...).
    pub messages: Vec<String>,
}

/// The input guard. See the module documentation for the semantics.
#[derive(Clone, Debug)]
pub struct InputGuard {
    cfg: GuardConfig,
    gamma: f64,
    last_axes: [f64; N_AXES],
    changed_at: [f64; N_AXES],
    started: bool,
    deadman_key: bool,
    clutched: bool,
    latched: Option<Inhibit>,
    last_inhibit: Option<Inhibit>,
}

impl InputGuard {
    /// A guard with `cfg` (assumed validated by the configuration).
    pub fn new(cfg: GuardConfig) -> Self {
        let gamma = cfg.gamma_default.clamp(cfg.gamma_min, 1.0);
        Self {
            cfg,
            gamma,
            last_axes: [0.0; N_AXES],
            changed_at: [0.0; N_AXES],
            started: false,
            deadman_key: false,
            clutched: false,
            latched: None,
            last_inhibit: None,
        }
    }

    /// Current gamma.
    pub fn gamma(&self) -> f64 {
        self.gamma
    }

    /// The configuration.
    pub fn config(&self) -> &GuardConfig {
        &self.cfg
    }

    /// Deadzoned, signed, scaled value of one axis.
    pub fn shape_axis(&self, i: usize, v: f64) -> f64 {
        let a = self.cfg.sign[i] * v;
        let dz = self.cfg.deadzone;
        if !a.is_finite() || a.abs() <= dz {
            0.0
        } else {
            a.signum() * (a.abs() - dz) / (1.0 - dz) * self.cfg.scale[i]
        }
    }

    fn outside_deadzone(&self, v: f64) -> bool {
        v.abs() > self.cfg.deadzone
    }

    fn step_gamma(&mut self, up: bool) {
        let g = if up {
            self.gamma + self.cfg.gamma_step
        } else {
            self.gamma - self.cfg.gamma_step
        };
        // Snap to the step grid to avoid drift from repeated float additions.
        let g = (g / self.cfg.gamma_step).round() * self.cfg.gamma_step;
        self.gamma = g.clamp(self.cfg.gamma_min, 1.0);
    }

    fn note_axes(&mut self, axes: &[f64; N_AXES], now: f64) {
        for (i, v) in axes.iter().enumerate() {
            if *v != self.last_axes[i] {
                self.last_axes[i] = *v;
                self.changed_at[i] = now;
            }
        }
    }

    /// One update at time `now` with the source's latest reading and this poll's events.
    pub fn update(
        &mut self,
        now: f64,
        reading: &InputReading,
        events: &[InputEvent],
    ) -> GuardOutput {
        let mut actions = Vec::new();
        let mut messages = Vec::new();
        if !self.started {
            self.started = true;
            self.changed_at = [now; N_AXES];
        }
        let mut pending_steps: Vec<KeyAction> = Vec::new();
        for ev in events {
            match ev {
                InputEvent::Motion { axes, .. } => self.note_axes(axes, now),
                InputEvent::ButtonPress(n) => {
                    if Some(*n) == self.cfg.gamma_down_button {
                        self.step_gamma(false);
                    } else if Some(*n) == self.cfg.gamma_up_button {
                        self.step_gamma(true);
                    }
                }
                InputEvent::ButtonRelease(_) => {}
                InputEvent::KeyDown(a) => match a {
                    KeyAction::GammaUp => self.step_gamma(true),
                    KeyAction::GammaDown => self.step_gamma(false),
                    KeyAction::Deadman => self.deadman_key = true,
                    KeyAction::Clutch => {
                        self.clutched = !self.clutched;
                        messages.push(if self.clutched {
                            "clutch engaged: device motion ignored".to_string()
                        } else {
                            "clutch released".to_string()
                        });
                    }
                    KeyAction::Stop => {
                        self.latched = Some(Inhibit::Stopped);
                        actions.push(KeyAction::Stop);
                    }
                    KeyAction::Arm => {
                        self.try_arm(reading, &mut messages);
                        actions.push(KeyAction::Arm);
                    }
                    KeyAction::Disarm => actions.push(KeyAction::Disarm),
                    KeyAction::Insert | KeyAction::Retract => pending_steps.push(*a),
                },
                InputEvent::KeyUp(KeyAction::Deadman) => self.deadman_key = false,
                InputEvent::KeyUp(_) => {}
                InputEvent::Disconnected { reason } => {
                    self.latched = Some(Inhibit::Disconnected(reason.clone()));
                }
            }
        }
        // The reading is the truth for the axes even if an event was missed.
        self.note_axes(&reading.axes, now);
        if !reading.connected && !matches!(self.latched, Some(Inhibit::Disconnected(_))) {
            self.latched = Some(Inhibit::Disconnected("device reports disconnected".into()));
        }
        if self.latched.is_none() {
            let stuck = (0..N_AXES).find(|&i| {
                self.outside_deadzone(self.last_axes[i])
                    && now - self.changed_at[i] > self.cfg.stuck_timeout_s
            });
            if let Some(axis) = stuck {
                self.latched = Some(Inhibit::StuckAxis {
                    axis,
                    value: self.last_axes[axis],
                });
            }
        }
        let deadman = match self.cfg.deadman {
            DeadmanSource::None => true,
            DeadmanSource::Button(n) => reading.button(n),
            DeadmanSource::Key => self.deadman_key,
        };
        let inhibit = if let Some(l) = &self.latched {
            Some(l.clone())
        } else if self.clutched {
            Some(Inhibit::Clutched)
        } else if !deadman {
            Some(Inhibit::NoDeadman)
        } else {
            None
        };
        if inhibit != self.last_inhibit
            && let Some(i) = &inhibit
        {
            messages.push(i.describe());
        }
        self.last_inhibit = inhibit.clone();
        let mut twist = [0.0; N_AXES];
        if inhibit.is_none() {
            for (i, t) in twist.iter_mut().enumerate() {
                *t = self.shape_axis(i, reading.axes[i]);
            }
        }
        for a in pending_steps {
            if inhibit.is_none() {
                actions.push(a);
            } else {
                messages.push(format!("{a} ignored: motion inhibited"));
            }
        }
        GuardOutput {
            twist,
            gamma: self.gamma,
            inhibit,
            actions,
            messages,
        }
    }

    fn try_arm(&mut self, reading: &InputReading, messages: &mut Vec<String>) {
        if self.latched.is_none() {
            return;
        }
        if !reading.connected {
            messages.push("cannot arm: input device is disconnected".into());
            return;
        }
        if let Some(i) = (0..N_AXES).find(|&i| self.outside_deadzone(reading.axes[i])) {
            messages.push(format!(
                "cannot arm: axis {} is deflected ({:.3}); centre the device first",
                AXIS_NAMES[i], reading.axes[i]
            ));
            return;
        }
        self.latched = None;
        messages.push("armed: latched stop cleared".into());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reading(axes: [f64; 6]) -> InputReading {
        InputReading {
            axes,
            ..InputReading::default()
        }
    }

    fn cfg_no_deadman() -> GuardConfig {
        GuardConfig {
            deadman: DeadmanSource::None,
            ..GuardConfig::default()
        }
    }

    #[test]
    fn deadzone_scale_sign() {
        let mut cfg = cfg_no_deadman();
        cfg.deadzone = 0.1;
        cfg.sign[1] = -1.0;
        cfg.scale = [1.0, 1.0, 1.0, 2.0, 2.0, 2.0];
        let g = InputGuard::new(cfg);
        assert_eq!(g.shape_axis(0, 0.05), 0.0);
        assert_eq!(g.shape_axis(0, 0.1), 0.0);
        assert!((g.shape_axis(0, 1.0) - 1.0).abs() < 1e-12);
        assert!((g.shape_axis(0, 0.55) - 0.5).abs() < 1e-12);
        assert!((g.shape_axis(1, 0.55) + 0.5).abs() < 1e-12);
        assert!((g.shape_axis(3, -1.0) + 2.0).abs() < 1e-12);
        assert_eq!(g.shape_axis(0, f64::NAN), 0.0);
    }

    #[test]
    fn held_reading_is_not_zero_until_stuck() {
        let mut g = InputGuard::new(cfg_no_deadman());
        let r = reading([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let m = [InputEvent::Motion {
            axes: r.axes,
            period_ms: Some(8),
        }];
        let out = g.update(0.0, &r, &m);
        assert!(out.inhibit.is_none());
        assert!(out.twist[0] > 0.0);
        // No events for 4.9 s: still moving with the held value.
        let out = g.update(4.9, &r, &[]);
        assert!(out.inhibit.is_none());
        assert!(out.twist[0] > 0.0);
        // Past the stuck timeout: stop, latched, with a message naming the axis.
        let out = g.update(5.2, &r, &[]);
        assert!(matches!(
            out.inhibit,
            Some(Inhibit::StuckAxis { axis: 0, .. })
        ));
        assert_eq!(out.twist, [0.0; 6]);
        assert!(out.messages.iter().any(|m| m.contains("axis x stuck")));
        // Changing the value does not clear a latch; arm while deflected is refused.
        let r2 = reading([0.6, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let out = g.update(5.3, &r2, &[InputEvent::KeyDown(KeyAction::Arm)]);
        assert!(out.inhibit.is_some());
        assert!(out.messages.iter().any(|m| m.contains("cannot arm")));
        // Centred + arm: moving again.
        let r0 = reading([0.0; 6]);
        let out = g.update(5.4, &r0, &[InputEvent::KeyDown(KeyAction::Arm)]);
        assert!(out.inhibit.is_none());
        assert_eq!(out.actions, vec![KeyAction::Arm]);
        // A zero axis never counts as stuck.
        let out = g.update(100.0, &r0, &[]);
        assert!(out.inhibit.is_none());
    }

    #[test]
    fn deadman_key_and_button_gate_motion() {
        let mut g = InputGuard::new(GuardConfig::default());
        let r = reading([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let out = g.update(0.0, &r, &[]);
        assert_eq!(out.inhibit, Some(Inhibit::NoDeadman));
        assert_eq!(out.twist, [0.0; 6]);
        let out = g.update(0.1, &r, &[InputEvent::KeyDown(KeyAction::Deadman)]);
        assert!(out.inhibit.is_none());
        assert!(out.twist[0] > 0.0);
        let out = g.update(0.2, &r, &[InputEvent::KeyUp(KeyAction::Deadman)]);
        assert_eq!(out.inhibit, Some(Inhibit::NoDeadman));

        let mut g = InputGuard::new(GuardConfig {
            deadman: DeadmanSource::Button(2),
            ..GuardConfig::default()
        });
        let mut r = reading([0.0, 0.5, 0.0, 0.0, 0.0, 0.0]);
        assert!(g.update(0.0, &r, &[]).inhibit.is_some());
        r.buttons = 1 << 2;
        let out = g.update(0.1, &r, &[InputEvent::ButtonPress(2)]);
        assert!(out.inhibit.is_none());
        assert!(out.twist[1] > 0.0);
    }

    #[test]
    fn insertion_steps_are_gated_too() {
        let mut g = InputGuard::new(GuardConfig::default());
        let r = reading([0.0; 6]);
        let out = g.update(0.0, &r, &[InputEvent::KeyDown(KeyAction::Insert)]);
        assert!(out.actions.is_empty());
        assert!(out.messages.iter().any(|m| m.contains("insert ignored")));
        let out = g.update(
            0.1,
            &r,
            &[
                InputEvent::KeyDown(KeyAction::Deadman),
                InputEvent::KeyDown(KeyAction::Insert),
                InputEvent::KeyDown(KeyAction::Retract),
            ],
        );
        assert_eq!(out.actions, vec![KeyAction::Insert, KeyAction::Retract]);
    }

    #[test]
    fn stop_and_disconnect_latch() {
        let mut g = InputGuard::new(cfg_no_deadman());
        let r = reading([0.3, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let out = g.update(0.0, &r, &[InputEvent::KeyDown(KeyAction::Stop)]);
        assert_eq!(out.inhibit, Some(Inhibit::Stopped));
        assert_eq!(out.actions, vec![KeyAction::Stop]);
        let out = g.update(1.0, &r, &[]);
        assert_eq!(out.inhibit, Some(Inhibit::Stopped));
        let r0 = reading([0.0; 6]);
        assert!(
            g.update(1.1, &r0, &[InputEvent::KeyDown(KeyAction::Arm)])
                .inhibit
                .is_none()
        );

        let out = g.update(
            2.0,
            &r0,
            &[InputEvent::Disconnected {
                reason: "spacenavd closed the socket".into(),
            }],
        );
        assert!(matches!(out.inhibit, Some(Inhibit::Disconnected(ref s)) if s.contains("closed")));
        assert!(out.messages.iter().any(|m| m.contains("input device lost")));
        // Arming while the reading says disconnected is refused.
        let gone = InputReading {
            connected: false,
            ..InputReading::default()
        };
        let out = g.update(2.1, &gone, &[InputEvent::KeyDown(KeyAction::Arm)]);
        assert!(out.inhibit.is_some());
        assert!(out.messages.iter().any(|m| m.contains("disconnected")));
        // A reading flagged disconnected latches even without the event.
        let mut g = InputGuard::new(cfg_no_deadman());
        assert!(matches!(
            g.update(0.0, &gone, &[]).inhibit,
            Some(Inhibit::Disconnected(_))
        ));
    }

    #[test]
    fn gamma_steps_within_bounds() {
        let mut g = InputGuard::new(cfg_no_deadman());
        let r = reading([0.0; 6]);
        assert!((g.gamma() - 0.5).abs() < 1e-12);
        for _ in 0..20 {
            g.update(0.0, &r, &[InputEvent::ButtonPress(1)]);
        }
        assert_eq!(g.gamma(), 1.0);
        for _ in 0..20 {
            g.update(0.0, &r, &[InputEvent::ButtonPress(0)]);
        }
        assert!((g.gamma() - 0.1).abs() < 1e-12);
        assert!(g.gamma() > 0.0);
        g.update(0.0, &r, &[InputEvent::KeyDown(KeyAction::GammaUp)]);
        assert!((g.gamma() - 0.2).abs() < 1e-12);
    }

    #[test]
    fn clutch_toggles() {
        let mut g = InputGuard::new(cfg_no_deadman());
        let r = reading([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let out = g.update(0.0, &r, &[InputEvent::KeyDown(KeyAction::Clutch)]);
        assert_eq!(out.inhibit, Some(Inhibit::Clutched));
        let out = g.update(0.1, &r, &[InputEvent::KeyDown(KeyAction::Clutch)]);
        assert!(out.inhibit.is_none());
    }
}
