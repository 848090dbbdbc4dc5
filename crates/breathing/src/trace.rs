//! Respiratory traces: a dimensionless breathing signal `s(t)`, 0 at end-expiration
//! and about 1 at the end of a typical inspiration (the field and the surrogate scale it
//! to millimetres).
//!
//! [`LujanTrace`] is the Lujan model (Lujan et al., Med Phys 1999),
//! `s(t) = A_k cos^(2n)(pi (t - t_k) / T_k - pi / 2) + b(t)`, one cycle `k` after
//! another, each with its own period `T_k` and amplitude `A_k` (Gaussian around the
//! means), a baseline `b(t)` that drifts linearly and steps a little from cycle to cycle,
//! irregular deep breaths (amplitude x `deep_factor` with probability `deep_probability`)
//! and coughs (a 0.4 s spike of `cough_amplitude`, probability `cough_probability` per
//! cycle). The `- pi / 2` starts each cycle at end-expiration; `n` sets how long the
//! breath rests there (n = 3: about 40 % of the cycle within 20 % of the amplitude).
//! [`RecordedTrace`] replays a recorded trace from CSV.

use kinematics::rng::SplitMix64;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A breathing signal over time.
pub trait Trace: Send + Sync {
    /// The signal at `t` seconds (dimensionless; 0 at end-expiration of the first breath).
    fn value(&self, t: f64) -> f64;
    /// The time it is defined over (s).
    fn duration(&self) -> f64;
}

/// Why a trace could not be made.
#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    /// A parameter is out of its range.
    #[error("breathing: {0}")]
    Param(String),
    /// A recorded trace could not be read.
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// The Lujan model's parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LujanOptions {
    /// Mean period (s). Default 4.
    pub period_s: f64,
    /// Relative sd of the period per cycle. Default 0.1.
    pub period_sd: f64,
    /// Relative sd of the amplitude per cycle. Default 0.1.
    pub amplitude_sd: f64,
    /// The exponent `n` of `cos^(2n)`. Default 3.
    pub n: u32,
    /// Baseline drift (amplitude units per minute). Default 0.05.
    pub drift_per_min: f64,
    /// sd of the baseline's step from one cycle to the next (amplitude units). Default 0.02.
    pub baseline_sd: f64,
    /// Probability of a deep breath per cycle. Default 0.05.
    pub deep_probability: f64,
    /// Amplitude of a deep breath (x the mean). Default 1.8.
    pub deep_factor: f64,
    /// Probability of a cough per cycle. Default 0.02.
    pub cough_probability: f64,
    /// Peak of a cough (amplitude units). Default 1.5.
    pub cough_amplitude: f64,
}

impl Default for LujanOptions {
    fn default() -> Self {
        Self {
            period_s: 4.0,
            period_sd: 0.1,
            amplitude_sd: 0.1,
            n: 3,
            drift_per_min: 0.05,
            baseline_sd: 0.02,
            deep_probability: 0.05,
            deep_factor: 1.8,
            cough_probability: 0.02,
            cough_amplitude: 1.5,
        }
    }
}

impl LujanOptions {
    /// A regular breath: no variation, no deep breaths, no coughs, no drift.
    pub fn regular(period_s: f64, n: u32) -> Self {
        Self {
            period_s,
            period_sd: 0.0,
            amplitude_sd: 0.0,
            n,
            drift_per_min: 0.0,
            baseline_sd: 0.0,
            deep_probability: 0.0,
            cough_probability: 0.0,
            ..Self::default()
        }
    }

    fn check(&self) -> Result<(), TraceError> {
        let bad = |m: &str| Err(TraceError::Param(m.to_string()));
        let finite = [
            self.period_s,
            self.period_sd,
            self.amplitude_sd,
            self.drift_per_min,
            self.baseline_sd,
            self.deep_factor,
            self.cough_amplitude,
        ]
        .iter()
        .all(|v| v.is_finite());
        if !finite {
            return bad("every parameter must be a finite number");
        }
        if !(1.0..=20.0).contains(&self.period_s) {
            return bad("the period must be 1-20 s");
        }
        if self.period_sd < 0.0 || self.period_sd > 0.5 || self.amplitude_sd < 0.0 {
            return bad("period sd in [0, 0.5] and amplitude sd >= 0 required");
        }
        if self.n == 0 || self.n > 10 {
            return bad("n must be 1-10");
        }
        let p_ok = |p: f64| (0.0..=1.0).contains(&p);
        if !(p_ok(self.deep_probability) && p_ok(self.cough_probability)) {
            return bad("probabilities must lie in [0, 1]");
        }
        if self.baseline_sd < 0.0 || self.deep_factor < 1.0 || self.cough_amplitude < 0.0 {
            return bad("baseline sd >= 0, deep factor >= 1 and cough amplitude >= 0 required");
        }
        Ok(())
    }
}

/// One breath of a [`LujanTrace`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Cycle {
    /// Start (end-expiration) time (s).
    pub start: f64,
    /// Period (s).
    pub period: f64,
    /// Amplitude.
    pub amplitude: f64,
    /// The baseline step of this cycle (added to the drift).
    pub baseline: f64,
    /// A cough: its peak time (s) and amplitude.
    pub cough: Option<(f64, f64)>,
    /// A deep breath.
    pub deep: bool,
}

/// Duration of a cough's spike (s).
pub const COUGH_S: f64 = 0.4;

/// The Lujan model with its variations, its cycles drawn from a seed up to a duration.
#[derive(Clone, Debug)]
pub struct LujanTrace {
    o: LujanOptions,
    cycles: Vec<Cycle>,
    duration: f64,
}

impl LujanTrace {
    /// The cycles of `duration` seconds drawn from `seed`.
    pub fn new(o: LujanOptions, duration: f64, seed: u64) -> Result<Self, TraceError> {
        o.check()?;
        if !(duration.is_finite() && duration > 0.0 && duration <= 86_400.0) {
            return Err(TraceError::Param(format!(
                "duration {duration} s: expected 0 < duration <= 1 day"
            )));
        }
        let mut rng = SplitMix64::new(seed ^ 0xB2EA_7111);
        let mut cycles = Vec::new();
        let mut t = 0.0;
        let mut baseline = 0.0;
        while t < duration {
            let period = (o.period_s * (1.0 + o.period_sd * rng.normal())).max(0.5 * o.period_s);
            let deep = rng.next_f64() < o.deep_probability;
            let amplitude = ((1.0 + o.amplitude_sd * rng.normal()).max(0.1))
                * if deep { o.deep_factor } else { 1.0 };
            baseline += o.baseline_sd * rng.normal();
            let cough = (rng.next_f64() < o.cough_probability)
                .then(|| (t + period * (0.2 + 0.6 * rng.next_f64()), o.cough_amplitude));
            cycles.push(Cycle {
                start: t,
                period,
                amplitude,
                baseline,
                cough,
                deep,
            });
            t += period;
        }
        Ok(Self {
            o,
            cycles,
            duration,
        })
    }

    /// The cycles.
    pub fn cycles(&self) -> &[Cycle] {
        &self.cycles
    }

    /// The cycle at `t` (the last one beyond the end, the first before the start).
    pub fn cycle_at(&self, t: f64) -> &Cycle {
        let i = self.cycles.partition_point(|c| c.start <= t);
        &self.cycles[i.saturating_sub(1)]
    }

    /// The baseline at `t`: the drift and the cycle's step.
    pub fn baseline(&self, t: f64) -> f64 {
        self.o.drift_per_min * t / 60.0 + self.cycle_at(t).baseline
    }

    /// Whether `t` lies in a cough's spike.
    pub fn in_cough(&self, t: f64) -> bool {
        self.cycle_at(t)
            .cough
            .is_some_and(|(tc, _)| (t - tc).abs() < 0.5 * COUGH_S)
    }
}

impl Trace for LujanTrace {
    fn value(&self, t: f64) -> f64 {
        let c = self.cycle_at(t);
        let phase = std::f64::consts::PI * (t - c.start) / c.period - std::f64::consts::FRAC_PI_2;
        let breath = c.amplitude * phase.cos().powi(2 * self.o.n as i32);
        let cough = c
            .cough
            .map(|(tc, a)| {
                let x = (t - tc) / (0.5 * COUGH_S);
                if x.abs() < 1.0 {
                    a * (1.0 - x * x).powi(2)
                } else {
                    0.0
                }
            })
            .unwrap_or(0.0);
        breath + cough + self.baseline(t)
    }

    fn duration(&self) -> f64 {
        self.duration
    }
}

/// A recorded trace: `(t, value)` samples, linearly interpolated, held at the ends.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedTrace {
    t: Vec<f64>,
    v: Vec<f64>,
}

impl RecordedTrace {
    /// From samples; times must increase strictly.
    pub fn new(samples: Vec<(f64, f64)>) -> Result<Self, TraceError> {
        if samples.len() < 2 {
            return Err(TraceError::Param(
                "a recorded trace needs at least 2 samples".into(),
            ));
        }
        if samples
            .iter()
            .any(|(t, v)| !(t.is_finite() && v.is_finite()))
        {
            return Err(TraceError::Param("a sample is not a finite number".into()));
        }
        for (i, w) in samples.windows(2).enumerate() {
            if w[1].0 <= w[0].0 {
                return Err(TraceError::Param(format!(
                    "sample {}: time {} s does not follow {} s",
                    i + 2,
                    w[1].0,
                    w[0].0
                )));
            }
        }
        if samples
            .iter()
            .any(|(t, v)| !(t.is_finite() && v.is_finite()))
        {
            return Err(TraceError::Param("a sample is not a finite number".into()));
        }
        let t0 = samples[0].0;
        Ok(Self {
            t: samples.iter().map(|s| s.0 - t0).collect(),
            v: samples.iter().map(|s| s.1).collect(),
        })
    }

    /// The samples `(t, value)`, times from 0.
    pub fn samples(&self) -> Vec<(f64, f64)> {
        self.t.iter().copied().zip(self.v.iter().copied()).collect()
    }

    /// Reads a CSV of `t_s,value` lines (a header line, blank lines and `#` comments are
    /// skipped); times start at the first sample.
    pub fn from_csv(path: &Path) -> Result<Self, TraceError> {
        let bad = |m: String| TraceError::File {
            path: path.display().to_string(),
            message: m,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let mut samples = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let f: Vec<&str> = line.split(',').map(str::trim).collect();
            let parsed = (f.len() == 2)
                .then(|| Some((f[0].parse::<f64>().ok()?, f[1].parse::<f64>().ok()?)))
                .flatten();
            match parsed {
                Some(s) => samples.push(s),
                None if samples.is_empty() && n == 0 => continue,
                None => {
                    return Err(bad(format!(
                        "line {}: expected `t_s,value` (two numbers), got {line:?}",
                        n + 1
                    )));
                }
            }
        }
        Self::new(samples).map_err(|e| bad(e.to_string()))
    }
}

impl Trace for RecordedTrace {
    fn value(&self, t: f64) -> f64 {
        let i = self.t.partition_point(|&x| x <= t);
        if i == 0 {
            return self.v[0];
        }
        if i >= self.t.len() {
            return self.v[self.v.len() - 1];
        }
        let (t0, t1) = (self.t[i - 1], self.t[i]);
        let w = (t - t0) / (t1 - t0);
        self.v[i - 1] * (1.0 - w) + self.v[i] * w
    }

    fn duration(&self) -> f64 {
        self.t[self.t.len() - 1]
    }
}
