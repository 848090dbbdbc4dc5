//! Simulated-time harness: the controller and the mock plant stepped together on a
//! [`MockClock`], with no threads. Used by the tests, the step-response tool and the
//! cycle benchmark.

use crate::N_AXES;
use crate::clock::{Clock, MockClock};
use crate::config::Config;
use crate::control::{Controller, CycleTiming};
use crate::mock::{Injection, MockBoard, Observation};
use crate::shared::{Action, ActionResult, CommandSnapshot, LoopStatus};
use protocol::{FaultCode, State};

/// Controller + mock plant in simulated time.
pub struct Sim {
    /// The simulated time source.
    pub clock: MockClock,
    /// The simulated board.
    pub board: MockBoard<MockClock>,
    /// The control core.
    pub ctl: Controller,
    /// What the "network side" currently tells the loop.
    pub cmd: CommandSnapshot,
    /// Whether the simulated host keeps sending heartbeats (one per cycle).
    pub host_alive: bool,
    /// Timing handed to the next cycle.
    pub timing: CycleTiming,
    period_ns: u64,
    last: LoopStatus,
}

impl Sim {
    /// A simulation of `cfg` at t = 1 s (current offsets calibrated, one cycle run, a
    /// commander connected).
    pub fn new(cfg: &Config) -> Self {
        Self::with_plant(cfg, Box::new(crate::mock::LumpedLoad))
    }

    /// A simulation whose motors drive `plant`.
    pub fn with_plant(cfg: &Config, plant: Box<dyn crate::mock::Plant>) -> Self {
        let clock = MockClock::new(1_000_000_000);
        let mut board =
            MockBoard::with_plant(clock.clone(), cfg.mock.clone(), cfg.limit_wiring, plant);
        let mut ctl = Controller::new(cfg);
        // The mock never fails.
        let _ = ctl.calibrate_currents(&mut board);
        let cmd = CommandSnapshot {
            lease_active: true,
            ..CommandSnapshot::default()
        };
        let mut s = Sim {
            clock,
            board,
            ctl,
            cmd,
            host_alive: true,
            timing: CycleTiming::default(),
            period_ns: cfg.rt.period_us as u64 * 1000,
            last: LoopStatus::default(),
        };
        s.step();
        s
    }

    /// Simulated time, ns.
    pub fn now(&self) -> u64 {
        self.clock.now_ns()
    }

    /// One control period: time advances, then one controller cycle runs.
    pub fn step(&mut self) -> &LoopStatus {
        self.clock.advance(self.period_ns);
        if self.host_alive {
            self.cmd.alive = self.cmd.alive.wrapping_add(1);
        }
        let now = self.clock.now_ns();
        self.last = *self.ctl.step(&mut self.board, now, &self.cmd, &self.timing);
        &self.last
    }

    /// Steps until the fault latches and the plant sees zero PWM with the drives disabled
    /// (at most `max` cycles): the cycles from now to the latch (detection) and from the
    /// latch to that safe state; `None` when either does not happen in time.
    pub fn time_to_safe(&mut self, max: usize) -> Option<(usize, usize)> {
        let mut detect = None;
        for k in 1..=max {
            let st = *self.step();
            let o = self.observe();
            if detect.is_none() && st.status.state == State::Fault {
                detect = Some(k);
            }
            if let Some(d) = detect
                && o.pwm == [0; N_AXES]
                && !o.powered
            {
                return Some((d, k - d));
            }
        }
        None
    }

    /// Runs `n` cycles.
    pub fn run(&mut self, n: usize) -> &LoopStatus {
        for _ in 0..n {
            self.step();
        }
        &self.last
    }

    /// Runs until `pred` holds (checked after each cycle) for at most `max` cycles;
    /// returns the number of cycles it took.
    pub fn run_until(
        &mut self,
        max: usize,
        mut pred: impl FnMut(&LoopStatus, &Observation) -> bool,
    ) -> Option<usize> {
        for k in 1..=max {
            self.step();
            let o = self.board.observe();
            if pred(&self.last, &o) {
                return Some(k);
            }
        }
        None
    }

    /// The last status.
    pub fn last(&self) -> &LoopStatus {
        &self.last
    }

    /// What the plant looks like now.
    pub fn observe(&mut self) -> Observation {
        self.board.observe()
    }

    /// Posts an action and runs the cycle that processes it.
    pub fn action(&mut self, a: Action) -> ActionResult {
        self.cmd.action_seq = self.cmd.action_seq.wrapping_add(1);
        self.cmd.action = a;
        self.step().action_result
    }

    /// Posts new targets (counts) for the masked axes.
    pub fn targets(&mut self, targets: [i64; N_AXES], mask: u8) {
        self.cmd.targets = targets;
        self.cmd.target_mask = mask;
        self.cmd.host_setpoint_seq = self.cmd.host_setpoint_seq.wrapping_add(1);
        self.cmd.setpoint_seq = self.cmd.setpoint_seq.wrapping_add(1);
    }

    /// Injects a fault into the plant.
    pub fn inject(&mut self, inj: Injection) {
        self.board.inject(inj);
    }

    /// State and fault code of the last cycle.
    pub fn state(&self) -> (State, FaultCode) {
        (self.last.status.state, self.last.status.fault)
    }
}

/// Step-response figures of one axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResponse {
    /// Step size, counts.
    pub step: f64,
    /// 10 % -> 90 % rise time, s.
    pub rise_time_s: f64,
    /// Overshoot, fraction of the step.
    pub overshoot: f64,
    /// Time to stay within 2 % of the step, s.
    pub settling_time_s: f64,
    /// |final error| after `duration`, counts.
    pub steady_state_error: f64,
}

/// Measures the response of `axis` to a step of `step` counts with the setpoint rate
/// limiter out of the way (very high limits), over `duration_ms`.
pub fn step_response(cfg: &Config, axis: usize, step: f64, duration_ms: usize) -> StepResponse {
    let mut cfg = cfg.clone();
    cfg.axes[axis].velocity_limit = 1.0e12;
    cfg.axes[axis].acceleration_limit = 1.0e15;
    cfg.axes[axis].following_error_limit = 10.0 * step.abs() + 1000.0;
    let mut sim = Sim::new(&cfg);
    sim.action(Action::Arm);
    sim.run(50);
    let p0 = sim.last().status.position[axis] as f64;
    let mut t = [0i64; N_AXES];
    t.copy_from_slice(&sim.last().status.position);
    t[axis] = (p0 + step).round() as i64;
    sim.targets(t, 0xFF);
    let mut ys = Vec::with_capacity(duration_ms);
    for _ in 0..duration_ms {
        let s = sim.step();
        ys.push((s.status.position[axis] as f64 - p0) / step);
    }
    let dt = cfg.rt.period_us as f64 * 1e-6;
    let t10 = ys.iter().position(|&y| y >= 0.1).unwrap_or(ys.len());
    let t90 = ys.iter().position(|&y| y >= 0.9).unwrap_or(ys.len());
    let peak = ys.iter().cloned().fold(f64::MIN, f64::max);
    let settle = ys
        .iter()
        .rposition(|&y| (y - 1.0).abs() > 0.02)
        .map(|k| k + 1)
        .unwrap_or(0);
    let last = *ys.last().unwrap_or(&0.0);
    StepResponse {
        step,
        rise_time_s: (t90 as f64 - t10 as f64) * dt,
        overshoot: (peak - 1.0).max(0.0),
        settling_time_s: settle as f64 * dt,
        steady_state_error: ((1.0 - last) * step).abs(),
    }
}

/// A fault injected into a running simulation: its name, the fault it must latch, and how
/// to inject it.
pub type FaultInjection = (&'static str, FaultCode, fn(&mut Sim));

/// The injections that work the same whatever the plant (the board's inputs, the
/// supervisor's timing, the host's link): the rows shared by the fault-injection tables of
/// the mock plant and the twin plant (docs/CONTROLLER.md).
pub fn board_fault_injections() -> [FaultInjection; 8] {
    [
        ("FPGA register read error", FaultCode::BoardIo, |s| {
            s.inject(Injection::ReadError(true))
        }),
        (
            "encoder jump (50 000 counts on axis 4)",
            FaultCode::EncoderJump,
            |s| {
                s.inject(Injection::EncoderJump {
                    axis: 4,
                    counts: 50_000,
                })
            },
        ),
        (
            "over-current (4 A on axis 3)",
            FaultCode::OverCurrent,
            |s| s.inject(Injection::ExtraCurrent { axis: 3, amps: 4.0 }),
        ),
        (
            "limit switch (axis 5, outside homing)",
            FaultCode::LimitSwitch,
            |s| {
                s.inject(Injection::Switch {
                    axis: 5,
                    forced: Some(true),
                })
            },
        ),
        ("e-stop", FaultCode::EStop, |s| {
            s.inject(Injection::EStop(true))
        }),
        (
            "loop overrun (every cycle 1.2 ms late)",
            FaultCode::LoopOverrun,
            |s| {
                s.timing.overrun = true;
                s.timing.lateness_ns = 1_200_000;
            },
        ),
        (
            "host killed (heartbeats stop)",
            FaultCode::CommTimeout,
            |s| s.host_alive = false,
        ),
        (
            "host link closed (lease lost)",
            FaultCode::CommTimeout,
            |s| s.cmd.lease_active = false,
        ),
    ]
}
