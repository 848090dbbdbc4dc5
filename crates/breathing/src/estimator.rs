//! An online estimator of the breathing phase and amplitude from a surrogate signal (a
//! belt, a tracked marker), sample by sample, in any unit.
//!
//! - The samples are smoothed by a moving average over `window_s` (a lag of half of it).
//! - Turning points are found with hysteresis: a trough is confirmed when the signal has
//!   risen `hysteresis` x the amplitude above its lowest point, a peak when it has fallen
//!   as much below its highest. The amplitude is the mean of the last three
//!   peak-to-trough swings, the period the mean of the last three trough-to-trough times.
//! - End-expiration: the signal within `band` x the amplitude above the last trough's
//!   level. It needs no confirmation, so its latency is the smoothing's (15 ms at the
//!   default 30 ms window) plus one sample.
//!
//! Before the first complete breath the amplitude is the range seen so far (at least
//! `min_amplitude`), and no end-expiration is reported.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Settings of the estimator.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EstimatorOptions {
    /// Moving-average window (s). Default 0.03.
    pub window_s: f64,
    /// Turning-point hysteresis (share of the amplitude). Default 0.25.
    pub hysteresis: f64,
    /// End-expiration band (share of the amplitude above the trough). Default 0.2.
    pub band: f64,
    /// Smallest amplitude the estimator works with (signal units). Default 1e-3.
    pub min_amplitude: f64,
}

impl Default for EstimatorOptions {
    fn default() -> Self {
        Self {
            window_s: 0.03,
            hysteresis: 0.25,
            band: 0.2,
            min_amplitude: 1e-3,
        }
    }
}

/// What the estimator knows after a sample.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Estimate {
    /// Time of the sample (s).
    pub t: f64,
    /// The smoothed signal.
    pub value: f64,
    /// Its rate (signal units per s).
    pub velocity: f64,
    /// Level of the last trough (end-expiration).
    pub trough_level: f64,
    /// Time of the last trough (s).
    pub trough_t: f64,
    /// Amplitude (peak to trough).
    pub amplitude: f64,
    /// Amplitude of the last complete breath.
    pub last_amplitude: f64,
    /// Period (s; 0 before two troughs).
    pub period_s: f64,
    /// Phase: time since the last trough over the period (0 before a period is known).
    pub phase: f64,
    /// Troughs confirmed so far.
    pub cycles: usize,
    /// Within the end-expiration band.
    pub end_expiration: bool,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Heading {
    Down,
    Up,
}

/// The estimator's state.
#[derive(Clone, Debug)]
pub struct Estimator {
    o: EstimatorOptions,
    window: VecDeque<(f64, f64)>,
    heading: Heading,
    extreme: (f64, f64),
    last_peak: Option<f64>,
    swings: VecDeque<f64>,
    troughs: VecDeque<f64>,
    range: (f64, f64),
    last: Estimate,
}

impl Estimator {
    /// A fresh estimator.
    pub fn new(o: EstimatorOptions) -> Result<Self, String> {
        let ok = o.window_s.is_finite()
            && o.window_s >= 0.0
            && o.window_s <= 1.0
            && (0.01..=0.9).contains(&o.hysteresis)
            && (0.01..=0.9).contains(&o.band)
            && o.min_amplitude.is_finite()
            && o.min_amplitude > 0.0;
        if !ok {
            return Err(
                "estimator: window 0-1 s, hysteresis and band in [0.01, 0.9], min amplitude > 0"
                    .into(),
            );
        }
        Ok(Self {
            o,
            window: VecDeque::new(),
            heading: Heading::Down,
            extreme: (0.0, f64::INFINITY),
            last_peak: None,
            swings: VecDeque::new(),
            troughs: VecDeque::new(),
            range: (f64::INFINITY, f64::NEG_INFINITY),
            last: Estimate::default(),
        })
    }

    /// The last estimate.
    pub fn estimate(&self) -> &Estimate {
        &self.last
    }

    fn amplitude(&self) -> f64 {
        let a = if self.swings.is_empty() {
            self.range.1 - self.range.0
        } else {
            self.swings.iter().sum::<f64>() / self.swings.len() as f64
        };
        a.max(self.o.min_amplitude)
    }

    /// Takes a sample `v` at `t` seconds (times must not go back; a sample at or before
    /// the last one is ignored) and returns the estimate.
    pub fn update(&mut self, t: f64, v: f64) -> Estimate {
        if !(t.is_finite() && v.is_finite()) || (!self.window.is_empty() && t <= self.last.t) {
            return self.last;
        }
        self.window.push_back((t, v));
        while let Some(&(t0, _)) = self.window.front() {
            if t - t0 > self.o.window_s && self.window.len() > 1 {
                self.window.pop_front();
            } else {
                break;
            }
        }
        let value = self.window.iter().map(|s| s.1).sum::<f64>() / self.window.len() as f64;
        let dt = t - self.last.t;
        let velocity = if self.window.len() > 1 && dt > 0.0 {
            (value - self.last.value) / dt
        } else {
            0.0
        };
        self.range = (self.range.0.min(value), self.range.1.max(value));
        let a = self.amplitude();
        let h = self.o.hysteresis * a;
        let mut e = Estimate {
            t,
            value,
            velocity,
            ..self.last
        };
        match self.heading {
            Heading::Down => {
                if value < self.extreme.1 {
                    self.extreme = (t, value);
                } else if value > self.extreme.1 + h {
                    // A trough.
                    let (tt, level) = self.extreme;
                    if let Some(peak) = self.last_peak {
                        self.swings.push_back(peak - level);
                        if self.swings.len() > 3 {
                            self.swings.pop_front();
                        }
                        e.last_amplitude = peak - level;
                    }
                    self.troughs.push_back(tt);
                    if self.troughs.len() > 4 {
                        self.troughs.pop_front();
                    }
                    e.trough_level = level;
                    e.trough_t = tt;
                    e.cycles += 1;
                    self.heading = Heading::Up;
                    self.extreme = (t, value);
                }
            }
            Heading::Up => {
                if value > self.extreme.1 {
                    self.extreme = (t, value);
                } else if value < self.extreme.1 - h {
                    self.last_peak = Some(self.extreme.1);
                    self.heading = Heading::Down;
                    self.extreme = (t, value);
                }
            }
        }
        e.amplitude = self.amplitude();
        if self.troughs.len() >= 2 {
            let n = self.troughs.len() - 1;
            e.period_s = (self.troughs[n] - self.troughs[0]) / n as f64;
            e.phase = (t - e.trough_t) / e.period_s;
        }
        e.end_expiration = e.cycles > 0
            && self.last_peak.is_some()
            && value - e.trough_level < self.o.band * e.amplitude;
        self.last = e;
        e
    }
}
