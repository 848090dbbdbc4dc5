//! The `ctbot` Python module: a thin layer over the project's Rust libraries.
//!
//! numpy in, numpy out, float64, SI units. Every error is a subclass of
//! `ctbot.CtbotError` carrying the Rust message; bad shapes, dtypes and non-finite
//! inputs raise `ctbot.InvalidInputError` before anything is computed.

use kinematics::ik::{self, IkError, IkOptions, SolveOptions, Target, TaskFrame};
use kinematics::{JacobianPoint, JointVector, Pose, RobotModel, Vector3, mixing};
use numpy::ndarray::{Array2, Array3};
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use rayon::prelude::*;

create_exception!(
    ctbot,
    CtbotError,
    PyException,
    "Base class of every error raised by ctbot."
);
create_exception!(
    ctbot,
    InvalidInputError,
    CtbotError,
    "An argument has the wrong shape, dtype or a non-finite value."
);
create_exception!(
    ctbot,
    ModelError,
    CtbotError,
    "A robot model or configuration file was refused."
);

create_exception!(
    ctbot,
    LogError,
    CtbotError,
    "A session recording could not be read, or a field is not numeric."
);

mod controller;
mod experiments;
mod imaging;
mod log;
mod scene;
mod teleop;
mod workspace;

fn invalid(msg: impl Into<String>) -> PyErr {
    InvalidInputError::new_err(msg.into())
}

static OPTION_ERROR: pyo3::sync::PyOnceLock<Py<pyo3::types::PyType>> =
    pyo3::sync::PyOnceLock::new();

/// `ctbot.OptionError`: a refused option (unknown, not applicable or out of range; the
/// message names it, with its key path for the configuration's options); both an
/// `InvalidInputError` and a `ValueError`.
pub(crate) fn option_error_type(py: Python<'_>) -> PyResult<Bound<'_, pyo3::types::PyType>> {
    OPTION_ERROR
        .get_or_try_init(py, || -> PyResult<Py<pyo3::types::PyType>> {
            let bases = pyo3::types::PyTuple::new(
                py,
                [
                    py.get_type::<InvalidInputError>().into_any(),
                    py.get_type::<pyo3::exceptions::PyValueError>().into_any(),
                ],
            )?;
            let attrs = pyo3::types::PyDict::new(py);
            attrs.set_item("__module__", "ctbot")?;
            attrs.set_item(
                "__doc__",
                "An option was refused (unknown, not applicable or out of range); the \
                 message names it (its key path for the configuration's options, e.g. \
                 motion.qp.damping).",
            )?;
            let t = py
                .import("builtins")?
                .getattr("type")?
                .call1(("OptionError", bases, attrs))?;
            Ok(t.cast_into::<pyo3::types::PyType>()?.unbind())
        })
        .map(|t| t.bind(py).clone())
}

/// An `OptionError` with `msg` on one line.
pub(crate) fn option_error(py: Python<'_>, msg: impl Into<String>) -> PyErr {
    let msg: String = msg.into();
    match option_error_type(py) {
        Ok(t) => PyErr::from_type(t, msg.trim_end().replace('\n', " ")),
        Err(e) => e,
    }
}

/// Reads `obj` as a float64 array of `n` finite values (a numpy array or a sequence).
fn read_vec(obj: &Bound<'_, PyAny>, name: &str, n: usize) -> PyResult<[f64; 7]> {
    let mut out = [0.0; 7];
    if let Ok(arr) = obj.cast::<PyArray1<f64>>() {
        if arr.len() != n {
            return Err(invalid(format!(
                "{name} must have {n} values, got {}",
                arr.len()
            )));
        }
        // SAFETY: the GIL is held and no Python code runs while the values are copied
        // out, so nothing can mutate or free the buffer meanwhile (numpy's borrow
        // tracking would only add cost here). A non-contiguous array takes the view path.
        match unsafe { arr.as_slice() } {
            Ok(sl) => out[..n].copy_from_slice(sl),
            Err(_) => {
                let ro = arr.readonly();
                for (o, v) in out.iter_mut().zip(ro.as_array().iter()) {
                    *o = *v;
                }
            }
        }
    } else if let Ok(arr) = obj.cast::<PyArrayDyn<f64>>() {
        return Err(invalid(format!(
            "{name} must be 1-D with {n} values, got shape {:?}",
            arr.shape()
        )));
    } else if let Ok(arr) = obj.cast::<numpy::PyUntypedArray>() {
        return Err(invalid(format!(
            "{name} must be float64, got dtype {}",
            arr.dtype()
        )));
    } else {
        let v: Vec<f64> = obj.extract().map_err(|_| {
            invalid(format!(
                "{name} must be a float64 array or a sequence of {n} numbers"
            ))
        })?;
        if v.len() != n {
            return Err(invalid(format!(
                "{name} must have {n} values, got {}",
                v.len()
            )));
        }
        out[..n].copy_from_slice(&v);
    }
    if let Some(i) = out[..n].iter().position(|v| !v.is_finite()) {
        return Err(invalid(format!("{name}[{i}] is not finite ({})", out[i])));
    }
    Ok(out)
}

fn not_array(obj: &Bound<'_, PyAny>, name: &str, what: &str) -> PyErr {
    match obj.cast::<numpy::PyUntypedArray>() {
        Ok(a) => invalid(format!(
            "{name} must be a {what} float64 array, got dtype {} with shape {:?}",
            a.dtype(),
            a.shape()
        )),
        Err(_) => invalid(format!("{name} must be a {what} float64 numpy array")),
    }
}

/// Reads a (N, cols) float64 array of finite values into a row-major vector.
fn read_rows(obj: &Bound<'_, PyAny>, name: &str, cols: usize) -> PyResult<(usize, Vec<f64>)> {
    let what = format!("(N, {cols})");
    let arr = obj
        .cast::<PyArray2<f64>>()
        .map_err(|_| not_array(obj, name, &what))?;
    let ro = arr.readonly();
    let view = ro.as_array();
    if view.ncols() != cols {
        return Err(invalid(format!(
            "{name} must have shape (N, {cols}), got {:?}",
            view.shape()
        )));
    }
    let v: Vec<f64> = view.iter().copied().collect();
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(invalid(format!(
            "{name}[{}, {}] is not finite",
            i / cols,
            i % cols
        )));
    }
    Ok((view.nrows(), v))
}

/// Reads a 1-D float64 array (or a sequence of numbers) of finite values.
fn read_f64s(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<f64>> {
    let v: Vec<f64> = if let Ok(arr) = obj.cast::<PyArray1<f64>>() {
        arr.readonly().as_array().iter().copied().collect()
    } else if obj.cast::<numpy::PyUntypedArray>().is_ok() {
        return Err(not_array(obj, name, "1-D"));
    } else {
        obj.extract()
            .map_err(|_| invalid(format!("{name} must be a 1-D float64 array")))?
    };
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(invalid(format!("{name}[{i}] is not finite")));
    }
    Ok(v)
}

fn joint_vector(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<JointVector> {
    Ok(JointVector::from_column_slice(&read_vec(obj, name, 7)?))
}

fn vector3(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vector3> {
    let v = read_vec(obj, name, 3)?;
    Ok(Vector3::new(v[0], v[1], v[2]))
}

/// Reads a (4, 4) float64 homogeneous transform with an orthonormal rotation.
fn read_pose(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Pose> {
    let arr = obj
        .cast::<PyArray2<f64>>()
        .map_err(|_| invalid(format!("{name} must be a (4, 4) float64 array")))?;
    let ro = arr.readonly();
    let a = ro.as_array();
    if a.shape() != [4, 4] {
        return Err(invalid(format!(
            "{name} must have shape (4, 4), got {:?}",
            a.shape()
        )));
    }
    if a.iter().any(|v| !v.is_finite()) {
        return Err(invalid(format!("{name} has non-finite values")));
    }
    let r = kinematics::Matrix3::from_fn(|i, j| a[[i, j]]);
    if (r.transpose() * r - kinematics::Matrix3::identity()).norm() > 1e-6 {
        return Err(invalid(format!(
            "{name}: the rotation part is not orthonormal"
        )));
    }
    Ok(Pose::from_parts(
        Vector3::new(a[[0, 3]], a[[1, 3]], a[[2, 3]]).into(),
        kinematics::Rotation3::from_matrix_unchecked(r),
    ))
}

fn write_pose(p: &Pose, out: &mut [f64]) {
    let r = p.rotation.matrix();
    let t = p.translation.vector;
    for i in 0..3 {
        out[i * 4] = r[(i, 0)];
        out[i * 4 + 1] = r[(i, 1)];
        out[i * 4 + 2] = r[(i, 2)];
        out[i * 4 + 3] = t[i];
    }
    out[12..16].copy_from_slice(&[0.0, 0.0, 0.0, 1.0]);
}

fn pose_array<'py>(py: Python<'py>, p: &Pose) -> Bound<'py, PyArray2<f64>> {
    // SAFETY: a fresh C-contiguous (4, 4) array that no one else sees yet; every element
    // is written before it is returned.
    unsafe {
        let arr = PyArray2::<f64>::new(py, [4, 4], false);
        if let Ok(out) = arr.as_slice_mut() {
            write_pose(p, out);
        }
        arr
    }
}

/// Writes `p` into a caller's (4, 4) float64 C-contiguous array.
fn write_pose_into(p: &Pose, out: &Bound<'_, PyAny>) -> PyResult<()> {
    let arr = out
        .cast::<PyArray2<f64>>()
        .map_err(|_| invalid("out must be a (4, 4) float64 array"))?;
    if arr.shape() != [4, 4] {
        return Err(invalid(format!(
            "out must have shape (4, 4), got {:?}",
            arr.shape()
        )));
    }
    let mut rw = arr
        .try_readwrite()
        .map_err(|_| invalid("out is not writeable"))?;
    let sl = rw
        .as_slice_mut()
        .map_err(|_| invalid("out must be C-contiguous"))?;
    write_pose(p, sl);
    Ok(())
}

fn vec_array<'py>(py: Python<'py>, v: &[f64]) -> Bound<'py, PyArray1<f64>> {
    PyArray1::from_slice(py, v)
}

/// Result of an inverse-kinematics solve.
#[pyclass(module = "ctbot", frozen, get_all)]
struct IkResult {
    /// Joint configuration (7,) — the solution, or the best found on failure.
    q: Py<PyArray1<f64>>,
    /// True when the tolerances were met.
    success: bool,
    /// "converged", "not_converged", "joint_limit" or "singular".
    status: String,
    /// Remaining position error (m).
    position_error: f64,
    /// Remaining orientation / needle-axis error (rad).
    orientation_error: f64,
    /// Iterations used (all attempts).
    iterations: u32,
    /// Random restarts used.
    restarts: u32,
    /// Joint (0-based) that stopped a "joint_limit" failure, else None.
    limit_joint: Option<usize>,
    /// Human-readable description of the outcome.
    message: String,
}

#[pymethods]
impl IkResult {
    fn __repr__(&self) -> String {
        format!(
            "IkResult(status={:?}, position_error={:.3e}, orientation_error={:.3e}, iterations={}, restarts={})",
            self.status,
            self.position_error,
            self.orientation_error,
            self.iterations,
            self.restarts
        )
    }
}

fn ik_result(py: Python<'_>, r: Result<ik::IkSolution, IkError>) -> PyResult<IkResult> {
    let q = |v: &JointVector| vec_array(py, v.as_slice()).unbind();
    Ok(match r {
        Ok(s) => IkResult {
            q: q(&s.q),
            success: true,
            status: "converged".into(),
            position_error: s.position_error,
            orientation_error: s.orientation_error,
            iterations: s.iterations,
            restarts: s.restarts,
            limit_joint: None,
            message: "converged".into(),
        },
        Err(e @ IkError::InvalidInput(_)) => return Err(invalid(e.to_string())),
        Err(e) => {
            let message = e.to_string();
            let (status, best, pe, oe, it, lj) = match e {
                IkError::NotConverged {
                    best,
                    position_error,
                    orientation_error,
                    iterations,
                } => (
                    "not_converged",
                    best,
                    position_error,
                    orientation_error,
                    iterations,
                    None,
                ),
                IkError::JointLimit {
                    joint,
                    best,
                    position_error,
                    orientation_error,
                } => (
                    "joint_limit",
                    best,
                    position_error,
                    orientation_error,
                    0,
                    Some(joint),
                ),
                IkError::Singular { best, .. } => ("singular", best, f64::NAN, f64::NAN, 0, None),
                IkError::InvalidInput(_) => unreachable!("handled above"),
            };
            IkResult {
                q: q(&best),
                success: false,
                status: status.into(),
                position_error: pe,
                orientation_error: oe,
                iterations: it,
                restarts: 0,
                limit_joint: lj,
                message,
            }
        }
    })
}

/// The robot's kinematic model (modified DH, mixing matrix, drives, joint limits).
#[pyclass(module = "ctbot", frozen)]
struct Model {
    inner: RobotModel,
}

impl Model {
    /// Reads a 7-vector argument, applies a linear map of the model, returns an array.
    fn map7<'py>(
        &self,
        py: Python<'py>,
        v: &Bound<'py, PyAny>,
        name: &str,
        f: fn(&RobotModel, &JointVector) -> JointVector,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let v = joint_vector(v, name)?;
        Ok(vec_array(py, f(&self.inner, &v).as_slice()))
    }
}

fn solve_options(
    tol_position: f64,
    tol_orientation: f64,
    max_iterations: u32,
    max_restarts: u32,
    rng_seed: u64,
) -> PyResult<SolveOptions> {
    if !(tol_position > 0.0 && tol_orientation > 0.0) {
        return Err(invalid("tolerances must be positive"));
    }
    Ok(SolveOptions {
        tol_position,
        tol_orientation,
        max_iterations,
        max_restarts,
        seed: rng_seed,
        ..SolveOptions::default()
    })
}

#[pymethods]
impl Model {
    /// The paper's robot (Tables I and II, Maxon RE + 479:1 + E4T drives, default limits).
    #[new]
    fn new() -> Self {
        Self {
            inner: RobotModel::paper(),
        }
    }

    /// Lower joint limits (7,) in m / rad.
    #[getter]
    fn lower<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        vec_array(py, self.inner.lower_limits().as_slice())
    }

    /// Upper joint limits (7,) in m / rad.
    #[getter]
    fn upper<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        vec_array(py, self.inner.upper_limits().as_slice())
    }

    /// Joint types, "revolute" or "prismatic", q1..q7.
    #[getter]
    fn joint_types(&self) -> Vec<&'static str> {
        (0..7)
            .map(|i| match self.inner.joint(i).kind {
                kinematics::JointKind::Revolute => "revolute",
                kinematics::JointKind::Prismatic => "prismatic",
            })
            .collect()
    }

    /// Modified-DH rows (8, 4): a, alpha, d, theta (offsets for joint rows; row 8 is the tool).
    #[getter]
    fn dh<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let p = self.inner.params();
        let mut a = Array2::zeros((8, 4));
        for i in 0..8 {
            let r = if i < 7 { p.joints[i].dh } else { p.tool };
            a[[i, 0]] = r.a;
            a[[i, 1]] = r.alpha;
            a[[i, 2]] = r.d;
            a[[i, 3]] = r.theta;
        }
        PyArray2::from_owned_array(py, a)
    }

    /// Mixing matrix M (7, 7): q = M m.
    #[getter]
    fn mixing<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        PyArray2::from_owned_array(
            py,
            Array2::from_shape_fn((7, 7), |(i, j)| self.inner.mixing()[(i, j)]),
        )
    }

    /// Exact inverse of the mixing matrix (7, 7): m = M^-1 q.
    #[getter]
    fn mixing_inverse<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        PyArray2::from_owned_array(
            py,
            Array2::from_shape_fn((7, 7), |(i, j)| self.inner.mixing_inverse()[(i, j)]),
        )
    }

    /// Needle tip pose (4, 4) for configuration q (7,). With `out` (a (4, 4) float64
    /// C-contiguous array) the pose is written there and `out` is returned.
    #[pyo3(signature = (q, out = None))]
    fn fk<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
        out: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let q = joint_vector(q, "q")?;
        let p = kinematics::fk_tip(&self.inner, &q);
        match out {
            Some(o) => {
                write_pose_into(&p, &o)?;
                Ok(o)
            }
            None => Ok(pose_array(py, &p).into_any()),
        }
    }

    /// All eight frames (8, 4, 4): frames 1..7 of the joints and the needle tip.
    fn fk_all<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let q = joint_vector(q, "q")?;
        let frames = kinematics::fk_all(&self.inner, &q);
        let mut v = vec![0.0; 8 * 16];
        for (k, f) in frames.iter().enumerate() {
            write_pose(f, &mut v[k * 16..(k + 1) * 16]);
        }
        Ok(PyArray3::from_owned_array(
            py,
            Array3::from_shape_vec((8, 4, 4), v).map_err(|e| invalid(e.to_string()))?,
        ))
    }

    /// Tip poses (N, 4, 4) for configurations (N, 7), in parallel with the GIL released.
    fn fk_batch<'py>(
        &self,
        py: Python<'py>,
        qs: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let arr =
            qs.cast::<PyArray2<f64>>()
                .map_err(|_| match qs.cast::<numpy::PyUntypedArray>() {
                    Ok(a) => invalid(format!(
                        "qs must be a (N, 7) float64 array, got dtype {} with shape {:?}",
                        a.dtype(),
                        a.shape()
                    )),
                    Err(_) => invalid("qs must be a (N, 7) float64 numpy array"),
                })?;
        let ro = arr.readonly();
        let view = ro.as_array();
        if view.ncols() != 7 {
            return Err(invalid(format!(
                "qs must have shape (N, 7), got {:?}",
                view.shape()
            )));
        }
        let n = view.nrows();
        let owned;
        let input: &[f64] = match ro.as_slice() {
            Ok(s) => s,
            Err(_) => {
                owned = view.iter().copied().collect::<Vec<f64>>();
                &owned
            }
        };
        if let Some(i) = input.iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!("qs[{}, {}] is not finite", i / 7, i % 7)));
        }
        let model = self.inner;
        // SAFETY: a fresh C-contiguous (N, 4, 4) array that only this function sees until
        // it returns; every element is written (below, with the GIL released) first.
        let result = unsafe { PyArray3::<f64>::new(py, [n, 4, 4], false) };
        let out: &mut [f64] =
            unsafe { result.as_slice_mut() }.map_err(|e| invalid(e.to_string()))?;
        py.detach(|| {
            out.par_chunks_mut(16 * 512)
                .zip(input.par_chunks(7 * 512))
                .for_each(|(o, q)| {
                    for (oc, qc) in o.chunks_exact_mut(16).zip(q.chunks_exact(7)) {
                        write_pose(
                            &kinematics::fk_tip(&model, &JointVector::from_column_slice(qc)),
                            oc,
                        );
                    }
                });
        });
        Ok(result)
    }

    /// Geometric Jacobian (6, 7), rows [linear; angular] in the base frame, at the needle
    /// tip (point="tip") or at the origin of frame 6 (point="frame6").
    #[pyo3(signature = (q, point = "tip"))]
    fn jacobian<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
        point: &str,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let q = joint_vector(q, "q")?;
        let p = match point {
            "tip" => JacobianPoint::Tip,
            "frame6" => JacobianPoint::Frame6,
            other => {
                return Err(invalid(format!(
                    "point must be 'tip' or 'frame6', got '{other}'"
                )));
            }
        };
        let j = kinematics::jacobian(&self.inner, &q, p);
        Ok(PyArray2::from_owned_array(
            py,
            Array2::from_shape_fn((6, 7), |(r, c)| j[(r, c)]),
        ))
    }

    /// Joint positions or velocities (7,) from actuator angles or rates: q = M m.
    fn joints_from_actuators<'py>(
        &self,
        py: Python<'py>,
        m: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.map7(py, m, "m", mixing::joints_from_actuators)
    }

    /// Actuator angles or rates (7,) from joint positions or velocities: m = M^-1 q.
    fn actuators_from_joints<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.map7(py, q, "q", mixing::actuators_from_joints)
    }

    /// Actuator torques (7,) from joint efforts: tau_m = M^T tau_q.
    fn actuator_efforts<'py>(
        &self,
        py: Python<'py>,
        tau_q: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.map7(
            py,
            tau_q,
            "tau_q",
            mixing::actuator_efforts_from_joint_efforts,
        )
    }

    /// Joint efforts (7,) from actuator torques: tau_q = M^-T tau_m.
    fn joint_efforts<'py>(
        &self,
        py: Python<'py>,
        tau_m: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.map7(
            py,
            tau_m,
            "tau_m",
            mixing::joint_efforts_from_actuator_efforts,
        )
    }

    /// Motor encoder counts (7,) int64 that realise joint positions q.
    fn counts_from_joints<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let q = joint_vector(q, "q")?;
        let c = mixing::counts_from_joints(&self.inner, &q).map_err(|e| invalid(e.to_string()))?;
        Ok(PyArray1::from_slice(py, &c))
    }

    /// Joint positions (7,) from motor encoder counts (7 integers).
    fn joints_from_counts<'py>(
        &self,
        py: Python<'py>,
        counts: Vec<i64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let c: [i64; 7] = counts.try_into().map_err(|v: Vec<i64>| {
            invalid(format!("counts must have 7 values, got {}", v.len()))
        })?;
        Ok(vec_array(
            py,
            mixing::joints_from_counts(&self.inner, &c).as_slice(),
        ))
    }

    /// Degrees per encoder count at each gearbox output (7,).
    fn actuator_resolution_deg<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        vec_array(py, mixing::actuator_resolution_deg(&self.inner).as_slice())
    }

    /// Needle task IK: tip position (3,) and needle axis (3,), roll free.
    #[pyo3(signature = (tip, axis, seed = None, tol_position = 1e-7, tol_orientation = 1e-6, max_iterations = 60, max_restarts = 40, rng_seed = 0x5EED_C7B0))]
    #[allow(clippy::too_many_arguments)]
    fn ik_needle(
        &self,
        py: Python<'_>,
        tip: &Bound<'_, PyAny>,
        axis: &Bound<'_, PyAny>,
        seed: Option<&Bound<'_, PyAny>>,
        tol_position: f64,
        tol_orientation: f64,
        max_iterations: u32,
        max_restarts: u32,
        rng_seed: u64,
    ) -> PyResult<IkResult> {
        let t = Target::Needle {
            tip: vector3(tip, "tip")?,
            axis: vector3(axis, "axis")?,
        };
        let seed = match seed {
            Some(s) => joint_vector(s, "seed")?,
            None => JointVector::zeros(),
        };
        let o = solve_options(
            tol_position,
            tol_orientation,
            max_iterations,
            max_restarts,
            rng_seed,
        )?;
        ik_result(py, ik::solve(&self.inner, &seed, &t, &o))
    }

    /// Full-pose IK of the tip (frame="tip") or of frame 6 (frame="frame6"); pose (4, 4).
    #[pyo3(signature = (pose, frame = "tip", seed = None, tol_position = 1e-7, tol_orientation = 1e-6, max_iterations = 60, max_restarts = 40, rng_seed = 0x5EED_C7B0))]
    #[allow(clippy::too_many_arguments)]
    fn ik_pose(
        &self,
        py: Python<'_>,
        pose: &Bound<'_, PyAny>,
        frame: &str,
        seed: Option<&Bound<'_, PyAny>>,
        tol_position: f64,
        tol_orientation: f64,
        max_iterations: u32,
        max_restarts: u32,
        rng_seed: u64,
    ) -> PyResult<IkResult> {
        let frame = match frame {
            "tip" => TaskFrame::Tip,
            "frame6" => TaskFrame::Frame6,
            other => {
                return Err(invalid(format!(
                    "frame must be 'tip' or 'frame6', got '{other}'"
                )));
            }
        };
        let t = Target::Pose {
            frame,
            pose: read_pose(pose, "pose")?,
        };
        let seed = match seed {
            Some(s) => joint_vector(s, "seed")?,
            None => JointVector::zeros(),
        };
        let mut o = solve_options(
            tol_position,
            tol_orientation,
            max_iterations,
            max_restarts,
            rng_seed,
        )?;
        if frame == TaskFrame::Frame6 {
            o.ik = IkOptions {
                locked: 1 << 6,
                ..o.ik
            };
        }
        ik_result(py, ik::solve(&self.inner, &seed, &t, &o))
    }

    /// The robot as URDF text: the kinematic chain with joint, effort and velocity
    /// limits (links base_link, link1..link7, needle_tip) and, when `collision`, the
    /// collision crate's capsules of the default geometry for this model (a cylinder
    /// and two end spheres per part, in the frame of the link the part rides on).
    #[pyo3(signature = (name = "ctbot", collision = true))]
    fn urdf(&self, name: &str, collision: bool) -> PyResult<String> {
        let g = collision::RobotGeometry {
            model: *self.inner.params(),
            ..Default::default()
        };
        collision::robot::robot_urdf(&g, name, collision)
            .map_err(|e| ModelError::new_err(e.to_string()))
    }

    /// Loads the robot model from the host's TOML configuration (its `[robot]` section;
    /// the other sections are validated too, as `ctbot` does). Raises ModelError naming
    /// the bad key.
    #[staticmethod]
    fn from_toml(path: std::path::PathBuf) -> PyResult<Self> {
        let cfg = host_data::config::load_config(Some(&path), &[])
            .map_err(|e| ModelError::new_err(e.to_string()))?;
        let inner =
            RobotModel::new(cfg.robot).map_err(|e| ModelError::new_err(format!("robot: {e}")))?;
        Ok(Self { inner })
    }

    fn __repr__(&self) -> String {
        if *self.inner.params() == kinematics::ModelParams::PAPER {
            "Model(paper)".into()
        } else {
            "Model(custom)".into()
        }
    }
}

/// The native part of the `ctbot` package.
#[pymodule]
fn _ctbot(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Model>()?;
    m.add_class::<IkResult>()?;
    m.add("CtbotError", m.py().get_type::<CtbotError>())?;
    m.add("InvalidInputError", m.py().get_type::<InvalidInputError>())?;
    m.add("ModelError", m.py().get_type::<ModelError>())?;
    m.add("LogError", m.py().get_type::<LogError>())?;
    m.add_class::<log::Log>()?;
    m.add_class::<log::LogChannel>()?;
    m.add_function(wrap_pyfunction!(log::read_log, m)?)?;
    m.add_class::<controller::Controller>()?;
    m.add("LinkError", m.py().get_type::<controller::LinkError>())?;
    m.add_class::<scene::Scene>()?;
    m.add("CollisionError", m.py().get_type::<scene::CollisionError>())?;
    m.add_class::<workspace::WorkspaceResult>()?;
    m.add_function(wrap_pyfunction!(workspace::workspace, m)?)?;
    m.add_function(wrap_pyfunction!(experiments::experiment, m)?)?;
    m.add("OptionError", option_error_type(m.py())?)?;
    imaging::register(m)?;
    teleop::register(m)?;
    Ok(())
}
