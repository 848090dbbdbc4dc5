//! The paper's experiments on the dynamic twin (`ctbot.experiment`).

use crate::{invalid, option_error};
use pyo3::prelude::*;
use std::path::PathBuf;

/// Runs experiment `name` ("repeatability", "accuracy", "loads", "workspace", "cones" or "fit")
/// on the twin, writes
/// its report (markdown, JSON, PNG) into `out/<name>/` and returns the result as a dict
/// with the paper's numbers beside ours. `size`: poses (repeatability), grid side
/// (accuracy) or samples (loads, workspace, cones); `vertices` and `bins` size the exact
/// map (cones); `budget=False` skips the error budget (repeatability, accuracy); `None`
/// runs the paper's protocol. An unknown name, or an option the
/// experiment does not use or out of its range, raises `OptionError` (a `ValueError`)
/// before anything runs.
// One Python keyword argument each, as the other functions of the module.
#[allow(clippy::too_many_arguments)]
#[pyfunction]
#[pyo3(signature = (name, out, size=None, reps=None, seed=None, compliance=None, vertices=None, bins=None, budget=None))]
pub fn experiment<'py>(
    py: Python<'py>,
    name: &str,
    out: PathBuf,
    size: Option<usize>,
    reps: Option<usize>,
    seed: Option<u64>,
    compliance: Option<f64>,
    vertices: Option<usize>,
    bins: Option<usize>,
    budget: Option<bool>,
) -> PyResult<Bound<'py, PyAny>> {
    let opts = experiments::Options {
        size,
        reps,
        seed,
        compliance,
        vertices,
        bins,
        budget,
    };
    let json = py
        .detach(|| experiments::run(name, &out, &opts))
        .map_err(|e| {
            if e.is_bad_input() {
                option_error(py, e.to_string())
            } else {
                invalid(e.to_string())
            }
        })?;
    let text = serde_json::to_string(&json).map_err(|e| invalid(e.to_string()))?;
    py.import("json")?.call_method1("loads", (text,))
}
