//! A scripting client of the board daemon (the real board or the simulation).

use crate::{CtbotError, InvalidInputError};
use protocol::client::{Client, ClientError, ClientOptions};
use protocol::{N_AXES, Role, Status, Units};
use pyo3::create_exception;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::Mutex;
use std::time::Duration;

create_exception!(
    ctbot,
    LinkError,
    CtbotError,
    "The board refused a request, or the connection failed."
);

fn link_err(e: ClientError) -> PyErr {
    LinkError::new_err(e.to_string())
}

/// An authenticated session with the board daemon.
///
/// Commands that change state (arm, disarm, reset_fault, home) wait for the board's
/// answer and raise `LinkError` with the board's reason when refused. The board disables
/// the drives when neither setpoints nor heartbeats arrive within its communication
/// timeout (50 ms by default), so a script that pauses must call `heartbeat()`.
#[pyclass(module = "ctbot")]
pub struct Controller {
    client: Mutex<Option<Client>>,
}

fn status_dict<'py>(py: Python<'py>, s: &Status) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("board_time_ns", s.board_time_ns)?;
    d.set_item("state", format!("{:?}", s.state))?;
    d.set_item("fault", format!("{:?}", s.fault))?;
    d.set_item("fault_axis", (s.fault_axis != 0xFF).then_some(s.fault_axis))?;
    d.set_item("fault_value", s.fault_value)?;
    d.set_item("enabled_mask", s.enabled_mask)?;
    d.set_item("homed_mask", s.homed_mask)?;
    d.set_item("limit_switches", s.limit_switches)?;
    d.set_item("estop", s.estop)?;
    d.set_item("outputs_enabled", s.outputs_enabled)?;
    d.set_item("lease_held", s.lease_held)?;
    d.set_item("last_setpoint_seq", s.last_setpoint_seq)?;
    d.set_item("encoder_resets", s.encoder_resets)?;
    d.set_item("position", s.position.to_vec())?;
    d.set_item("setpoint", s.setpoint.to_vec())?;
    d.set_item("target", s.target.to_vec())?;
    d.set_item("pwm", s.pwm.to_vec())?;
    d.set_item("current", s.current.to_vec())?;
    d.set_item("aux", s.aux.to_vec())?;
    d.set_item("timing", format!("{:?}", s.timing))?;
    Ok(d)
}

impl Controller {
    fn with<T>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&mut Client) -> Result<T, ClientError> + Send,
    ) -> PyResult<T>
    where
        T: Send,
    {
        let mut guard = self
            .client
            .lock()
            .map_err(|_| LinkError::new_err("client lock poisoned"))?;
        let c = guard
            .as_mut()
            .ok_or_else(|| LinkError::new_err("the connection is closed"))?;
        py.detach(|| f(c)).map_err(link_err)
    }
}

#[pymethods]
impl Controller {
    /// Connects to `address` ("host:port"), performs the version handshake and
    /// authenticates with the pre-shared `key` (at least 32 bytes: raw bytes, or a str
    /// of hex digits as in the daemon's key file); every frame after that is
    /// authenticated. `role` is "commander" (asks for the single command lease) or
    /// "observer".
    #[new]
    #[pyo3(signature = (address, key, role = "commander", status_rate_hz = 250, timeout = 2.0))]
    fn new(
        py: Python<'_>,
        address: &str,
        key: &Bound<'_, PyAny>,
        role: &str,
        status_rate_hz: u16,
        timeout: f64,
    ) -> PyResult<Self> {
        let key: Vec<u8> = if let Ok(s) = key.extract::<String>() {
            protocol::auth::key_from_hex(&s, "key")
                .map_err(|e| InvalidInputError::new_err(e.to_string()))?
        } else {
            key.extract::<Vec<u8>>()
                .map_err(|_| InvalidInputError::new_err("key must be bytes or str"))?
        };
        let role = match role {
            "commander" => Role::Commander,
            "observer" => Role::Observer,
            other => {
                return Err(InvalidInputError::new_err(format!(
                    "role must be 'commander' or 'observer', got '{other}'"
                )));
            }
        };
        if !(timeout.is_finite() && timeout > 0.0) {
            return Err(InvalidInputError::new_err(
                "timeout must be a positive number of seconds",
            ));
        }
        let opts = ClientOptions {
            role,
            status_rate_hz,
            timeout: Duration::from_secs_f64(timeout),
        };
        let addr = address.to_string();
        let client = py
            .detach(|| Client::connect(addr.as_str(), &key, opts))
            .map_err(link_err)?;
        Ok(Self {
            client: Mutex::new(Some(client)),
        })
    }

    /// The role granted: "commander" or "observer" (another client holds the lease).
    #[getter]
    fn role(&self) -> PyResult<&'static str> {
        let g = self
            .client
            .lock()
            .map_err(|_| LinkError::new_err("client lock poisoned"))?;
        Ok(match g.as_ref().map(|c| c.role()) {
            Some(Role::Commander) => "commander",
            Some(Role::Observer) => "observer",
            None => "closed",
        })
    }

    /// Disabled -> Enabled: the drives hold the measured position.
    fn arm(&self, py: Python<'_>) -> PyResult<()> {
        self.with(py, |c| c.arm())
    }

    /// Disables the drives.
    fn disarm(&self, py: Python<'_>) -> PyResult<()> {
        self.with(py, |c| c.disarm())
    }

    /// Clears a latched fault (-> Disabled).
    fn reset_fault(&self, py: Python<'_>) -> PyResult<()> {
        self.with(py, |c| c.reset_fault())
    }

    /// Starts homing on the axes of `axis_mask` (bit i = axis i).
    #[pyo3(signature = (axis_mask = 0x7F))]
    fn home(&self, py: Python<'_>, axis_mask: u8) -> PyResult<()> {
        self.with(py, |c| c.home(axis_mask))
    }

    /// Keeps the communication watchdog alive without moving.
    fn heartbeat(&self, py: Python<'_>) -> PyResult<()> {
        self.with(py, |c| c.heartbeat())
    }

    /// Sends motor-count setpoints for the 8 axes; returns the setpoint sequence number.
    fn send_counts(&self, py: Python<'_>, counts: Vec<i64>) -> PyResult<u32> {
        let c: [i64; N_AXES] = counts.try_into().map_err(|v: Vec<i64>| {
            InvalidInputError::new_err(format!("counts must have {N_AXES} values, got {}", v.len()))
        })?;
        self.with(py, move |cl| cl.send_counts(c))
    }

    /// Sends joint setpoints q1..q7 (m, rad); the board converts them with its mixing
    /// matrix and checks its soft limits, its joint limits and its step limit (move in
    /// small steps, e.g. one setpoint every few ms). Returns the setpoint sequence
    /// number.
    fn send_joints(&self, py: Python<'_>, q: &Bound<'_, PyAny>) -> PyResult<u32> {
        let q = crate::joint_vector(q, "q")?;
        let mut v = [0.0; N_AXES];
        v[..7].copy_from_slice(q.as_slice());
        self.with(py, move |cl| cl.send_setpoints(Units::Joint, 0x7F, v))
    }

    /// Waits for the next status frame and returns it as a dict.
    fn status<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.with(py, |c| c.recv_status())?;
        status_dict(py, &s)
    }

    /// Closes the connection (a commander's drives are disabled by the board).
    fn close(&self) -> PyResult<()> {
        let mut g = self
            .client
            .lock()
            .map_err(|_| LinkError::new_err("client lock poisoned"))?;
        if let Some(c) = g.take() {
            c.close();
        }
        Ok(())
    }

    fn __enter__(slf: Py<Self>) -> Py<Self> {
        slf
    }

    fn __exit__(
        &self,
        _a: Option<Bound<'_, PyAny>>,
        _b: Option<Bound<'_, PyAny>>,
        _c: Option<Bound<'_, PyAny>>,
    ) -> PyResult<bool> {
        self.close()?;
        Ok(false)
    }
}
