//! The paper's experiments on the dynamic twin (`ctbot.experiment`).

use crate::invalid;
use pyo3::prelude::*;
use std::path::PathBuf;

/// Runs experiment `name` ("repeatability", "accuracy" or "loads") on the twin, writes
/// its report (markdown, JSON, PNG) into `out/<name>/` and returns the result as a dict
/// with the paper's numbers beside ours. `size`: poses (repeatability), grid side
/// (accuracy) or samples (loads); `None` runs the paper's protocol.
#[pyfunction]
#[pyo3(signature = (name, out, size=None, reps=None, seed=None, compliance=None))]
pub fn experiment<'py>(
    py: Python<'py>,
    name: &str,
    out: PathBuf,
    size: Option<usize>,
    reps: Option<usize>,
    seed: Option<u64>,
    compliance: Option<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let opts = twin::experiments::Options {
        size,
        reps,
        seed,
        compliance,
    };
    let json = py
        .detach(|| twin::experiments::run(name, &out, &opts))
        .map_err(|e| invalid(e.to_string()))?;
    let text = serde_json::to_string(&json).map_err(|e| invalid(e.to_string()))?;
    py.import("json")?.call_method1("loads", (text,))
}
