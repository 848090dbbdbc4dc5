//! The control core: one call of [`Controller::step`] is one cycle
//! (read -> extend encoders -> commands -> supervise -> shape + PID -> write -> pet the
//! watchdog). It owns no thread and reads no clock: the caller passes the cycle time, so
//! tests drive thousands of cycles in simulated time and the bench measures one cycle.
//!
//! State machine (faults latch; only `ResetFault` leaves Fault, and only to Disabled):
//!
//! ```text
//!            Arm                 first setpoint
//! Disabled ------> Enabled ------------------------> Active
//!    ^   ^          |   ^  Home          done          |
//!    |   |          |   +-------- Homing <------ Home -+
//!    |   +-Disarm---+------------------+---------------+
//!    |                   any fault (PWM zero in the same cycle)
//!    +--- ResetFault --- Fault <----------------------------
//! ```

use crate::clock::Nanos;
use crate::config::{AxisConfig, Config, ControlConfig, CounterResetPolicy, check_axis_param};
use crate::encoder::{EncoderEvent, EncoderTracker};
use crate::hal::LimitWiring;
use crate::hal::{Board, FPGA_WATCHDOG_NS, Inputs, N_ADC};
use crate::joints::JointBox;
use crate::pid::{Pid, RateLimiter};
use crate::shared::{Action, ActionResult, CommandSnapshot, LoopStatus};
use crate::{N_AXES, ParamError, SetParamError};
use kinematics::{N_JOINTS, RobotModel};
use protocol::{FaultCode, LoopTiming, NackCode, ParamId, ParamRef, State};

/// Timing of the cycle, measured by the loop that calls [`Controller::step`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CycleTiming {
    /// How late this cycle woke up after its deadline, ns.
    pub lateness_ns: u64,
    /// This cycle counts as an overrun (woke up more than a period late).
    pub overrun: bool,
    /// The loop's statistics so far (reported in the status).
    pub stats: LoopTiming,
}

/// A latched fault.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FaultInfo {
    /// Reason code.
    pub code: FaultCode,
    /// Axis, 0xFF when not axis-specific.
    pub axis: u8,
    /// The offending value (counts, A, ms... per code).
    pub value: f64,
}

const NO_AXIS: u8 = 0xFF;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    /// Fast towards the switch until it is active.
    Seek,
    /// Away from it until it releases.
    Release,
    /// Slowly towards it again: its activation edge is home.
    Approach,
    Done,
}

#[derive(Clone, Copy, Debug)]
struct Homing {
    mask: u8,
    phase: [Phase; N_AXES],
    started: Nanos,
    /// How far beyond its limit each joint was when homing started (rad or m; 0 when
    /// inside): homing may never take a joint further out than that.
    beyond_at_start: [f64; N_JOINTS],
}

/// Allowance beyond a joint limit while homing (rad or m): a homing search in progress is
/// stopped at its limit, with room for the axis's stopping distance at homing speed.
const HOMING_JOINT_TOLERANCE: f64 = 0.02;

/// Distance used as "infinitely far" to make the rate limiter move at constant speed.
const FAR: f64 = 1.0e12;

/// The per-cycle controller for the 8 axes.
pub struct Controller {
    axes: [AxisConfig; N_AXES],
    ctl: ControlConfig,
    /// The configuration file's values: ceilings of SetParam.
    file_axes: [AxisConfig; N_AXES],
    file_ctl: ControlConfig,
    wiring: LimitWiring,
    dt: f64,
    overrun_limit: u32,
    stall_ns: Nanos,
    state: State,
    fault: FaultInfo,
    enc: EncoderTracker,
    jump_limit: [i64; N_AXES],
    pid: [Pid; N_AXES],
    shaper: [RateLimiter; N_AXES],
    targets: [f64; N_AXES],
    duty: [i16; N_AXES],
    homed: u8,
    homing: Option<Homing>,
    /// Axes just homed that are travelling from their switch back into the soft range
    /// (soft-limit and switch checks suspended until they are inside).
    returning: u8,
    current_offset: [f64; N_ADC],
    current: [f64; N_AXES],
    oc_count: [u32; N_AXES],
    last_alive: u32,
    last_alive_ns: Nanos,
    stale_since: Option<Nanos>,
    last_action_seq: u32,
    last_setpoint_seq: u32,
    host_setpoint_seq: u32,
    overrun_streak: u32,
    encoder_resets: u32,
    last_now: Nanos,
    inputs: Inputs,
    limit_active: u8,
    joints: JointBox,
    out: LoopStatus,
}

impl Controller {
    /// A controller in the Disabled state. `cfg` must be validated.
    pub fn new(cfg: &Config) -> Self {
        Controller {
            axes: cfg.axes,
            ctl: cfg.control.clone(),
            file_axes: cfg.axes,
            file_ctl: cfg.control.clone(),
            wiring: cfg.limit_wiring,
            dt: cfg.rt.period_us as f64 * 1e-6,
            overrun_limit: cfg.rt.overrun_streak_limit,
            stall_ns: (cfg.control.stall_fault_ms * 1e6) as Nanos,
            state: State::Disabled,
            fault: FaultInfo {
                code: FaultCode::None,
                axis: NO_AXIS,
                value: 0.0,
            },
            enc: EncoderTracker::default(),
            jump_limit: cfg.axes.map(|a| a.encoder_jump_limit as i64),
            pid: [Pid::default(); N_AXES],
            shaper: [RateLimiter::default(); N_AXES],
            targets: [0.0; N_AXES],
            duty: [0; N_AXES],
            homed: 0,
            homing: None,
            returning: 0,
            current_offset: [0.0; N_ADC],
            current: [0.0; N_AXES],
            oc_count: [0; N_AXES],
            last_alive: 0,
            last_alive_ns: 0,
            stale_since: None,
            last_action_seq: 0,
            last_setpoint_seq: 0,
            host_setpoint_seq: 0,
            overrun_streak: 0,
            encoder_resets: 0,
            last_now: 0,
            inputs: Inputs::default(),
            limit_active: 0,
            // The board's kinematic model, as its server's setpoint checks use.
            joints: JointBox::new(&RobotModel::paper(), |_| HOMING_JOINT_TOLERANCE),
            out: LoopStatus {
                running: true,
                ..LoopStatus::default()
            },
        }
    }

    /// Measures the current-sense offsets with the drives disabled (mean of the
    /// configured number of samples).
    pub fn calibrate_currents<B: Board>(&mut self, board: &mut B) -> Result<(), B::Error> {
        board.set_disabled(true)?;
        board.write_pwm(&[0; N_AXES])?;
        let n = self.ctl.current_calibration_samples.max(1);
        let mut sum = [0.0f64; N_ADC];
        let mut inp = Inputs::default();
        for _ in 0..n {
            board.read_inputs(&mut inp)?;
            for (s, &v) in sum.iter_mut().zip(inp.adc.iter()) {
                *s += v as f64;
            }
        }
        self.current_offset = sum.map(|s| s / n as f64);
        Ok(())
    }

    /// Current state.
    pub fn state(&self) -> State {
        self.state
    }

    /// The latched fault (code None unless in Fault).
    pub fn fault(&self) -> FaultInfo {
        self.fault
    }

    /// Measured positions, counts.
    pub fn positions(&self) -> &[i64; N_AXES] {
        self.enc.position()
    }

    /// The last published status.
    pub fn status(&self) -> &LoopStatus {
        &self.out
    }

    /// Current configuration of an axis.
    pub fn axis_config(&self, i: usize) -> &AxisConfig {
        &self.axes[i]
    }

    fn powered(&self) -> bool {
        matches!(self.state, State::Enabled | State::Active | State::Homing)
    }

    fn latch(&mut self, code: FaultCode, axis: u8, value: f64) {
        if self.state == State::Fault {
            return;
        }
        self.state = State::Fault;
        self.fault = FaultInfo { code, axis, value };
        self.homing = None;
        self.returning = 0;
        self.reseed();
    }

    /// Setpoints, targets and controller state from the measured positions: nothing
    /// jumps when the drives come back.
    fn reseed(&mut self) {
        for i in 0..N_AXES {
            let p = self.enc.position()[i] as f64;
            self.shaper[i].reset(p);
            self.targets[i] = p;
            self.pid[i].reset();
        }
    }

    /// One control cycle at time `now`. Never blocks; returns the status to publish.
    pub fn step<B: Board>(
        &mut self,
        board: &mut B,
        now: Nanos,
        cmd: &CommandSnapshot,
        timing: &CycleTiming,
    ) -> &LoopStatus {
        let mask = self.ctl.enabled_mask;
        let mut io_ok = board.read_inputs(&mut self.inputs).is_ok();

        // Encoders. A late cycle legitimately sees a proportionally larger change.
        let first = self.last_now == 0;
        let elapsed = now.saturating_sub(self.last_now) as f64;
        let scale = if first {
            1.0
        } else {
            (elapsed / (self.dt * 1e9)).max(1.0)
        };
        self.last_now = now;
        let limits = if scale > 1.0 {
            self.jump_limit.map(|l| (l as f64 * scale) as i64)
        } else {
            self.jump_limit
        };
        // The FPGA zeroes the counters while the e-stop is active and after a watchdog
        // period without a heartbeat.
        let expect_reset = self.inputs.estop || (!first && elapsed >= FPGA_WATCHDOG_NS as f64);
        let event = self.enc.update(
            &self.inputs.encoders,
            &limits,
            &self.jump_limit,
            mask,
            expect_reset,
        );
        if event == EncoderEvent::CounterReset {
            self.encoder_resets += 1;
            if self.ctl.on_counter_reset == CounterResetPolicy::Unhome {
                self.homed = 0;
            }
        }
        if let EncoderEvent::Jump { axis, .. } = event {
            self.homed &= !(1 << axis);
        }

        // Currents (A), low-pass 0.3 new + 0.7 old.
        for i in 0..N_AXES {
            let ch = self.axes[i].adc_channel as usize % N_ADC;
            let amps =
                (self.inputs.adc[ch] as f64 - self.current_offset[ch]) * self.ctl.amps_per_count;
            self.current[i] = 0.3 * amps + 0.7 * self.current[i];
            if self.current[i].abs() > self.axes[i].current_limit {
                self.oc_count[i] = self.oc_count[i].saturating_add(1);
            } else {
                self.oc_count[i] = 0;
            }
        }
        self.limit_active = self.wiring.decode(self.inputs.limit_lines);

        // Commands.
        if cmd.alive != self.last_alive {
            self.last_alive = cmd.alive;
            self.last_alive_ns = now;
        }
        if cmd.action_seq != self.last_action_seq {
            self.last_action_seq = cmd.action_seq;
            self.out.action_result = self.do_action(cmd.action, now);
            self.out.action_ack = cmd.action_seq;
        }
        if cmd.setpoint_seq != self.last_setpoint_seq {
            self.last_setpoint_seq = cmd.setpoint_seq;
            self.apply_setpoints(cmd);
        }

        // Supervision: the first failing check latches; PWM goes to zero below, in this
        // same cycle.
        if timing.overrun {
            self.overrun_streak += 1;
        } else {
            self.overrun_streak = 0;
        }
        if let Some((code, axis, value)) = self.supervise(event, now, cmd, timing) {
            self.latch(code, axis, value);
        }

        // Homing may itself latch a timeout, so it runs before the outputs are decided.
        if self.state == State::Homing {
            self.homing_step(now);
        }

        // Control.
        let powered = self.powered();
        if powered {
            let dt = self.dt;
            for i in 0..N_AXES {
                if mask & (1 << i) == 0 {
                    self.duty[i] = 0;
                    continue;
                }
                let a = &self.axes[i];
                let homing_axis = self
                    .homing
                    .map(|h| h.mask & (1 << i) != 0 && h.phase[i] != Phase::Done);
                let (v, acc) = match (homing_axis, self.homing.map(|h| h.phase[i])) {
                    (Some(true), Some(Phase::Seek)) => (a.homing_speed, a.acceleration_limit),
                    (Some(true), Some(Phase::Release)) => {
                        (a.homing_release_speed, a.acceleration_limit)
                    }
                    (Some(true), Some(Phase::Approach)) => {
                        (a.homing_slow_speed, a.acceleration_limit)
                    }
                    _ => (a.velocity_limit, a.acceleration_limit),
                };
                self.shaper[i].step(self.targets[i], v, acc, dt);
                let err = self.shaper[i].position - self.enc.position()[i] as f64;
                let u = self.pid[i].update(a, err, self.shaper[i].velocity, dt);
                self.duty[i] = u.round() as i16;
            }
        } else {
            self.duty = [0; N_AXES];
        }

        // Write, then pet the watchdog: only a completed cycle keeps the FPGA alive.
        if powered {
            io_ok &= board.write_pwm(&self.duty).is_ok();
            io_ok &= board.set_disabled(false).is_ok();
        } else {
            io_ok &= board.write_pwm(&[0; N_AXES]).is_ok();
            io_ok &= board.set_disabled(true).is_ok();
        }
        io_ok &= board.pet_watchdog().is_ok();
        let _ = board.set_leds(1 << (self.state.as_u8() & 7));
        if !io_ok && self.state != State::Fault {
            self.latch(FaultCode::BoardIo, NO_AXIS, 0.0);
            let _ = board.write_pwm(&[0; N_AXES]);
            let _ = board.set_disabled(true);
            self.duty = [0; N_AXES];
        }

        self.publish(now, cmd, timing);
        &self.out
    }

    fn supervise(
        &mut self,
        event: EncoderEvent,
        now: Nanos,
        cmd: &CommandSnapshot,
        timing: &CycleTiming,
    ) -> Option<(FaultCode, u8, f64)> {
        if self.state == State::Fault {
            return None;
        }
        let mask = self.ctl.enabled_mask;
        if self.inputs.estop {
            return Some((FaultCode::EStop, NO_AXIS, 1.0));
        }
        match event {
            EncoderEvent::CounterReset => {
                return Some((FaultCode::Watchdog, NO_AXIS, self.encoder_resets as f64));
            }
            EncoderEvent::Jump { axis, delta } => {
                return Some((FaultCode::EncoderJump, axis as u8, delta as f64));
            }
            EncoderEvent::None => {}
        }
        if timing.lateness_ns >= self.stall_ns {
            return Some((
                FaultCode::Watchdog,
                NO_AXIS,
                timing.lateness_ns as f64 * 1e-6,
            ));
        }
        if self.overrun_limit > 0 && self.overrun_streak >= self.overrun_limit {
            return Some((FaultCode::LoopOverrun, NO_AXIS, self.overrun_streak as f64));
        }
        for i in 0..N_AXES {
            if mask & (1 << i) != 0 && self.oc_count[i] >= self.axes[i].overcurrent_cycles {
                return Some((FaultCode::OverCurrent, i as u8, self.current[i]));
            }
        }
        if !self.powered() {
            return None;
        }
        for i in 0..N_AXES {
            if mask & (1 << i) == 0 {
                continue;
            }
            let a = &self.axes[i];
            let p = self.enc.position()[i] as f64;
            let fe = self.shaper[i].position - p;
            if fe.abs() > a.following_error_limit {
                return Some((FaultCode::FollowingError, i as u8, fe));
            }
            let homing = self.homing.is_some_and(|h| h.mask & (1 << i) != 0);
            if self.returning & (1 << i) != 0 && p >= a.soft_min && p <= a.soft_max {
                self.returning &= !(1 << i);
            }
            if !homing && self.returning & (1 << i) == 0 {
                if p < a.soft_min - a.soft_limit_margin || p > a.soft_max + a.soft_limit_margin {
                    return Some((FaultCode::SoftLimit, i as u8, p));
                }
                if self.limit_active & (1 << i) != 0 {
                    return Some((FaultCode::LimitSwitch, i as u8, p));
                }
            }
        }
        // Communication watchdog: hold, then disable after the grace period.
        let timeout = (self.ctl.comm_timeout_ms * 1e6) as Nanos;
        let grace = (self.ctl.comm_grace_ms * 1e6) as Nanos;
        let stale = !cmd.lease_active || now.saturating_sub(self.last_alive_ns) > timeout;
        if stale {
            let since = match self.stale_since {
                Some(s) => s,
                None => {
                    self.stale_since = Some(now);
                    if self.state != State::Homing {
                        for i in 0..N_AXES {
                            let a = self.axes[i].acceleration_limit;
                            self.targets[i] = self.shaper[i]
                                .stopping_point(a)
                                .clamp(self.axes[i].soft_min, self.axes[i].soft_max);
                        }
                    }
                    now
                }
            };
            if now.saturating_sub(since) >= grace {
                let silent_ms = now.saturating_sub(self.last_alive_ns) as f64 * 1e-6;
                return Some((FaultCode::CommTimeout, NO_AXIS, silent_ms));
            }
        } else {
            self.stale_since = None;
        }
        None
    }

    fn apply_setpoints(&mut self, cmd: &CommandSnapshot) {
        if !matches!(self.state, State::Enabled | State::Active)
            || self.stale_since.is_some() && !cmd.lease_active
        {
            return;
        }
        // Defence in depth: the server already refused these, the loop refuses them too.
        for i in 0..N_AXES {
            if cmd.target_mask & (1 << i) == 0 {
                continue;
            }
            let a = &self.axes[i];
            let t = cmd.targets[i] as f64;
            if t < a.soft_min
                || t > a.soft_max
                || (self.ctl.require_homing && self.homed & (1 << i) == 0)
            {
                return;
            }
        }
        for i in 0..N_AXES {
            if cmd.target_mask & (1 << i) != 0 && self.ctl.enabled_mask & (1 << i) != 0 {
                self.targets[i] = cmd.targets[i] as f64;
            }
        }
        self.host_setpoint_seq = cmd.host_setpoint_seq;
        self.state = State::Active;
    }

    fn do_action(&mut self, action: Action, now: Nanos) -> ActionResult {
        use ActionResult::{Ok, Refused};
        match action {
            Action::None => Ok,
            Action::Arm => match self.state {
                State::Disabled if self.inputs.estop => Refused(NackCode::FaultActive),
                State::Disabled => {
                    self.reseed();
                    self.oc_count = [0; N_AXES];
                    self.last_alive_ns = now;
                    self.stale_since = None;
                    self.state = State::Enabled;
                    Ok
                }
                State::Enabled | State::Active | State::Homing => Ok,
                State::Fault => Refused(NackCode::InvalidState),
            },
            Action::Disarm => match self.state {
                State::Fault => Refused(NackCode::InvalidState),
                _ => {
                    self.state = State::Disabled;
                    self.homing = None;
                    self.reseed();
                    Ok
                }
            },
            Action::ResetFault => match self.state {
                State::Fault if self.inputs.estop => Refused(NackCode::FaultActive),
                State::Fault => {
                    self.state = State::Disabled;
                    self.fault = FaultInfo {
                        code: FaultCode::None,
                        axis: NO_AXIS,
                        value: 0.0,
                    };
                    self.overrun_streak = 0;
                    self.oc_count = [0; N_AXES];
                    self.reseed();
                    Ok
                }
                _ => Ok,
            },
            Action::Home(m) => {
                let m = m & self.ctl.enabled_mask;
                if !matches!(self.state, State::Enabled | State::Active) {
                    return Refused(NackCode::InvalidState);
                }
                if m == 0 {
                    return Refused(NackCode::InvalidValue);
                }
                let mut phase = [Phase::Done; N_AXES];
                for (i, p) in phase.iter_mut().enumerate() {
                    if m & (1 << i) != 0 {
                        *p = Phase::Seek;
                        self.homed &= !(1 << i);
                    }
                }
                self.homing = Some(Homing {
                    mask: m,
                    phase,
                    started: now,
                    beyond_at_start: self.joints.beyond(self.enc.position()),
                });
                self.state = State::Homing;
                Ok
            }
            Action::GetParam(p) => match self.param(p) {
                Some(v) => {
                    self.out.param_value = v;
                    Ok
                }
                None => Refused(NackCode::InvalidValue),
            },
            Action::SetParam(p, v) => {
                let old = self.param(p).unwrap_or(f64::NAN);
                match self.set_param(p, v) {
                    core::result::Result::Ok(()) => {
                        self.out.param_old = old;
                        self.out.param_value = self.param(p).unwrap_or(v);
                        Ok
                    }
                    Err(e) => Refused(e.nack_code()),
                }
            }
        }
    }

    fn homing_step(&mut self, now: Nanos) {
        let Some(mut h) = self.homing else { return };
        // A motor's search may drive a coupled joint out of its range (the switch of one
        // motor is not a joint limit): stop with a fault of its own, PWM zero this cycle.
        let beyond = self.joints.beyond(self.enc.position());
        if let Some(j) = (0..N_JOINTS).find(|&j| beyond[j] > h.beyond_at_start[j]) {
            self.latch(FaultCode::JointLimit, j as u8, beyond[j]);
            return;
        }
        for i in 0..N_AXES {
            if h.mask & (1 << i) == 0 {
                continue;
            }
            let a = self.axes[i];
            let dir = a.homing_direction as f64;
            let active = self.limit_active & (1 << i) != 0;
            match h.phase[i] {
                Phase::Seek => {
                    if active {
                        h.phase[i] = Phase::Release;
                        self.targets[i] = self.shaper[i].position - dir * FAR;
                    } else {
                        self.targets[i] = self.shaper[i].position + dir * FAR;
                    }
                }
                Phase::Release => {
                    if !active && self.shaper[i].velocity * dir < 0.0 {
                        h.phase[i] = Phase::Approach;
                        self.targets[i] = self.shaper[i].position + dir * FAR;
                    } else {
                        self.targets[i] = self.shaper[i].position - dir * FAR;
                    }
                }
                Phase::Approach => {
                    // The switch activates while creeping towards it: that edge is home.
                    if active && self.shaper[i].velocity * dir > 0.0 {
                        let p = self.enc.position()[i];
                        let delta = a.home_position.round() as i64 - p;
                        self.enc.shift(i, delta);
                        self.shaper[i].position += delta as f64;
                        // Then travel back into the soft range.
                        self.targets[i] = self.shaper[i]
                            .stopping_point(a.acceleration_limit)
                            .clamp(a.soft_min, a.soft_max);
                        self.homed |= 1 << i;
                        self.returning |= 1 << i;
                        h.phase[i] = Phase::Done;
                    } else {
                        self.targets[i] = self.shaper[i].position + dir * FAR;
                    }
                }
                Phase::Done => {}
            }
        }
        if h.phase.iter().all(|&p| p == Phase::Done) {
            self.homing = None;
            self.state = State::Enabled;
            return;
        }
        self.homing = Some(h);
        let timeout = (self.ctl.homing_timeout_s * 1e9) as Nanos;
        if now.saturating_sub(h.started) > timeout {
            let axis = (0..N_AXES)
                .find(|&i| h.phase[i] != Phase::Done)
                .unwrap_or(0);
            self.latch(
                FaultCode::HomingTimeout,
                axis as u8,
                self.enc.position()[axis] as f64,
            );
        }
    }

    /// Reads a parameter.
    pub fn param(&self, p: ParamRef) -> Option<f64> {
        let a = self.axes.get(p.axis as usize)?;
        Some(match p.id {
            ParamId::Kp => a.kp,
            ParamId::Ki => a.ki,
            ParamId::Kd => a.kd,
            ParamId::DerivativeFilter => a.derivative_filter_s,
            ParamId::Kff => a.kff,
            ParamId::IntegratorLimit => a.integrator_limit,
            ParamId::MaxDuty => a.max_duty,
            ParamId::VelocityLimit => a.velocity_limit,
            ParamId::AccelerationLimit => a.acceleration_limit,
            ParamId::SoftMin => a.soft_min,
            ParamId::SoftMax => a.soft_max,
            ParamId::FollowingErrorLimit => a.following_error_limit,
            ParamId::CurrentLimit => a.current_limit,
            ParamId::CommTimeout => self.ctl.comm_timeout_ms * 1e-3,
            ParamId::CommGrace => self.ctl.comm_grace_ms * 1e-3,
        })
    }

    /// Writes a parameter after checking its range and its ceiling.
    ///
    /// The ceilings come from the configuration file the controller was built from, and
    /// the network cannot change them: safety limits (soft limits, velocity,
    /// acceleration, following error, current, PWM, communication timeouts) can only be
    /// narrowed relative to the file, and only while the drives are disabled
    /// (Disabled or Fault); gains may be set between 0 and `gain_ceiling_factor` times
    /// their file value in any state.
    pub fn set_param(&mut self, p: ParamRef, v: f64) -> Result<(), SetParamError> {
        check_axis_param(p.id, v)?;
        let err = ParamError { id: p.id, value: v };
        let i = p.axis as usize;
        let file = self.file_axes.get(i).ok_or(err)?;
        let fc = &self.file_ctl;
        let g = self.ctl.gain_ceiling_factor;
        // (ceiling, whether larger is wider) per parameter.
        let (ceiling, safety, upper) = match p.id {
            ParamId::Kp => (file.kp * g, false, true),
            ParamId::Ki => (file.ki * g, false, true),
            ParamId::Kd => (file.kd * g, false, true),
            ParamId::Kff => (file.kff * g, false, true),
            ParamId::IntegratorLimit => (file.integrator_limit * g, false, true),
            ParamId::DerivativeFilter => (1.0, false, true),
            ParamId::MaxDuty => (file.max_duty, true, true),
            ParamId::VelocityLimit => (file.velocity_limit, true, true),
            ParamId::AccelerationLimit => (file.acceleration_limit, true, true),
            ParamId::FollowingErrorLimit => (file.following_error_limit, true, true),
            ParamId::CurrentLimit => (file.current_limit, true, true),
            ParamId::SoftMax => (file.soft_max, true, true),
            ParamId::SoftMin => (file.soft_min, true, false),
            ParamId::CommTimeout => (fc.comm_timeout_ms * 1e-3, true, true),
            ParamId::CommGrace => (fc.comm_grace_ms * 1e-3, true, true),
        };
        if (upper && v > ceiling) || (!upper && v < ceiling) {
            return Err(SetParamError::BeyondCeiling {
                id: p.id,
                value: v,
                ceiling,
            });
        }
        if safety && !matches!(self.state, State::Disabled | State::Fault) {
            return Err(SetParamError::Armed(p.id));
        }
        let a = &mut self.axes[i];
        match p.id {
            ParamId::Kp => a.kp = v,
            ParamId::Ki => a.ki = v,
            ParamId::Kd => a.kd = v,
            ParamId::DerivativeFilter => a.derivative_filter_s = v,
            ParamId::Kff => a.kff = v,
            ParamId::IntegratorLimit => a.integrator_limit = v,
            ParamId::MaxDuty => a.max_duty = v,
            ParamId::VelocityLimit => a.velocity_limit = v,
            ParamId::AccelerationLimit => a.acceleration_limit = v,
            ParamId::SoftMin if v < a.soft_max => a.soft_min = v,
            ParamId::SoftMax if v > a.soft_min => a.soft_max = v,
            ParamId::SoftMin | ParamId::SoftMax => return Err(err.into()),
            ParamId::FollowingErrorLimit => a.following_error_limit = v,
            ParamId::CurrentLimit => a.current_limit = v,
            ParamId::CommTimeout => self.ctl.comm_timeout_ms = v * 1e3,
            ParamId::CommGrace => self.ctl.comm_grace_ms = v * 1e3,
        }
        Ok(())
    }

    /// Latches the Shutdown fault (the daemon is stopping): PWM zero from now on.
    pub fn shut_down(&mut self) {
        self.latch(FaultCode::Shutdown, NO_AXIS, 0.0);
        self.duty = [0; N_AXES];
        let s = &mut self.out.status;
        s.state = self.state;
        s.fault = self.fault.code;
        s.fault_axis = self.fault.axis;
        s.outputs_enabled = false;
        s.pwm = self.duty;
    }

    fn publish(&mut self, now: Nanos, cmd: &CommandSnapshot, timing: &CycleTiming) {
        let s = &mut self.out.status;
        s.board_time_ns = now;
        s.state = self.state;
        s.fault = self.fault.code;
        s.fault_axis = self.fault.axis;
        s.fault_value = if self.fault.value.is_finite() {
            self.fault.value
        } else {
            0.0
        };
        s.enabled_mask = self.ctl.enabled_mask;
        s.homed_mask = self.homed;
        s.limit_switches = self.limit_active;
        s.estop = self.inputs.estop;
        s.outputs_enabled = matches!(self.state, State::Enabled | State::Active | State::Homing);
        s.lease_held = cmd.lease_active;
        s.last_setpoint_seq = self.host_setpoint_seq;
        s.encoder_resets = self.encoder_resets;
        s.position = *self.enc.position();
        for i in 0..N_AXES {
            s.setpoint[i] = self.shaper[i].position.round() as i64;
            s.target[i] = self.targets[i]
                .clamp(
                    -protocol::MAX_SETPOINT_COUNTS,
                    protocol::MAX_SETPOINT_COUNTS,
                )
                .round() as i64;
            s.current[i] = if self.current[i].is_finite() {
                self.current[i] as f32
            } else {
                0.0
            };
            self.out.soft_min[i] = self.axes[i].soft_min;
            self.out.velocity_limit[i] = self.axes[i].velocity_limit;
            self.out.soft_max[i] = self.axes[i].soft_max;
        }
        s.pwm = self.duty;
        s.aux = self.inputs.aux;
        s.timing = timing.stats;
        self.out.holding = self.stale_since.is_some();
    }
}
