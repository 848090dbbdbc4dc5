//! The paper's experiments on the dynamic twin (`ctbot.experiment`).

use crate::{InvalidInputError, invalid};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyTuple, PyType};
use std::path::PathBuf;

static OPTIONS_ERROR: PyOnceLock<Py<PyType>> = PyOnceLock::new();

/// `ctbot.OptionsError`: an unknown experiment or an option that does not apply or is
/// out of range; both an `InvalidInputError` and a `ValueError`.
pub fn options_error(py: Python<'_>) -> PyResult<Bound<'_, PyType>> {
    let ty = OPTIONS_ERROR.get_or_try_init(py, || -> PyResult<Py<PyType>> {
        let bases = PyTuple::new(
            py,
            [
                py.get_type::<InvalidInputError>().into_any(),
                py.get_type::<PyValueError>().into_any(),
            ],
        )?;
        let dict = PyDict::new(py);
        dict.set_item("__module__", "ctbot")?;
        dict.set_item(
            "__doc__",
            "An unknown experiment, or an option of ctbot.experiment that does not apply or is out of range.",
        )?;
        let ty = py
            .import("builtins")?
            .getattr("type")?
            .call1(("OptionsError", bases, dict))?;
        Ok(ty.cast_into::<PyType>()?.unbind())
    })?;
    Ok(ty.bind(py).clone())
}

/// Runs experiment `name` ("repeatability", "accuracy", "loads", "workspace" or "cones")
/// on the twin, writes
/// its report (markdown, JSON, PNG) into `out/<name>/` and returns the result as a dict
/// with the paper's numbers beside ours. `size`: poses (repeatability), grid side
/// (accuracy) or samples (loads, workspace, cones); `vertices` and `bins` size the exact
/// map (cones); `None` runs the paper's protocol. An unknown name, or an option the
/// experiment does not use or out of its range, raises `OptionsError` (a `ValueError`)
/// before anything runs.
// One Python keyword argument each, as the other functions of the module.
#[allow(clippy::too_many_arguments)]
#[pyfunction]
#[pyo3(signature = (name, out, size=None, reps=None, seed=None, compliance=None, vertices=None, bins=None))]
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
) -> PyResult<Bound<'py, PyAny>> {
    let opts = twin::experiments::Options {
        size,
        reps,
        seed,
        compliance,
        vertices,
        bins,
    };
    let json = py
        .detach(|| twin::experiments::run(name, &out, &opts))
        .map_err(|e| {
            if e.is_bad_input() {
                options_error(py).map_or_else(|err| err, |ty| PyErr::from_type(ty, e.to_string()))
            } else {
                invalid(e.to_string())
            }
        })?;
    let text = serde_json::to_string(&json).map_err(|e| invalid(e.to_string()))?;
    py.import("json")?.call_method1("loads", (text,))
}
