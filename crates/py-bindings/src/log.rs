//! Reading a session's MCAP recording into per-channel arrays.

use crate::{InvalidInputError, LogError};
use numpy::ndarray::Array2;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// One channel of a recording: log times and JSON messages.
#[pyclass(module = "ctbot", frozen)]
pub struct LogChannel {
    topic: String,
    schema: String,
    messages: Vec<(u64, Value)>,
}

pub(crate) fn to_py<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => b.into_pyobject(py)?.to_owned().into_any(),
        Value::Number(n) => match n.as_i64() {
            Some(i) => i.into_pyobject(py)?.into_any(),
            None => n.as_f64().unwrap_or(f64::NAN).into_pyobject(py)?.into_any(),
        },
        Value::String(s) => s.into_pyobject(py)?.into_any(),
        Value::Array(a) => {
            let l = PyList::empty(py);
            for x in a {
                l.append(to_py(py, x)?)?;
            }
            l.into_any()
        }
        Value::Object(o) => {
            let d = PyDict::new(py);
            for (k, x) in o {
                d.set_item(k, to_py(py, x)?)?;
            }
            d.into_any()
        }
    })
}

fn lookup<'a>(v: &'a Value, path: &str) -> Option<&'a Value> {
    path.split('.').try_fold(v, |v, key| match v {
        Value::Object(o) => o.get(key),
        Value::Array(a) => key.parse::<usize>().ok().and_then(|i| a.get(i)),
        _ => None,
    })
}

fn numbers(v: &Value) -> Option<Vec<f64>> {
    match v {
        Value::Number(n) => n.as_f64().map(|x| vec![x]),
        Value::Array(a) => a.iter().map(|x| x.as_f64()).collect(),
        _ => None,
    }
}

#[pymethods]
impl LogChannel {
    /// Topic name, e.g. "/joints/commanded".
    #[getter]
    fn topic(&self) -> &str {
        &self.topic
    }

    /// Schema name, e.g. "ctbot.JointState" or "foxglove.PoseInFrame".
    #[getter]
    fn schema(&self) -> &str {
        &self.schema
    }

    /// Log times (N,) in seconds.
    #[getter]
    fn time<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        let t: Vec<f64> = self
            .messages
            .iter()
            .map(|(t, _)| *t as f64 * 1e-9)
            .collect();
        PyArray1::from_vec(py, t)
    }

    /// The messages as Python dicts, in file order.
    #[getter]
    fn messages<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let l = PyList::empty(py);
        for (_, v) in &self.messages {
            l.append(to_py(py, v)?)?;
        }
        Ok(l)
    }

    /// A numeric field of every message as an array: (N,) for a number, (N, k) for an
    /// array of k numbers. `path` is dotted, e.g. "position" or "pose.position.x".
    fn field<'py>(&self, py: Python<'py>, path: &str) -> PyResult<Bound<'py, PyAny>> {
        let mut rows: Vec<Vec<f64>> = Vec::with_capacity(self.messages.len());
        let mut scalar = true;
        for (i, (_, v)) in self.messages.iter().enumerate() {
            let f = lookup(v, path).ok_or_else(|| {
                LogError::new_err(format!("{}: message {i} has no field '{path}'", self.topic))
            })?;
            scalar &= f.is_number();
            let n = numbers(f).ok_or_else(|| {
                LogError::new_err(format!(
                    "{}: field '{path}' of message {i} is not numeric",
                    self.topic
                ))
            })?;
            if let Some(first) = rows.first()
                && first.len() != n.len()
            {
                return Err(LogError::new_err(format!(
                    "{}: field '{path}' has {} values in message {i} but {} in message 0",
                    self.topic,
                    n.len(),
                    first.len()
                )));
            }
            rows.push(n);
        }
        if scalar {
            return Ok(PyArray1::from_vec(py, rows.into_iter().map(|r| r[0]).collect()).into_any());
        }
        let k = rows.first().map_or(0, |r| r.len());
        let flat: Vec<f64> = rows.into_iter().flatten().collect();
        let a = Array2::from_shape_vec((flat.len() / k.max(1), k), flat)
            .map_err(|e| LogError::new_err(e.to_string()))?;
        Ok(PyArray2::from_owned_array(py, a).into_any())
    }

    fn __len__(&self) -> usize {
        self.messages.len()
    }

    fn __repr__(&self) -> String {
        format!(
            "LogChannel({:?}, schema={:?}, {} messages)",
            self.topic,
            self.schema,
            self.messages.len()
        )
    }
}

/// A session recording read into memory.
#[pyclass(module = "ctbot", frozen, mapping)]
pub struct Log {
    channels: BTreeMap<String, Py<LogChannel>>,
    truncated: Option<String>,
    session: Option<Value>,
}

#[pymethods]
impl Log {
    /// Topics present in the file.
    #[getter]
    fn topics(&self) -> Vec<String> {
        self.channels.keys().cloned().collect()
    }

    /// The session's metadata (`/session/info`, decoded as the host's `SessionInfo`:
    /// mode, start_q, rate_hz, margin_m, base_pose), or None when the file has none.
    #[getter]
    fn session<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        self.session.as_ref().map(|v| to_py(py, v)).transpose()
    }

    /// Why the file ended early (a killed writer), or None for a complete file.
    #[getter]
    fn truncated(&self) -> Option<String> {
        self.truncated.clone()
    }

    fn __getitem__(&self, py: Python<'_>, topic: &str) -> PyResult<Py<LogChannel>> {
        self.channels
            .get(topic)
            .map(|c| c.clone_ref(py))
            .ok_or_else(|| {
                LogError::new_err(format!(
                    "no channel '{topic}' in this recording (topics: {:?})",
                    self.channels.keys().collect::<Vec<_>>()
                ))
            })
    }

    fn __contains__(&self, topic: &str) -> bool {
        self.channels.contains_key(topic)
    }

    fn __len__(&self) -> usize {
        self.channels.len()
    }
}

/// Reads a session recording (MCAP, as written by `ctbot`) into per-channel arrays. A
/// file cut short by a crash is read up to its last complete chunk (see `truncated`).
#[pyfunction]
pub fn read_log(py: Python<'_>, path: PathBuf) -> PyResult<Log> {
    if !path.exists() {
        return Err(InvalidInputError::new_err(format!(
            "{}: no such file",
            path.display()
        )));
    }
    let data = py
        .detach(|| host_data::recording::read_recording(&path))
        .map_err(|e| LogError::new_err(e.to_string()))?;
    use host_data::recording::{SessionInfo, topic};
    // The typed reader checks the channel's schema and every field.
    let session = data
        .decode::<SessionInfo>(topic::SESSION)
        .map_err(|e| LogError::new_err(e.to_string()))?
        .into_iter()
        .next()
        .map(|(_, s)| serde_json::to_value(s))
        .transpose()
        .map_err(|e| LogError::new_err(e.to_string()))?;
    let mut channels = BTreeMap::new();
    for (topic, series) in data.channels {
        let ch = LogChannel {
            topic: topic.clone(),
            schema: series.schema_name,
            messages: series.messages,
        };
        channels.insert(topic, Py::new(py, ch)?);
    }
    Ok(Log {
        channels,
        truncated: data.truncated,
        session,
    })
}
