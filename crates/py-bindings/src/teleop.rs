//! The host's teleoperation step for analysis (`ctbot.TeleopStep`): the 400 Hz loop's law
//! (damped least squares or the constrained QP, the command frames, the pivot, the
//! insertion lock) with the collision scene as its gate, one cycle per call.
//!
//! The options are the host configuration's `[motion]` section (and `[limits]`), read by
//! the host's own configuration parser (the `host-data` crate) and resolved as the host
//! resolves it: a Python keyword is a TOML key, a dict a table, and every refusal names
//! the key path.

use crate::scene::Scene;
use crate::{Model, invalid, joint_vector, option_error, read_vec, vec_array};
use host_data::config::{MotionSettings, motion_settings, parse_config};
use kinematics::{JointVector, RobotModel};
use numpy::PyArray1;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use teleop_core::gate::SceneGate;
use teleop_core::qp::QpLevel;
use teleop_core::teleop::{CycleInput, Teleop, TeleopParams};

/// A Python option value as a TOML value (`key` names it in errors).
fn toml_value(py: Python<'_>, obj: &Bound<'_, PyAny>, key: &str) -> PyResult<toml::Value> {
    if obj.is_instance_of::<PyBool>() {
        return Ok(toml::Value::Boolean(obj.extract()?));
    }
    if obj.is_instance_of::<PyInt>() {
        let v: i64 = obj
            .extract()
            .map_err(|_| option_error(py, format!("{key}: integer out of range")))?;
        return Ok(toml::Value::Integer(v));
    }
    if obj.is_instance_of::<PyFloat>() {
        return Ok(toml::Value::Float(obj.extract()?));
    }
    if obj.is_instance_of::<PyString>() {
        return Ok(toml::Value::String(obj.extract()?));
    }
    if let Ok(d) = obj.cast::<PyDict>() {
        return Ok(toml::Value::Table(toml_table(py, d, key)?));
    }
    // numpy arrays and scalars give their Python values.
    if obj.hasattr("tolist")? {
        return toml_value(py, &obj.call_method0("tolist")?, key);
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let mut out = Vec::new();
        for (i, v) in obj.try_iter()?.enumerate() {
            out.push(toml_value(py, &v?, &format!("{key}[{i}]"))?);
        }
        return Ok(toml::Value::Array(out));
    }
    Err(option_error(
        py,
        format!(
            "{key}: expected a number, a bool, a string, a list or a dict, got {}",
            obj.get_type().name()?
        ),
    ))
}

/// A Python dict of options as a TOML table below `prefix`.
fn toml_table(py: Python<'_>, d: &Bound<'_, PyDict>, prefix: &str) -> PyResult<toml::Table> {
    let mut t = toml::Table::new();
    for (k, v) in d.iter() {
        let k: String = k
            .extract()
            .map_err(|_| option_error(py, format!("{prefix}: option names must be strings")))?;
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        t.insert(k, toml_value(py, &v, &key)?);
    }
    Ok(t)
}

/// The host settings for `[motion]` = `motion` and `[limits]` = `limits`, parsed and
/// validated as the host parses its file, resolved by `host_data::config::motion_settings`;
/// the patient frame is the scene's.
fn resolve(
    py: Python<'_>,
    scene: &collision::Scene,
    motion: Option<&Bound<'_, PyDict>>,
    limits: Option<&Bound<'_, PyDict>>,
) -> PyResult<(MotionSettings, String)> {
    let mut doc = toml::Table::new();
    if let Some(m) = motion {
        doc.insert("motion".into(), toml_table(py, m, "motion")?.into());
    }
    if let Some(l) = limits {
        doc.insert("limits".into(), toml_table(py, l, "limits")?.into());
    }
    let text = toml::to_string(&doc).map_err(|e| option_error(py, e.to_string()))?;
    let mut cfg = parse_config(&text, &[], "").map_err(|e| option_error(py, e.to_string()))?;
    cfg.scene.scene.base = scene.config().base;
    let settings = motion_settings(&cfg).map_err(|e| option_error(py, e.to_string()))?;
    let motion = toml::to_string(&cfg.motion).map_err(|e| option_error(py, e.to_string()))?;
    Ok((settings, motion))
}

fn level_name(l: QpLevel) -> &'static str {
    match l {
        QpLevel::Idle => "idle",
        QpLevel::Full => "full",
        QpLevel::Relaxed => "relaxed",
        QpLevel::Held => "held",
    }
}

/// What one cycle of a [`TeleopStep`] commanded.
#[pyclass(module = "ctbot", frozen, get_all)]
pub struct TeleopStepResult {
    /// The commanded configuration (7,) after the cycle (m / rad).
    q: Py<PyArray1<f64>>,
    /// The joint velocities (7,) of the cycle: (q - q_before) / dt.
    qdot: Py<PyArray1<f64>>,
    /// The loop status: "following", "idle", "decelerate_for_collision",
    /// "halt_for_collision", "slide_along_obstacle", "decelerate_for_singularity",
    /// "halt_for_singularity", "joint_bound" or "insertion_locked".
    status: String,
    /// The constraint that bound the motion: "none", "obstacle <part> - <other>",
    /// "joint limit q<i>", "acceleration q<i>", "speed q<i>", "insertion lock",
    /// "singularity" or "infeasible".
    constraint: String,
    /// The fraction of the commanded motion executed (0..1).
    scale: f64,
    /// Clearance (m) of the commanded configuration to the scene.
    clearance: f64,
    /// Condition number of the frame-6 Jacobian at the commanded configuration.
    condition: f64,
    /// The gate refused this cycle's candidate (the command held).
    gate_refused: bool,
    /// The QP's level: "idle" (nothing solved), "full", "relaxed" or "held"; None with
    /// the dls solver.
    level: Option<&'static str>,
    /// QP solves this cycle (0, 1 or 2).
    solves: u32,
    /// Interior-point iterations over those solves.
    iterations: u32,
    /// Near pairs that got a collision velocity damper.
    dampers: u32,
}

#[pymethods]
impl TeleopStepResult {
    fn __repr__(&self) -> String {
        format!(
            "TeleopStepResult(status={:?}, scale={:.3}, clearance={:.4}, level={}, iterations={}, dampers={})",
            self.status,
            self.scale,
            self.clearance,
            self.level.map_or("None".into(), |l| format!("{l:?}")),
            self.iterations,
            self.dampers
        )
    }
}

/// The host's teleoperation step on a collision scene, one 400 Hz cycle per `step`.
#[pyclass(module = "ctbot", unsendable)]
pub struct TeleopStep {
    model: RobotModel,
    teleop: Teleop,
    gate: SceneGate,
    params: TeleopParams,
    motion: String,
}

#[pymethods]
impl TeleopStep {
    /// A step on `scene` starting at `q` (7,) (default zeros; clamped to the joint limits).
    ///
    /// - model: the robot model (default the scene's; it must be the scene's).
    /// - dt: the cycle period (s), default 1/400.
    /// - limits: the host configuration's `[limits]` table as a dict (speeds, the
    ///   collision scaling of the dls step, the gate's `collision.margin_m`).
    /// - every other keyword is a key of the `[motion]` table: `solver` ("dls" or "qp",
    ///   default "qp" here), `frame` ("base", "tool", "patient"), `pivot`,
    ///   `pivot_offset_m`, and `qp` (a dict: the `[motion.qp]` weights, distances and
    ///   limits). Defaults are the host's (docs/TELEOP.md).
    ///
    /// Raises OptionError (a ValueError) naming the key of a refused option.
    #[new]
    #[pyo3(signature = (scene, q = None, *, model = None, dt = None, limits = None, **motion))]
    fn new(
        py: Python<'_>,
        scene: &Scene,
        q: Option<&Bound<'_, PyAny>>,
        model: Option<&Model>,
        dt: Option<f64>,
        limits: Option<&Bound<'_, PyDict>>,
        motion: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let scene_model = scene.inner.robot().model;
        let model = match model {
            Some(m) if m.inner.params() != scene_model.params() => {
                return Err(invalid(
                    "model must be the scene's robot model (scene.model)",
                ));
            }
            Some(m) => m.inner,
            None => scene_model,
        };
        let motion_opts = PyDict::new(py);
        motion_opts.set_item("solver", "qp")?;
        if let Some(m) = motion {
            motion_opts.update(m.as_mapping())?;
        }
        let (settings, motion_toml) = resolve(py, &scene.inner, Some(&motion_opts), limits)?;
        let mut params = settings.teleop;
        if let Some(dt) = dt {
            if !(dt.is_finite() && dt > 0.0) {
                return Err(option_error(py, format!("dt: must be > 0, got {dt}")));
            }
            params.dt = dt;
        }
        let q = match q {
            Some(q) => joint_vector(q, "q")?,
            None => JointVector::zeros(),
        };
        Ok(Self {
            model,
            teleop: Teleop::new(model, params, q),
            gate: SceneGate::new(scene.inner.clone(), settings.margin),
            params,
            motion: motion_toml,
        })
    }

    /// One cycle: `twist` (6,) `[vx vy vz wx wy wz]` (m/s, rad/s, in the command frame,
    /// times `gamma` in (0, 1], clamped to the speed limits), `insert_steps` insertion
    /// key steps (+ insert, - retract), `enabled` False as with the deadman released.
    /// With `q`, the loop is first re-seeded there (the target becomes its pose).
    #[pyo3(signature = (twist, *, q = None, gamma = 1.0, insert_steps = 0, enabled = true))]
    fn step(
        &mut self,
        py: Python<'_>,
        twist: &Bound<'_, PyAny>,
        q: Option<&Bound<'_, PyAny>>,
        gamma: f64,
        insert_steps: i32,
        enabled: bool,
    ) -> PyResult<TeleopStepResult> {
        let t = read_vec(twist, "twist", 6)?;
        if !(gamma.is_finite() && gamma > 0.0 && gamma <= 1.0) {
            return Err(invalid(format!("gamma must be in (0, 1], got {gamma}")));
        }
        if let Some(q) = q {
            let q = joint_vector(q, "q")?;
            self.teleop.reseed(&q);
        }
        let before = *self.teleop.q();
        let refusals = self.teleop.gate_refusals();
        let solved: u64 = self.teleop.qp().map_or(0, |s| s.levels.iter().sum());
        let input = CycleInput {
            twist: [t[0], t[1], t[2], t[3], t[4], t[5]],
            gamma,
            insert_steps,
            enabled,
        };
        let out = self.teleop.cycle(&input, &mut self.gate);
        let (level, solves) = match self.teleop.qp() {
            Some(s) if s.levels.iter().sum::<u64>() > solved => (Some(s.last.level), s.last),
            Some(_) => (Some(QpLevel::Idle), Default::default()),
            None => (None, Default::default()),
        };
        let qdot = (out.q - before) / self.params.dt;
        Ok(TeleopStepResult {
            q: vec_array(py, out.q.as_slice()).unbind(),
            qdot: vec_array(py, qdot.as_slice()).unbind(),
            status: out.status.label().to_lowercase(),
            constraint: out.constraint.display(self.gate.scene()).to_string(),
            scale: out.scale,
            clearance: out.clearance.distance,
            condition: out.condition,
            gate_refused: self.teleop.gate_refusals() > refusals,
            level: level.map(level_name),
            solves: solves.solves,
            iterations: solves.iterations,
            dampers: solves.dampers,
        })
    }

    /// Re-seeds the loop at `q` (7,): the target becomes its pose, the QP starts from
    /// rest, the pivot (in pivot mode) is fixed anew.
    fn reset(&mut self, q: &Bound<'_, PyAny>) -> PyResult<()> {
        let q = joint_vector(q, "q")?;
        self.teleop.reseed(&q);
        Ok(())
    }

    /// The commanded configuration (7,).
    #[getter]
    fn q<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        vec_array(py, self.teleop.q().as_slice())
    }

    /// The solver: "dls" or "qp".
    #[getter]
    fn solver(&self) -> &'static str {
        if self.teleop.qp().is_some() {
            "qp"
        } else {
            "dls"
        }
    }

    /// The cycle period (s).
    #[getter]
    fn dt(&self) -> f64 {
        self.params.dt
    }

    /// The gate's margin (m): a configuration closer than this is never commanded.
    #[getter]
    fn margin(&self) -> f64 {
        self.gate.margin()
    }

    /// Candidates the gate refused so far.
    #[getter]
    fn gate_refusals(&self) -> u64 {
        self.teleop.gate_refusals()
    }

    /// QP cycles per level so far, {"full", "relaxed", "held"} (empty with dls).
    #[getter]
    fn levels<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        if let Some(s) = self.teleop.qp() {
            d.set_item("full", s.levels[0])?;
            d.set_item("relaxed", s.levels[1])?;
            d.set_item("held", s.levels[2])?;
        }
        Ok(d)
    }

    /// The pivot point (3,) in the robot's base frame (m), in pivot mode, else None.
    #[getter]
    fn pivot<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        self.teleop.pivot().map(|p| vec_array(py, p.as_slice()))
    }

    /// The resolved `[motion]` table as TOML text (every key, defaults filled in).
    fn options_toml(&self) -> String {
        self.motion.clone()
    }

    /// The robot model the step uses.
    #[getter]
    fn model(&self) -> Model {
        Model { inner: self.model }
    }

    fn __repr__(&self) -> String {
        format!(
            "TeleopStep(solver={:?}, gate_refusals={})",
            self.solver(),
            self.teleop.gate_refusals()
        )
    }
}

/// Registers the classes and the exception.
pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<TeleopStep>()?;
    m.add_class::<TeleopStepResult>()?;
    Ok(())
}
