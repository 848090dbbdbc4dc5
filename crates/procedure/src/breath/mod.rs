//! The breathing patient in the procedure (docs/PROCEDURE.md, "The breathing patient"):
//! the patient's breath over the procedure's modelled time, the surrogate the host reads,
//! the gate, the target's correspondence model, and the lateral force of the moving lung
//! on the needle.
//!
//! Two sides, as in the rest of the loop. The truth (the trace, the displacement field,
//! the internal motion lagging the surrogate) is the simulator's; the host sees only the
//! surrogate through the online estimator and its gate, and its correspondence model
//! fitted from two scans. The force is the simulator's truth, reported.
//!
//! Frames: the needle and the target are kept in the tissue's frame, the planning scan's
//! (end-expiration, trace value 0). The world position of a lung point `p` at breath
//! value `s` is `p + field(p, s)`; of a chest-wall point `p + skin(s)`.

use breathing::estimator::Estimate;
use breathing::gate::GateState;
use breathing::trace::LujanOptions;
use breathing::{
    EstimatorOptions, Gate, GateOptions, LujanTrace, MotionField, RecordedTrace, Trace,
};
use kinematics::rng::SplitMix64;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// A held insert command shorter than this is not reported (s).
const MIN_HOLD_S: f64 = 0.1;

/// The span over which the breath's steadiness is judged (s).
const STEADY_S: f64 = 0.2;

/// The breathing patient's settings (`ctbot procedure --breathing`).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BreathingOptions {
    /// The Lujan trace's parameters (seeded per run).
    pub trace: LujanOptions,
    /// A recorded trace (`t_s,value` CSV) replayed instead of the model.
    pub recorded: Option<PathBuf>,
    /// The chest's displacement field.
    pub field: MotionField,
    /// The host's online estimator.
    pub estimator: EstimatorOptions,
    /// The gate.
    pub gate: GateOptions,
    /// Gating and tracking: the needle advances and check scans are taken only in the
    /// window, the needle driver follows the target's predicted motion, and check scans
    /// are referred back to end-expiration. Off (`--no-gating`): the loop of a still
    /// patient on a breathing one.
    pub gating: bool,
    /// The surrogate's noise, standard deviation in trace units. Default 0.02.
    pub surrogate_noise: f64,
    /// The internal motion lags the surrogate by this (s): the hysteresis between the
    /// belt and the lung. Default 0.15.
    pub lag_s: f64,
    /// The surrogate's sample rate (Hz). Default 100.
    pub sample_hz: f64,
    /// The X-ray time of a check scan (s): the motion within it blurs the nodule.
    /// Default 0.5.
    pub acquisition_s: f64,
    /// The lung's lateral reaction on the needle per mm of embedded length and mm of
    /// relative displacement (N/mm^2). Default 0.01.
    pub lung_stiffness_n_per_mm2: f64,
    /// The compliant hold: the needle driver yields above this lateral force (N).
    /// Default 1.0.
    pub force_limit_n: f64,
    /// The longest wait for the gate to open (s) before the run stops. Default 120.
    pub max_wait_s: f64,
    /// The window also needs a steady breath: the filtered surrogate moving at most this
    /// share of the amplitude per second over the last 0.2 s (the lung lags the belt,
    /// so a fast breath puts the model off by speed x lag). Default 0.3.
    pub max_speed: f64,
}

impl Default for BreathingOptions {
    fn default() -> Self {
        Self {
            trace: LujanOptions::default(),
            recorded: None,
            field: MotionField::default(),
            estimator: EstimatorOptions::default(),
            gate: GateOptions::default(),
            gating: true,
            surrogate_noise: 0.02,
            lag_s: 0.15,
            sample_hz: 100.0,
            acquisition_s: 0.5,
            lung_stiffness_n_per_mm2: 0.01,
            force_limit_n: 1.0,
            max_wait_s: 120.0,
            max_speed: 0.3,
        }
    }
}

impl BreathingOptions {
    /// Checks the values; the message names the bad one.
    pub fn check(&self) -> Result<(), String> {
        self.field.check()?;
        let pos = [
            ("sample_hz", self.sample_hz, 10.0, 1000.0),
            ("acquisition_s", self.acquisition_s, 0.0, 10.0),
            ("surrogate_noise", self.surrogate_noise, 0.0, 1.0),
            ("lag_s", self.lag_s, 0.0, 2.0),
            (
                "lung_stiffness_n_per_mm2",
                self.lung_stiffness_n_per_mm2,
                0.0,
                1.0,
            ),
            ("force_limit_n", self.force_limit_n, 0.01, 50.0),
            ("max_wait_s", self.max_wait_s, 1.0, 3600.0),
            ("max_speed", self.max_speed, 0.01, 100.0),
        ];
        for (name, v, lo, hi) in pos {
            if !(lo..=hi).contains(&v) {
                return Err(format!("breathing: {name} {v} outside {lo}..={hi}"));
            }
        }
        Ok(())
    }
}

/// The host's correspondence model: the target's and the skin hole's displacements as
/// linear functions of the surrogate, fitted from two breath-hold scans (end-expiration
/// and inhale) with the needle's tip at the skin.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct Correspondence {
    /// The surrogate at the end-expiration scan.
    pub exhale_surrogate: f64,
    /// The target found in it (LPS mm).
    pub exhale_target_lps_mm: [f64; 3],
    /// The surrogate at the inhale scan.
    pub inhale_surrogate: f64,
    /// The target found in it (LPS mm).
    pub inhale_target_lps_mm: [f64; 3],
    /// The needle's tip at the skin in the end-expiration scan (LPS mm), if found.
    pub exhale_skin_lps_mm: Option<[f64; 3]>,
    /// The same in the inhale scan.
    pub inhale_skin_lps_mm: Option<[f64; 3]>,
}

impl Correspondence {
    /// The target's predicted displacement from end-expiration at surrogate `v` (mm).
    pub fn displacement(&self, v: f64) -> Vector3<f64> {
        self.line(v, self.exhale_target_lps_mm, self.inhale_target_lps_mm)
    }

    /// The skin hole's predicted displacement at surrogate `v` (mm; zero when the needle
    /// was not found in both scans).
    pub fn skin_displacement(&self, v: f64) -> Vector3<f64> {
        match (self.exhale_skin_lps_mm, self.inhale_skin_lps_mm) {
            (Some(a), Some(b)) => self.line(v, a, b),
            _ => Vector3::zeros(),
        }
    }

    /// The displacement of a point seen at `a` at exhale and at `b` at inhale, at `v`,
    /// relative to where it stands at surrogate 0 (the planning scan's breath).
    fn line(&self, v: f64, a: [f64; 3], b: [f64; 3]) -> Vector3<f64> {
        let span = self.inhale_surrogate - self.exhale_surrogate;
        if span.abs() < 1e-6 {
            return Vector3::zeros();
        }
        let d = (Vector3::from(b) - Vector3::from(a)) / span;
        d * v
    }
}

/// A sample of the breath for the recording (25 Hz).
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct BreathSample {
    /// Modelled time (s).
    pub t: f64,
    /// The surrogate as read.
    pub surrogate: f64,
    /// The estimator's filtered value.
    pub filtered: f64,
    /// Truth: the internal motion's breath value.
    pub internal: f64,
    /// Whether the gate is open.
    pub open: bool,
    /// Truth: the target's world position (LPS mm).
    pub target_lps_mm: [f64; 3],
    /// Truth: the lateral force on the needle (N).
    pub force_n: f64,
}

/// What happened, for the operator.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BreathEvent {
    /// Modelled time (s).
    pub t: f64,
    /// `insert_held`, `insert_resumed`, `breath_hold`, `breathe`, `compliant_hold`.
    pub kind: String,
    /// What it means.
    pub detail: String,
}

/// The breathing part of a run's record.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BreathingRecord {
    /// Gating and tracking on.
    pub gating: bool,
    /// The share of the run's time the gate was open.
    pub gated_duty_cycle: f64,
    /// Time waited for the gate (s).
    pub time_waited_s: f64,
    /// The largest lateral force of the lung on the needle (N, after the compliant hold).
    pub max_lateral_force_n: f64,
    /// The 95th percentile of the lateral force while the needle was in the lung (N).
    pub lateral_force_p95_n: f64,
    /// Time the needle was in the lung (s).
    pub in_lung_s: f64,
    /// Time the needle driver yielded to the force limit (s).
    pub compliant_hold_s: f64,
    /// The target's cranio-caudal peak-to-peak during the run (mm).
    pub target_motion_mm: f64,
    /// The insert command held outside the window: how often.
    pub inserts_held: usize,
    /// The host's correspondence model (with gating).
    pub model: Option<Correspondence>,
    /// Truth: the model's error at the inhale scan's breath, at the target (mm).
    pub model_error_mm: Option<f64>,
    /// The robot's clearance to the patient at the pre-insertion pose (mm): the patient at
    /// end-expiration and at the deepest breath the trace draws (the collision scene
    /// displaced by the field).
    pub robot_clearance_mm: Option<[f64; 2]>,
    /// The operator's events.
    pub events: Vec<BreathEvent>,
    /// The breath at 25 Hz (for the recording; not written to JSON).
    #[serde(skip)]
    pub samples: Vec<BreathSample>,
}

/// The needle embedded in the lung: where its tip sits and the relative displacement it
/// was left at (no force there).
#[derive(Clone, Copy, Debug)]
pub struct Embedded {
    /// The tip (tissue frame, LPS mm).
    pub tip: Vector3<f64>,
    /// The needle's direction.
    pub dir: Vector3<f64>,
    /// Its length past the pleura (mm).
    pub lung_mm: f64,
    /// The lung's displacement relative to the needle driver when it was placed (mm).
    pub rest: Vector3<f64>,
}

/// The breath of one run, on the modelled time line.
pub struct Breath {
    o: BreathingOptions,
    trace: Box<dyn Trace>,
    est: breathing::Estimator,
    gate: Gate,
    rng: SplitMix64,
    dt: f64,
    t: f64,
    state: GateState,
    open: bool,
    recent: std::collections::VecDeque<(f64, f64)>,
    estimate: Estimate,
    sampled: usize,
    open_samples: usize,
    waited_s: f64,
    z_range: [f64; 2],
    target: Vector3<f64>,
    model: Option<Correspondence>,
    embedded: Option<Embedded>,
    max_force: f64,
    forces: Vec<f32>,
    yielded_s: f64,
    yielding: bool,
    inserts_held: usize,
    events: Vec<BreathEvent>,
    samples: Vec<BreathSample>,
}

/// The breath at the moment something happened: truth and what the host read.
#[derive(Clone, Copy, Debug)]
pub struct Moment {
    /// Modelled time (s).
    pub t: f64,
    /// Truth: the internal breath value.
    pub internal: f64,
    /// The host's filtered surrogate.
    pub surrogate: f64,
}

impl Breath {
    /// The breath of run `seed`, starting at modelled time 0 (the alignment), for a
    /// target at `target` (tissue frame, LPS mm).
    pub fn new(o: &BreathingOptions, seed: u64, target: Vector3<f64>) -> Result<Self, String> {
        o.check()?;
        let trace: Box<dyn Trace> = match &o.recorded {
            Some(p) => Box::new(RecordedTrace::from_csv(p).map_err(|e| e.to_string())?),
            None => Box::new(
                LujanTrace::new(o.trace, 4.0 * 3600.0, seed ^ 0xB4EA_7E00_0000_0001)
                    .map_err(|e| e.to_string())?,
            ),
        };
        let est = breathing::Estimator::new(o.estimator)?;
        Ok(Self {
            o: o.clone(),
            trace,
            est,
            gate: Gate::new(o.gate),
            rng: SplitMix64::new(seed ^ 0x5E11_0000_0000_0002),
            dt: 1.0 / o.sample_hz,
            t: 0.0,
            state: GateState::Learning,
            open: false,
            recent: std::collections::VecDeque::new(),
            estimate: Estimate::default(),
            sampled: 0,
            open_samples: 0,
            waited_s: 0.0,
            z_range: [f64::INFINITY, f64::NEG_INFINITY],
            target,
            model: None,
            embedded: None,
            max_force: 0.0,
            forces: Vec::new(),
            yielded_s: 0.0,
            yielding: false,
            inserts_held: 0,
            events: Vec::new(),
            samples: Vec::new(),
        })
    }

    /// Gating and tracking on.
    pub fn gating(&self) -> bool {
        self.o.gating
    }

    /// The modelled time of the last sample (s).
    pub fn now(&self) -> f64 {
        self.t
    }

    /// Truth: the internal breath value at `t`.
    fn internal(&self, t: f64) -> f64 {
        self.trace.value((t - self.o.lag_s).max(0.0))
    }

    /// Truth: the world displacement of lung tissue at `p` (tissue frame) at breath `s`.
    pub fn lung(&self, p: &Vector3<f64>, s: f64) -> Vector3<f64> {
        self.o.field.displacement(p, s)
    }

    /// Truth: the world displacement of the chest wall at breath `s`.
    pub fn wall(&self, s: f64) -> Vector3<f64> {
        self.o.field.skin_displacement(s)
    }

    /// The host's prediction of the target's displacement now (zero without a model or
    /// without tracking).
    pub fn follow(&self) -> Vector3<f64> {
        self.model_displacement(self.estimate.value)
    }

    /// The host's prediction of the skin hole's displacement at surrogate `v` (zero
    /// without a model or without tracking).
    pub fn model_skin_displacement(&self, v: f64) -> Vector3<f64> {
        match (&self.model, self.o.gating) {
            (Some(m), true) => m.skin_displacement(v),
            _ => Vector3::zeros(),
        }
    }

    /// The host's prediction of the target's displacement from end-expiration at
    /// surrogate `v` (zero without a model or without tracking).
    pub fn model_displacement(&self, v: f64) -> Vector3<f64> {
        match (&self.model, self.o.gating) {
            (Some(m), true) => m.displacement(v),
            _ => Vector3::zeros(),
        }
    }

    /// With tracking, where a check scan in the next window will find the target: its
    /// predicted displacement (mm) at the window's floor (the last trough), and the
    /// cranio-caudal span (mm) of the window's band above it; zero without tracking.
    pub fn window_shift(&self) -> (Vector3<f64>, f64) {
        let e = &self.estimate;
        let floor = self.model_displacement(e.trough_level);
        let top = self.model_displacement(e.trough_level + self.o.estimator.band * e.amplitude);
        (floor, (top.z - floor.z).abs())
    }

    /// Sets the target the recording follows (tissue frame: it moves when pushed).
    pub fn set_target(&mut self, target: Vector3<f64>) {
        self.target = target;
    }

    /// The host's correspondence model, once fitted.
    pub fn set_model(&mut self, m: Correspondence) {
        self.model = Some(m);
    }

    /// The needle in the lung (`None`: not in the lung, or pulled back out of it).
    pub fn embed(&mut self, e: Option<Embedded>) {
        self.embedded = e;
    }

    /// Truth: the lung's displacement at the tip relative to the needle driver's follow,
    /// now (mm): where a tip placed now lands relative to where it aims.
    pub fn relative(&self, tip: &Vector3<f64>) -> Vector3<f64> {
        self.lung(tip, self.internal(self.t)) - self.follow()
    }

    /// One surrogate sample.
    fn sample(&mut self) {
        self.t += self.dt;
        let t = self.t;
        let s = self.internal(t);
        let v = self.trace.value(t) + self.o.surrogate_noise * self.rng.normal();
        self.estimate = self.est.update(t, v);
        self.state = self.gate.state(&self.estimate);
        self.sampled += 1;
        self.recent.push_back((t, self.estimate.value));
        while self
            .recent
            .front()
            .is_some_and(|&(t0, _)| t - t0 > STEADY_S)
        {
            self.recent.pop_front();
        }
        let steady = match (self.recent.front(), self.recent.back()) {
            (Some(&(t0, v0)), Some(&(t1, v1))) if t1 - t0 > 0.5 * STEADY_S => {
                (v1 - v0).abs() / (t1 - t0) <= self.o.max_speed * self.estimate.amplitude
            }
            _ => false,
        };
        self.open = self.state == GateState::Open && steady;
        let open = self.open;
        if open {
            self.open_samples += 1;
        }
        let target = self.target + self.lung(&self.target, s);
        self.z_range = [self.z_range[0].min(target.z), self.z_range[1].max(target.z)];
        let mut force = 0.0;
        if let Some(n) = self.embedded {
            let rel = self.lung(&n.tip, s) - self.follow() - n.rest;
            let perp = rel - n.dir * rel.dot(&n.dir);
            let f = self.o.lung_stiffness_n_per_mm2 * n.lung_mm * perp.norm();
            let yielding = f > self.o.force_limit_n;
            if yielding {
                self.yielded_s += self.dt;
                if !self.yielding {
                    self.event(
                        "compliant_hold",
                        format!(
                            "the lung pushes the needle with {f:.2} N: the needle driver yields at {:.2} N",
                            self.o.force_limit_n
                        ),
                    );
                }
            }
            self.yielding = yielding;
            force = f.min(self.o.force_limit_n);
            self.max_force = self.max_force.max(force);
            self.forces.push(force as f32);
        }
        if self
            .sampled
            .is_multiple_of((self.o.sample_hz / 25.0).round().max(1.0) as usize)
        {
            self.samples.push(BreathSample {
                t,
                surrogate: v,
                filtered: self.estimate.value,
                internal: s,
                open,
                target_lps_mm: target.into(),
                force_n: force,
            });
        }
    }

    fn event(&mut self, kind: &str, detail: String) {
        self.events.push(BreathEvent {
            t: self.t,
            kind: kind.into(),
            detail,
        });
    }

    /// The patient breathes on until `t` (s).
    pub fn advance_to(&mut self, t: f64) {
        while self.t + self.dt <= t {
            self.sample();
        }
    }

    /// The patient breathes on for `dt` seconds.
    pub fn advance(&mut self, dt: f64) {
        let t = self.t + dt;
        self.advance_to(t);
    }

    fn moment(&self) -> Moment {
        Moment {
            t: self.t,
            internal: self.internal(self.t),
            surrogate: self.estimate.value,
        }
    }

    /// With gating, waits for the window; returns the seconds waited.
    fn wait_open(&mut self) -> Result<f64, String> {
        if !self.o.gating {
            return Ok(0.0);
        }
        let t0 = self.t;
        while !self.open {
            if self.t - t0 > self.o.max_wait_s {
                return Err(format!(
                    "the gate did not open in {:.0} s (last state: {:?}, {} breaths seen)",
                    self.o.max_wait_s, self.state, self.estimate.cycles
                ));
            }
            self.sample();
        }
        let w = self.t - t0;
        self.waited_s += w;
        Ok(w)
    }

    /// The operator inserts for `duration` seconds of advance: with gating only in the
    /// window (the command held outside it, recorded as events). Returns the moment the
    /// insertion ended.
    pub fn insert(&mut self, duration: f64) -> Result<Moment, String> {
        let mut left = duration;
        if !self.o.gating {
            self.advance(duration);
            return Ok(self.moment());
        }
        let mut closed_by = None;
        loop {
            let waited = self.wait_open()?;
            // A hold the operator notices (not the window flickering at its edge).
            if let Some(state) = closed_by.take()
                && waited >= MIN_HOLD_S
            {
                self.inserts_held += 1;
                let why = match state {
                    GateState::Irregular => "an irregular breath",
                    GateState::Learning => "the breath not yet learnt",
                    GateState::Open => "the breath not steady",
                    GateState::Breathing => "breathing outside end-expiration",
                };
                self.events.push(BreathEvent {
                    t: self.t - waited,
                    kind: "insert_held".into(),
                    detail: format!("insert command held: {why} ({left:.1} s of insertion left)"),
                });
                self.event(
                    "insert_resumed",
                    format!("window open after {waited:.1} s: the insertion goes on"),
                );
            }
            while self.open && left > 0.0 {
                self.sample();
                left -= self.dt;
            }
            if left <= 0.0 {
                return Ok(self.moment());
            }
            closed_by = Some(self.state);
        }
    }

    /// A check scan's acquisition: with gating in the window (the operator told to hold
    /// at end-expiration). Returns the internal breath values over the X-ray time (for
    /// the blur) and the host's surrogate at the scan.
    pub fn acquire(&mut self) -> Result<(Vec<f64>, Moment), String> {
        let n = 5;
        let steps = ((self.o.acquisition_s / self.dt).round() as usize).max(1);
        loop {
            if self.o.gating {
                self.wait_open()?;
                self.event(
                    "breath_hold",
                    "hold the breath at end-expiration: check scan".into(),
                );
            }
            let at = self.moment();
            let mut all = vec![self.internal(self.t)];
            let mut interrupted = false;
            for _ in 0..steps {
                self.sample();
                all.push(self.internal(self.t));
                // Prospective gating: the beam stops when the window closes.
                if self.o.gating && !self.open {
                    interrupted = true;
                    break;
                }
            }
            if !interrupted {
                // The blur's positions: n evenly over the X-ray time.
                let s = (0..n).map(|i| all[i * (all.len() - 1) / (n - 1)]).collect();
                if self.o.gating {
                    self.event("breathe", "breathe normally".into());
                }
                return Ok((s, at));
            }
            self.event(
                "scan_interrupted",
                "the window closed during the acquisition: scanned again in the next".into(),
            );
        }
    }

    /// A breath-hold for a model scan: at end-expiration (in the next window) or at a
    /// normal inhale (from the next window). Returns the internal value held and
    /// the host's surrogate reading of it (averaged over the hold).
    pub fn hold(&mut self, inhale: bool) -> Result<Moment, String> {
        let held = if inhale {
            // A normal breath in, as the operator asks: the breath's running amplitude
            // above its last trough (not a deep breath, not a cough).
            self.wait_open()?;
            self.estimate.trough_level + self.estimate.amplitude
        } else {
            self.wait_open()?;
            self.trace.value(self.t)
        };
        self.event(
            "breath_hold",
            format!(
                "hold the breath at {}: model scan",
                if inhale { "inhale" } else { "end-expiration" }
            ),
        );
        // Held: the lung and the belt rest; the host averages the belt.
        let noise = self.o.surrogate_noise / 10.0 * self.rng.normal();
        let m = Moment {
            t: self.t,
            internal: held,
            surrogate: held + noise,
        };
        self.advance(self.o.acquisition_s);
        self.event("breathe", "breathe normally".into());
        Ok(m)
    }

    /// The record of the run so far.
    pub fn record(&self, model_error_mm: Option<f64>) -> BreathingRecord {
        BreathingRecord {
            gating: self.o.gating,
            gated_duty_cycle: self.open_samples as f64 / self.sampled.max(1) as f64,
            time_waited_s: self.waited_s,
            max_lateral_force_n: self.max_force,
            lateral_force_p95_n: {
                let mut f = self.forces.clone();
                f.sort_by(f32::total_cmp);
                f.get((f.len() as f64 * 0.95) as usize)
                    .or(f.last())
                    .map_or(0.0, |v| *v as f64)
            },
            in_lung_s: self.forces.len() as f64 * self.dt,
            compliant_hold_s: self.yielded_s,
            target_motion_mm: (self.z_range[1] - self.z_range[0]).max(0.0),
            inserts_held: self.inserts_held,
            model: self.model,
            model_error_mm,
            robot_clearance_mm: None,
            events: self.events.clone(),
            samples: self.samples.clone(),
        }
    }
}

mod recording;
mod scene;

pub use recording::write_recording;
pub use scene::{breathing_scene, patient_clearance, pleura_depth};

#[cfg(test)]
mod tests;
