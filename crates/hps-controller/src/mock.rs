//! A mock board that is a real simulation: per axis a brushed DC motor with a 479:1
//! gearbox driving a load (inertia, viscous and Coulomb friction), x4 quadrature counts,
//! the H-bridge averaged over the 24.41 kHz PWM period, INA169 current sense with
//! offset and noise into the 12-bit ADC, limit switches at configurable positions, the
//! e-stop input and the FPGA watchdog (150 ticks of 10 kHz without a heartbeat toggle
//! force PWM off and zero all encoder counters; e-stop forces the same; it powers up in
//! reset; nothing latches).
//!
//! The plant integrates in 100 us sub-steps (the watchdog tick) up to the time of the
//! injected [`Clock`] whenever the board is accessed, so it advances with a
//! [`crate::clock::MockClock`] in tests and with real time in the daemon's sim mode.
//!
//! Motor model (per axis, motor side), with u = duty/2047 in [-1, 1]:
//!
//! ```text
//! L di/dt = u V - R i - ke w           (solved exactly per sub-step)
//! J dw/dt = kt i - b w - tc sgn(w)     (J = rotor + load / N^2; sticks when |kt i| < tc)
//! counts  = floor(theta * cpr / 2 pi) - counts at the last counter reset
//! ```
//!
//! PWM low (disabled, watchdog) shorts the winding through the low-side switches
//! (MAX14870 brake), so a coasting motor brakes on its back-EMF.
//!
//! What the gearbox drives is a [`Plant`]: the default [`LumpedLoad`] is the inertia
//! `load_inertia` at each output with no external torque (the equations above); with the
//! `rapier` feature, `crate::twin_plant` puts the robot's dynamic twin there (the load
//! torque `tau_load` of its belts and cables enters as `J dw/dt = kt i - tau_load - ...`).

use crate::clock::{Clock, Nanos};
use crate::hal::{Board, BoardError, BoardErrorKind, Inputs, LimitWiring, MAX_DUTY, N_ADC};
use crate::{N_AUX, N_AXES};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;
use std::sync::{Arc, Mutex};

/// Electrical and mechanical data of one simulated drive.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotorParams {
    /// Supply voltage, V.
    pub supply_v: f64,
    /// Terminal resistance, ohm.
    pub resistance: f64,
    /// Terminal inductance, H.
    pub inductance: f64,
    /// Torque constant, Nm/A (= back-EMF constant, V s/rad).
    pub kt: f64,
    /// Rotor inertia, kg m^2.
    pub rotor_inertia: f64,
    /// Gear ratio (motor turns per output turn).
    pub gear_ratio: f64,
    /// Load inertia at the gearbox output, kg m^2.
    pub load_inertia: f64,
    /// Viscous friction at the motor shaft, Nm s/rad.
    pub viscous: f64,
    /// Coulomb friction at the motor shaft (gearbox losses), Nm.
    pub coulomb: f64,
    /// Encoder counts per motor revolution (x4).
    pub counts_per_rev: f64,
}

impl Default for MotorParams {
    /// A Maxon RE-class 24 V motor with a 10 900 rpm no-load speed (kt = 60 / (2 pi *
    /// 10900 / 24) = 21.0 mNm/A), 479:1 gearbox and 500-line encoder (2000 counts/rev).
    /// R, L, J and friction are typical values for that class (not from a data sheet).
    fn default() -> Self {
        MotorParams {
            supply_v: 24.0,
            resistance: 2.18,
            inductance: 0.24e-3,
            kt: 60.0 / (2.0 * PI * 10_900.0 / 24.0),
            rotor_inertia: 1.08e-6,
            gear_ratio: 479.0,
            load_inertia: 2.0e-3,
            viscous: 2.0e-7,
            coulomb: 1.5e-3,
            counts_per_rev: 2000.0,
        }
    }
}

/// Configuration of the simulated board.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MockConfig {
    /// Drive data, the same for every axis.
    pub motor: MotorParams,
    /// Position of each axis' limit switch in motor counts (plant frame: 0 at start-up);
    /// the switch is active at or beyond it in the direction of its sign.
    pub switch_position: [i64; N_AXES],
    /// Initial motor position, counts.
    pub initial_counts: [i64; N_AXES],
    /// ADC offset of each current channel, counts.
    pub adc_offset: [u16; N_ADC],
    /// Peak-to-peak uniform ADC noise, counts.
    pub adc_noise: u16,
    /// PRNG seed (noise is deterministic).
    pub seed: u64,
    /// FPGA watchdog timeout, ms (the hardware: 15). Simulations on a loaded machine
    /// may raise it.
    pub watchdog_timeout_ms: f64,
    /// Simulated software fault: the board access panics once the plant's time passes
    /// this many ms (tests of the daemon's crash handling; `None` in normal use).
    pub panic_after_ms: Option<f64>,
}

impl Default for MockConfig {
    fn default() -> Self {
        MockConfig {
            motor: MotorParams::default(),
            switch_position: [200_000; N_AXES],
            initial_counts: [0; N_AXES],
            adc_offset: [21, 17, 25, 19, 23, 18, 22, 20],
            adc_noise: 6,
            seed: 0x5EED_CAFE,
            watchdog_timeout_ms: 15.0,
            panic_after_ms: None,
        }
    }
}

/// A fault to inject into the simulation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Injection {
    /// Add `counts` to the encoder counter once (a glitch / missed edges).
    EncoderJump {
        /// Axis.
        axis: usize,
        /// Jump, counts.
        counts: i64,
    },
    /// Freeze (true) or release the encoder counter (disconnected encoder).
    EncoderFrozen {
        /// Axis.
        axis: usize,
        /// Frozen.
        frozen: bool,
    },
    /// Lock (true) or release the rotor (stuck mechanism).
    StuckMotor {
        /// Axis.
        axis: usize,
        /// Stuck.
        stuck: bool,
    },
    /// Open the winding (true: no current, no torque) or reconnect it.
    DisconnectedMotor {
        /// Axis.
        axis: usize,
        /// Disconnected.
        disconnected: bool,
    },
    /// Add `amps` to the current the sensor sees (winding short / sensor fault).
    ExtraCurrent {
        /// Axis.
        axis: usize,
        /// Extra current, A.
        amps: f64,
    },
    /// Press (true) or release the emergency stop.
    EStop(bool),
    /// Force a limit switch to read active (`Some(true)`), inactive (`Some(false)`,
    /// a broken switch) or restore it (`None`).
    Switch {
        /// Axis.
        axis: usize,
        /// Forced state.
        forced: Option<bool>,
    },
    /// Make every register read fail (true: a bus error on the FPGA bridge) or work again.
    ReadError(bool),
}

/// What an outside observer sees of the simulation (a test, or the daemon's sim mode).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Observation {
    /// Plant time, ns.
    pub time_ns: Nanos,
    /// Duty written by the controller (before masks).
    pub pwm: [i16; N_AXES],
    /// Whether any H-bridge is actually driven (no disable mask, no watchdog reset).
    pub powered: bool,
    /// The FPGA watchdog holds everything in reset.
    pub watchdog_reset: bool,
    /// True motor positions, counts (plant frame).
    pub true_counts: [i64; N_AXES],
    /// Motor currents, A.
    pub current: [f64; N_AXES],
}

/// What the motors drive: the load behind each gearbox.
pub trait Plant: Send {
    /// Inertia at each gearbox output that moves rigidly with the rotor (kg m^2); it is
    /// added to the rotor as `load / N^2`.
    fn load_inertia(&self, motor: &MotorParams) -> f64;
    /// Advances the load by `dt` s with the motors at `theta` (motor shaft rad, plant
    /// frame) and writes the torque it pulls back with at each motor shaft (Nm).
    fn load_torque(&mut self, dt: f64, theta: &[f64; N_AXES], out: &mut [f64; N_AXES]);
}

/// The default plant: `MotorParams::load_inertia` on every output, no external torque.
#[derive(Clone, Copy, Debug, Default)]
pub struct LumpedLoad;

impl Plant for LumpedLoad {
    fn load_inertia(&self, motor: &MotorParams) -> f64 {
        motor.load_inertia
    }

    fn load_torque(&mut self, _dt: f64, _theta: &[f64; N_AXES], out: &mut [f64; N_AXES]) {
        *out = [0.0; N_AXES];
    }
}

/// The initial motor shaft angles of `cfg` (rad, plant frame): the middle of each axis'
/// initial count. A plant with its own state starts from them.
pub fn initial_angles(cfg: &MockConfig) -> [f64; N_AXES] {
    let counts_per_rad = cfg.motor.counts_per_rev / (2.0 * PI);
    core::array::from_fn(|i| (cfg.initial_counts[i] as f64 + 0.5) / counts_per_rad)
}

#[derive(Default)]
struct Shared {
    pending: Vec<Injection>,
    obs: Observation,
}

/// Handle to a [`MockBoard`] owned by another thread: inject faults and observe it. The
/// board picks injections up at its next access (it never waits for the handle).
#[derive(Clone, Default)]
pub struct MockHandle(Arc<Mutex<Shared>>);

impl MockHandle {
    /// Queues a fault injection.
    pub fn inject(&self, inj: Injection) {
        if let Ok(mut s) = self.0.lock() {
            s.pending.push(inj);
        }
    }
    /// The latest observation published by the board.
    pub fn observe(&self) -> Observation {
        self.0.lock().map(|s| s.obs).unwrap_or_default()
    }
}

#[derive(Clone, Copy, Debug, Default)]
struct AxisState {
    theta: f64,
    omega: f64,
    current: f64,
    counter_base: i64,
    glitch: i64,
    frozen_at: Option<i32>,
    stuck: bool,
    open: bool,
    extra_current: f64,
    switch_forced: Option<bool>,
}

/// Errors of the mock (it has none in practice; the type exists for the trait).
#[derive(Debug, thiserror::Error)]
#[error("mock board error")]
pub struct MockError;

impl BoardError for MockError {
    fn kind(&self) -> BoardErrorKind {
        BoardErrorKind::Io
    }
}

const SUBSTEP_NS: Nanos = 100_000;

/// The simulated board.
pub struct MockBoard<C: Clock> {
    clock: C,
    cfg: MockConfig,
    wiring: LimitWiring,
    t: Nanos,
    axes: [AxisState; N_AXES],
    pwm: [i16; N_AXES],
    disabled: bool,
    estop: bool,
    read_error: bool,
    last_pet: Option<Nanos>,
    wd_reset: bool,
    rng: u64,
    leds: u8,
    handle: MockHandle,
    plant: Box<dyn Plant>,
    load: [f64; N_AXES],
    // Derived constants.
    counts_per_rad: f64,
    inertia: f64,
    elec_decay: f64,
    wd_timeout_ns: Nanos,
}

impl<C: Clock> MockBoard<C> {
    /// A board at the clock's current time, powered up (watchdog in reset until the
    /// first heartbeat).
    pub fn new(clock: C, cfg: MockConfig, wiring: LimitWiring) -> Self {
        Self::with_plant(clock, cfg, wiring, Box::new(LumpedLoad))
    }

    /// A board whose motors drive `plant`.
    pub fn with_plant(
        clock: C,
        cfg: MockConfig,
        wiring: LimitWiring,
        plant: Box<dyn Plant>,
    ) -> Self {
        let m = cfg.motor;
        let counts_per_rad = m.counts_per_rev / (2.0 * PI);
        let mut axes = [AxisState::default(); N_AXES];
        for (a, theta) in axes.iter_mut().zip(initial_angles(&cfg)) {
            a.theta = theta;
        }
        let t = clock.now_ns();
        let mut b = MockBoard {
            clock,
            inertia: m.rotor_inertia + plant.load_inertia(&m) / (m.gear_ratio * m.gear_ratio),
            plant,
            load: [0.0; N_AXES],
            elec_decay: (-(SUBSTEP_NS as f64 * 1e-9) * m.resistance / m.inductance).exp(),
            counts_per_rad,
            wd_timeout_ns: (cfg.watchdog_timeout_ms * 1e6) as Nanos,
            rng: cfg.seed | 1,
            cfg,
            wiring,
            t,
            axes,
            pwm: [0; N_AXES],
            disabled: true,
            estop: false,
            read_error: false,
            last_pet: None,
            wd_reset: true,
            leds: 0,
            handle: MockHandle::default(),
        };
        b.update_reset(t);
        b
    }

    /// A handle for another thread (fault injection and observation).
    pub fn handle(&self) -> MockHandle {
        self.handle.clone()
    }

    /// Injects a fault now.
    pub fn inject(&mut self, inj: Injection) {
        self.advance();
        match inj {
            Injection::EncoderJump { axis, counts } => self.axes[axis].glitch += counts,
            Injection::EncoderFrozen { axis, frozen } => {
                self.axes[axis].frozen_at = if frozen {
                    Some(self.counter(axis))
                } else {
                    None
                };
            }
            Injection::StuckMotor { axis, stuck } => {
                self.axes[axis].stuck = stuck;
                if stuck {
                    self.axes[axis].omega = 0.0;
                }
            }
            Injection::DisconnectedMotor { axis, disconnected } => {
                self.axes[axis].open = disconnected
            }
            Injection::ExtraCurrent { axis, amps } => self.axes[axis].extra_current = amps,
            Injection::EStop(on) => {
                self.estop = on;
                self.update_reset(self.t);
            }
            Injection::Switch { axis, forced } => self.axes[axis].switch_forced = forced,
            Injection::ReadError(on) => self.read_error = on,
        }
    }

    /// What an observer sees now.
    pub fn observe(&mut self) -> Observation {
        self.advance();
        self.observation()
    }

    fn observation(&self) -> Observation {
        Observation {
            time_ns: self.t,
            pwm: self.pwm,
            powered: !self.disabled && !self.wd_reset,
            watchdog_reset: self.wd_reset,
            true_counts: core::array::from_fn(|i| self.abs_counts(i)),
            current: core::array::from_fn(|i| self.axes[i].current),
        }
    }

    /// The board LEDs last written.
    pub fn leds(&self) -> u8 {
        self.leds
    }

    fn abs_counts(&self, i: usize) -> i64 {
        (self.axes[i].theta * self.counts_per_rad).floor() as i64
    }

    fn counter(&self, i: usize) -> i32 {
        if let Some(f) = self.axes[i].frozen_at {
            return f;
        }
        (self.abs_counts(i) - self.axes[i].counter_base + self.axes[i].glitch) as i32
    }

    fn update_reset(&mut self, t: Nanos) {
        let starved = match self.last_pet {
            None => true,
            Some(p) => t.saturating_sub(p) >= self.wd_timeout_ns,
        };
        self.wd_reset = starved || self.estop;
        if self.wd_reset {
            // Counters held at zero while in reset.
            for i in 0..N_AXES {
                self.axes[i].counter_base = self.abs_counts(i);
                self.axes[i].glitch = 0;
            }
        }
    }

    fn step(&mut self, dt_ns: Nanos) {
        let dt = dt_ns as f64 * 1e-9;
        let m = self.cfg.motor;
        let driven = !self.disabled && !self.wd_reset;
        let decay = if dt_ns == SUBSTEP_NS {
            self.elec_decay
        } else {
            (-dt * m.resistance / m.inductance).exp()
        };
        let theta: [f64; N_AXES] = core::array::from_fn(|i| self.axes[i].theta);
        self.plant.load_torque(dt, &theta, &mut self.load);
        for i in 0..N_AXES {
            let a = &mut self.axes[i];
            let u = if driven {
                self.pwm[i] as f64 / MAX_DUTY as f64
            } else {
                0.0
            };
            if a.open {
                a.current = 0.0;
            } else {
                let i_ss = (u * m.supply_v - m.kt * a.omega) / m.resistance;
                a.current = i_ss + (a.current - i_ss) * decay;
            }
            if a.stuck {
                a.omega = 0.0;
                continue;
            }
            let tau_m = m.kt * a.current - self.load[i];
            let tau_visc = m.viscous * a.omega;
            let w0 = a.omega;
            if w0 == 0.0 && tau_m.abs() <= m.coulomb {
                continue; // static friction holds
            }
            let dir = if w0 != 0.0 {
                w0.signum()
            } else {
                tau_m.signum()
            };
            let mut w1 = w0 + dt * (tau_m - tau_visc - m.coulomb * dir) / self.inertia;
            if w0 != 0.0 && w1.signum() != w0.signum() && tau_m.abs() <= m.coulomb {
                w1 = 0.0; // friction stops the shaft within this step
            }
            a.theta += 0.5 * (w0 + w1) * dt;
            a.omega = w1;
        }
        self.t += dt_ns;
        self.update_reset(self.t);
    }

    fn advance(&mut self) {
        let now = self.clock.now_ns();
        if let Some(ms) = self.cfg.panic_after_ms
            && now as f64 >= ms * 1e6
        {
            self.cfg.panic_after_ms = None;
            panic!(
                "simulated software fault at {} ms (mock.panic_after_ms)",
                now / 1_000_000
            );
        }
        while self.t + SUBSTEP_NS <= now {
            self.step(SUBSTEP_NS);
        }
        if now > self.t {
            self.step(now - self.t);
        }
        // Pick up injections from the handle without ever waiting for it.
        let pending = match self.handle.0.try_lock() {
            Ok(mut s) => {
                s.obs = self.observation();
                core::mem::take(&mut s.pending)
            }
            Err(_) => Vec::new(),
        };
        for inj in pending {
            self.inject(inj);
        }
    }

    fn noise(&mut self) -> i32 {
        // xorshift64
        self.rng ^= self.rng << 13;
        self.rng ^= self.rng >> 7;
        self.rng ^= self.rng << 17;
        let span = self.cfg.adc_noise as u64 + 1;
        (self.rng % span) as i32 - (self.cfg.adc_noise / 2) as i32
    }

    fn switch_active(&self, i: usize) -> bool {
        if let Some(f) = self.axes[i].switch_forced {
            return f;
        }
        let p = self.cfg.switch_position[i];
        let c = self.abs_counts(i);
        if p >= 0 { c >= p } else { c <= p }
    }
}

impl<C: Clock> Board for MockBoard<C> {
    type Error = MockError;

    fn read_inputs(&mut self, out: &mut Inputs) -> Result<(), MockError> {
        self.advance();
        if self.read_error {
            return Err(MockError);
        }
        for i in 0..N_AXES {
            out.encoders[i] = self.counter(i);
        }
        // Joint-side encoders: the first four motors' output shafts at 1/479.
        for k in 0..N_AUX {
            out.aux[k] = if self.wd_reset {
                0
            } else {
                (out.encoders[k] as f64 / self.cfg.motor.gear_ratio) as i32
            };
        }
        let mut active = 0u8;
        for i in 0..N_AXES {
            if self.switch_active(i) {
                active |= 1 << i;
            }
        }
        out.limit_lines = self.wiring.encode(active);
        out.estop = self.estop;
        for ch in 0..N_ADC {
            let amps = if ch < N_AXES {
                self.axes[ch].current.abs() + self.axes[ch].extra_current
            } else {
                0.0
            };
            let v = self.cfg.adc_offset[ch] as i32 + (amps * 1000.0) as i32 + self.noise();
            out.adc[ch] = v.clamp(0, 4095) as u16;
        }
        Ok(())
    }

    fn write_pwm(&mut self, duty: &[i16; N_AXES]) -> Result<(), MockError> {
        self.advance();
        for (p, &d) in self.pwm.iter_mut().zip(duty.iter()) {
            *p = d.clamp(-(MAX_DUTY as i16), MAX_DUTY as i16);
        }
        Ok(())
    }

    fn set_disabled(&mut self, disabled: bool) -> Result<(), MockError> {
        self.advance();
        self.disabled = disabled;
        Ok(())
    }

    fn pet_watchdog(&mut self) -> Result<(), MockError> {
        self.advance();
        self.last_pet = Some(self.t);
        self.update_reset(self.t);
        Ok(())
    }

    fn set_leds(&mut self, leds: u8) -> Result<(), MockError> {
        self.leds = leds;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::MockClock;

    fn board() -> (MockClock, MockBoard<MockClock>) {
        let clock = MockClock::new(0);
        let b = MockBoard::new(clock.clone(), MockConfig::default(), LimitWiring::default());
        (clock, b)
    }

    #[test]
    fn open_loop_motor_reaches_no_load_speed() {
        let (clock, mut b) = board();
        b.pet_watchdog().expect("pet");
        b.set_disabled(false).expect("enable");
        b.write_pwm(&[2047, 0, 0, 0, 0, 0, 0, 0]).expect("pwm");
        let mut inp = Inputs::default();
        let mut last = 0;
        for _ in 0..200 {
            clock.advance(1_000_000);
            b.pet_watchdog().expect("pet");
            b.read_inputs(&mut inp).expect("read");
            last = inp.encoders[0];
        }
        b.read_inputs(&mut inp).expect("read");
        clock.advance(1_000_000);
        b.read_inputs(&mut inp).expect("read");
        let rpm = (inp.encoders[0] - last) as f64 * 1000.0 / 2000.0 * 60.0;
        // 10 900 rpm at no load, a little less with the friction of the gearbox.
        assert!((9_000.0..10_900.0).contains(&rpm), "speed {rpm} rpm");
        assert!(
            inp.adc[0] > 21 + 50,
            "running current is visible on the ADC"
        );
    }

    #[test]
    fn watchdog_resets_counters_and_cuts_pwm() {
        let (clock, mut b) = board();
        let mut inp = Inputs::default();
        assert!(b.observe().watchdog_reset, "powers up in reset");
        b.pet_watchdog().expect("pet");
        b.set_disabled(false).expect("enable");
        b.write_pwm(&[1000; 8]).expect("pwm");
        for _ in 0..50 {
            clock.advance(1_000_000);
            b.pet_watchdog().expect("pet");
        }
        b.read_inputs(&mut inp).expect("read");
        assert!(inp.encoders.iter().all(|&c| c > 1000), "{:?}", inp.encoders);
        clock.advance(14_000_000);
        assert!(b.observe().powered, "14 ms without a beat is still fine");
        clock.advance(1_000_000);
        let o = b.observe();
        assert!(o.watchdog_reset && !o.powered, "15 ms without a beat trips");
        b.read_inputs(&mut inp).expect("read");
        assert_eq!(inp.encoders, [0; 8], "all counters zeroed at once");
        // Nothing latches: beats resume and the counters count from zero again.
        b.pet_watchdog().expect("pet");
        assert!(b.observe().powered);
    }
}
