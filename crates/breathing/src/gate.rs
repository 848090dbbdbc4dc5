//! The gating window: the needle may advance (and a check scan be taken) only at
//! end-expiration of a regular breath.
//!
//! Open when the estimator reports end-expiration, at least `min_cycles` breaths have
//! been seen, and the last complete breath's amplitude lies within `amplitude_tolerance`
//! of the running amplitude (a deep or shallow breath closes the gate until a regular one
//! follows; a cough lifts the signal out of the band and closes it too).

use crate::estimator::Estimate;
use serde::{Deserialize, Serialize};

/// Settings of the gate.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GateOptions {
    /// Breaths to see before the gate may open. Default 2.
    pub min_cycles: usize,
    /// The last breath's amplitude within this share of the running amplitude. Default 0.3.
    pub amplitude_tolerance: f64,
}

impl Default for GateOptions {
    fn default() -> Self {
        Self {
            min_cycles: 2,
            amplitude_tolerance: 0.3,
        }
    }
}

/// Why the gate is as it is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GateState {
    /// Open: end-expiration of a regular breath.
    Open,
    /// Too few breaths seen to trust the estimate.
    Learning,
    /// Outside the end-expiration band.
    Breathing,
    /// The last breath was irregular (deep, shallow).
    Irregular,
}

/// The gate.
#[derive(Clone, Copy, Debug, Default)]
pub struct Gate {
    o: GateOptions,
}

impl Gate {
    /// A gate.
    pub fn new(o: GateOptions) -> Self {
        Self { o }
    }

    /// The gate's state for an estimate.
    pub fn state(&self, e: &Estimate) -> GateState {
        if e.cycles < self.o.min_cycles {
            return GateState::Learning;
        }
        if !e.end_expiration {
            return GateState::Breathing;
        }
        if (e.last_amplitude - e.amplitude).abs() > self.o.amplitude_tolerance * e.amplitude {
            return GateState::Irregular;
        }
        GateState::Open
    }
}
