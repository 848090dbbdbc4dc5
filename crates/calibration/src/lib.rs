//! Kinematic calibration of the robot from measured tip positions.
//!
//! The real robot's DH table differs from the drawing: link lengths and twists are
//! machined and assembled with errors, and every joint's zero (the homing offset) is off.
//! From a set of joint configurations (the robot's own encoders) and the needle tip's
//! position measured for each by an external tracker (an optical tracker's CSV, in its own
//! frame), [`calibrate`] fits, by Levenberg-Marquardt (the `levenberg-marquardt` crate):
//!
//! - the tracker-from-base transform (6 parameters: a rotation vector and a translation),
//! - per joint `i` the errors `da_i`, `dalpha_i`, `dd_i`, `dtheta_i` of its DH row (the
//!   joint offset is `dtheta_i` for a revolute joint, `dd_i` for a prismatic one),
//! - the tool row's `a`, `alpha`, `d`, `theta`,
//! - with the joints' efforts measured (the motor currents through the mixing's
//!   transpose), each joint's transmission compliance `c_i` (m/N or rad/Nm): the encoders
//!   sit on the motors, so a loaded joint stands at `q_i - c_i tau_i` (elastostatic
//!   calibration; without efforts these are held at zero).
//!
//! Not all of these can be told apart from tip positions alone (e.g. a translation along
//! the base z is the first joint's `d` or the tracker's offset). Before fitting, the
//! parameters are ranked by QR with column pivoting on the scaled Jacobian at the nominal
//! model (angles weighted by a 0.3 m lever), the tracker frame's six first (it is unknown
//! in any case, so what it cannot be told from stays with it): a parameter whose column
//! adds less than `identifiability` (relative) to the span of those before it is *held*
//! at its nominal value and reported as such. The fit then moves only the identifiable
//! ones.
//!
//! Units: metres and radians throughout; the report prints mm and degrees.

use kinematics::math::{JointVector, N_JOINTS};
use kinematics::{ModelParams, RobotModel, fk_tip};
use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Rotation3, Vector3};
use nalgebra034 as na34;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One measurement: the joint positions (m, rad) and the tip measured in the tracker's
/// frame (m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    /// Joint positions q1..q7 (m, rad) from the robot's encoders.
    pub q: JointVector,
    /// The measured tip position (m, tracker frame).
    pub tip_m: Vector3<f64>,
    /// The transmission's effort on each joint (N, Nm; from the motor currents), if
    /// measured: `q - c tau` is where the loaded joint stands.
    pub effort: Option<JointVector>,
}

impl Sample {
    /// Where the joints stand with compliances `c`: `q - c tau` (the encoders' `q` without
    /// efforts).
    fn loaded(&self, c: &[f64]) -> JointVector {
        match &self.effort {
            Some(e) => JointVector::from_fn(|j, _| self.q[j] - c[j] * e[j]),
            None => self.q,
        }
    }
}

/// Settings of [`calibrate`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationOptions {
    /// A parameter is held when its scaled Jacobian column adds less than this fraction
    /// of its norm to the span of the columns before it. Default 1e-3.
    pub identifiability: f64,
    /// Lever (m) that turns an angle into a length when ranking and reporting. Default 0.3.
    pub lever_m: f64,
    /// Largest number of residual evaluations of the fit. Default 2000.
    pub max_evaluations: usize,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        Self {
            identifiability: 1e-3,
            lever_m: 0.3,
            max_evaluations: 2000,
        }
    }
}

/// Why a calibration could not be made.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// Too few samples for the parameters that can be identified.
    #[error(
        "{samples} samples give {residuals} residuals; at least {needed} are needed (twice the parameters)"
    )]
    TooFewSamples {
        /// Samples given.
        samples: usize,
        /// Residuals (3 per sample).
        residuals: usize,
        /// Needed.
        needed: usize,
    },
    /// A sample holds a non-finite number.
    #[error("sample {0}: a joint position, a coordinate or an effort is not a finite number")]
    NonFinite(usize),
    /// The corrected model is refused by the kinematics.
    #[error("the corrected model is invalid: {0}")]
    Model(String),
    /// The file could not be read or parsed.
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// One fitted (or held) parameter.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Parameter {
    /// Its name, e.g. `j3.alpha`, `tool.d`, `tracker.tx`.
    pub name: String,
    /// The correction (m or rad) added to the nominal value.
    pub correction: f64,
    /// Whether the fit moved it (false: held, not identifiable from tip positions).
    pub identified: bool,
}

/// The result of [`calibrate`].
#[derive(Clone, Debug)]
pub struct Calibration {
    /// The corrected model (the nominal with the corrections of the DH and tool rows).
    pub params: ModelParams,
    /// Rotation tracker <- base.
    pub tracker_rotation: Rotation3<f64>,
    /// Translation tracker <- base (m).
    pub tracker_translation: Vector3<f64>,
    /// The joints' transmission compliances (m/N or rad/Nm; 0 where held).
    pub compliance: [f64; N_JOINTS],
    /// Every parameter, in the order of the fit.
    pub parameters: Vec<Parameter>,
    /// RMS tip residual with the nominal model and the best tracker transform (mm).
    pub rms_before_mm: f64,
    /// RMS tip residual after the fit (mm).
    pub rms_after_mm: f64,
    /// Largest tip residual after the fit (mm).
    pub max_after_mm: f64,
    /// Residual evaluations of the fit.
    pub evaluations: usize,
}

impl Calibration {
    /// The tip the calibrated model predicts for `sample`'s joints (and efforts), in the
    /// tracker's frame (m).
    pub fn predict(&self, sample: &Sample) -> Result<Vector3<f64>, CalibrationError> {
        let model =
            RobotModel::new(self.params).map_err(|e| CalibrationError::Model(format!("{e:?}")))?;
        let q = match &sample.effort {
            Some(e) => JointVector::from_fn(|j, _| sample.q[j] - self.compliance[j] * e[j]),
            None => sample.q,
        };
        Ok(
            self.tracker_rotation * fk_tip(&model, &q).translation.vector
                + self.tracker_translation,
        )
    }
}

/// Parameter names in fit order: 6 tracker, 4 per joint, 4 tool.
pub fn parameter_names() -> Vec<String> {
    let mut v: Vec<String> = ["rx", "ry", "rz", "tx", "ty", "tz"]
        .iter()
        .map(|s| format!("tracker.{s}"))
        .collect();
    for j in 1..=N_JOINTS {
        for p in ["a", "alpha", "d", "theta"] {
            v.push(format!("j{j}.{p}"));
        }
    }
    for p in ["a", "alpha", "d", "theta"] {
        v.push(format!("tool.{p}"));
    }
    for j in 1..=N_JOINTS {
        v.push(format!("j{j}.compliance"));
    }
    v
}

/// The first compliance parameter.
const COMPLIANCE: usize = 6 + 4 * N_JOINTS + 4;
const N_PARAMS: usize = COMPLIANCE + N_JOINTS;

/// Whether parameter `k` is an angle.
fn is_angle(k: usize) -> bool {
    k < 3 || ((6..COMPLIANCE).contains(&k) && matches!((k - 6) % 4, 1 | 3))
}

/// The largest effort on each joint over the samples (N, Nm; 0 without efforts).
fn max_efforts(samples: &[Sample]) -> [f64; N_JOINTS] {
    let mut m = [0.0f64; N_JOINTS];
    for s in samples {
        if let Some(e) = &s.effort {
            for (j, v) in m.iter_mut().enumerate() {
                *v = v.max(e[j].abs());
            }
        }
    }
    m
}

/// The model with corrections `x[6..]` added to the nominal rows.
fn corrected(nominal: &ModelParams, x: &[f64]) -> ModelParams {
    let mut p = *nominal;
    for (j, joint) in p.joints.iter_mut().enumerate() {
        let o = 6 + 4 * j;
        joint.dh.a += x[o];
        joint.dh.alpha += x[o + 1];
        joint.dh.d += x[o + 2];
        joint.dh.theta += x[o + 3];
    }
    let o = 6 + 4 * N_JOINTS;
    p.tool.a += x[o];
    p.tool.alpha += x[o + 1];
    p.tool.d += x[o + 2];
    p.tool.theta += x[o + 3];
    p
}

fn tracker(x: &[f64]) -> (Rotation3<f64>, Vector3<f64>) {
    (
        Rotation3::new(Vector3::new(x[0], x[1], x[2])),
        Vector3::new(x[3], x[4], x[5]),
    )
}

/// The tip residuals (m) of all samples for the full parameter vector `x`.
fn residuals(nominal: &ModelParams, samples: &[Sample], x: &[f64]) -> Option<Vec<f64>> {
    let model = RobotModel::new(corrected(nominal, x)).ok()?;
    let (r, t) = tracker(x);
    let mut out = Vec::with_capacity(3 * samples.len());
    let c = &x[COMPLIANCE..];
    for s in samples {
        let q = s.loaded(c);
        let tip = fk_tip(&model, &q).translation.vector;
        let pred = r * tip + t;
        out.extend((pred - s.tip_m).iter());
    }
    Some(out)
}

/// Central-difference Jacobian of the residuals over the parameters `cols` of `x`.
fn jacobian(
    nominal: &ModelParams,
    samples: &[Sample],
    x: &[f64],
    cols: &[usize],
) -> Option<DMatrix<f64>> {
    let m = 3 * samples.len();
    let mut j = DMatrix::zeros(m, cols.len());
    let effort = max_efforts(samples);
    for (c, &k) in cols.iter().enumerate() {
        let h = if k >= COMPLIANCE {
            // A step that moves the most loaded sample's joint by about 1e-7.
            1e-7 / effort[k - COMPLIANCE].max(1e-9)
        } else if is_angle(k) {
            1e-7
        } else {
            1e-8
        };
        let mut xp = x.to_vec();
        let mut xm = x.to_vec();
        xp[k] += h;
        xm[k] -= h;
        let (rp, rm) = (
            residuals(nominal, samples, &xp)?,
            residuals(nominal, samples, &xm)?,
        );
        for i in 0..m {
            j[(i, c)] = (rp[i] - rm[i]) / (2.0 * h);
        }
    }
    Some(j)
}

/// The identifiable parameters: greedy QR with column pivoting on the scaled Jacobian,
/// the `first` columns taken before any other (the tracker frame, unknown in any case:
/// what it cannot tell from a DH parameter stays with it).
fn identifiable(j: &DMatrix<f64>, scale: &[f64], tol: f64, first: usize) -> Vec<usize> {
    let n = j.ncols();
    let mut cols: Vec<DVector<f64>> = (0..n).map(|c| j.column(c) * scale[c]).collect();
    let norms: Vec<f64> = cols.iter().map(|c| c.norm()).collect();
    let mut chosen = Vec::new();
    let mut left: Vec<usize> = (0..n).filter(|&c| norms[c] > 1e-15).collect();
    for f in 0..first {
        let Some(pos) = left.iter().position(|&c| c == f) else {
            continue;
        };
        if cols[f].norm() / norms[f] < tol {
            continue;
        }
        let q = cols[f].normalize();
        left.remove(pos);
        chosen.push(f);
        for &c in &left {
            let d = q.dot(&cols[c]);
            cols[c] -= &q * d;
        }
    }
    loop {
        // The remaining column with the largest component outside the span so far; of
        // columns that tie (a parameter and its exact twin, e.g. two parallel offsets),
        // the one nearer the base, so the choice does not depend on rounding.
        let ratio = |c: usize| cols[c].norm() / norms[c];
        let Some(top) = left.iter().map(|&c| ratio(c)).max_by(f64::total_cmp) else {
            break;
        };
        let Some((pos, &best)) = left
            .iter()
            .enumerate()
            .find(|(_, c)| ratio(**c) >= top * (1.0 - 1e-6))
        else {
            break;
        };
        if cols[best].norm() / norms[best] < tol {
            break;
        }
        let q = cols[best].normalize();
        left.remove(pos);
        chosen.push(best);
        for &c in &left {
            let d = q.dot(&cols[c]);
            cols[c] -= &q * d;
        }
    }
    chosen.sort_unstable();
    chosen
}

struct Problem<'a> {
    nominal: &'a ModelParams,
    samples: &'a [Sample],
    x: Vec<f64>,
    cols: Vec<usize>,
}

impl LeastSquaresProblem<f64, na34::Dyn, na34::Dyn> for Problem<'_> {
    type ResidualStorage = na34::VecStorage<f64, na34::Dyn, na34::U1>;
    type JacobianStorage = na34::VecStorage<f64, na34::Dyn, na34::Dyn>;
    type ParameterStorage = na34::VecStorage<f64, na34::Dyn, na34::U1>;

    fn set_params(&mut self, p: &na34::DVector<f64>) {
        for (c, &k) in self.cols.iter().enumerate() {
            self.x[k] = p[c];
        }
    }

    fn params(&self) -> na34::DVector<f64> {
        na34::DVector::from_iterator(self.cols.len(), self.cols.iter().map(|&k| self.x[k]))
    }

    fn residuals(&self) -> Option<na34::DVector<f64>> {
        residuals(self.nominal, self.samples, &self.x).map(na34::DVector::from_vec)
    }

    fn jacobian(&self) -> Option<na34::DMatrix<f64>> {
        let j = jacobian(self.nominal, self.samples, &self.x, &self.cols)?;
        Some(na34::DMatrix::from_column_slice(
            j.nrows(),
            j.ncols(),
            j.as_slice(),
        ))
    }
}

fn rms_max(r: &[f64]) -> (f64, f64) {
    let n = r.len() / 3;
    let mut sum = 0.0;
    let mut max: f64 = 0.0;
    for c in r.chunks_exact(3) {
        let e2 = c[0] * c[0] + c[1] * c[1] + c[2] * c[2];
        sum += e2;
        max = max.max(e2.sqrt());
    }
    ((sum / n.max(1) as f64).sqrt() * 1e3, max * 1e3)
}

/// Fits the model and the tracker transform to `samples` (see the module documentation).
pub fn calibrate(
    nominal: &ModelParams,
    samples: &[Sample],
    o: &CalibrationOptions,
) -> Result<Calibration, CalibrationError> {
    for (i, s) in samples.iter().enumerate() {
        let effort_ok = s.effort.is_none_or(|e| e.iter().all(|v| v.is_finite()));
        if !(s.q.iter().all(|v| v.is_finite())
            && s.tip_m.iter().all(|v| v.is_finite())
            && effort_ok)
        {
            return Err(CalibrationError::NonFinite(i));
        }
    }
    let too_few = |needed: usize| CalibrationError::TooFewSamples {
        samples: samples.len(),
        residuals: 3 * samples.len(),
        needed,
    };
    if samples.len() < 4 {
        return Err(too_few(12));
    }
    let mut x = vec![0.0; N_PARAMS];
    // The tracker transform first, with the nominal model (a rigid fit of the FK tips to
    // the measurements, then LM on the six).
    let model = RobotModel::new(*nominal).map_err(|e| CalibrationError::Model(format!("{e:?}")))?;
    let fk: Vec<Vector3<f64>> = samples
        .iter()
        .map(|s| fk_tip(&model, &s.q).translation.vector)
        .collect();
    let (r0, t0) =
        kinematics::math::rigid_fit(&fk, &samples.iter().map(|s| s.tip_m).collect::<Vec<_>>())
            .ok_or_else(|| {
                CalibrationError::Model("the tracker frame's fit did not converge".into())
            })?;
    let rv = r0.scaled_axis();
    x[..3].copy_from_slice(rv.as_slice());
    x[3..6].copy_from_slice(t0.as_slice());
    let lm = LevenbergMarquardt::new().with_patience(o.max_evaluations.max(10) / (N_PARAMS + 1));
    let (p, _) = lm.minimize(Problem {
        nominal,
        samples,
        x: x.clone(),
        cols: (0..6).collect(),
    });
    x = p.x;
    let before =
        residuals(nominal, samples, &x).ok_or_else(|| CalibrationError::Model("nominal".into()))?;
    let (rms_before_mm, _) = rms_max(&before);
    // Which parameters the data can tell apart.
    let all: Vec<usize> = (0..N_PARAMS).collect();
    let j0 = jacobian(nominal, samples, &x, &all)
        .ok_or_else(|| CalibrationError::Model("jacobian".into()))?;
    let effort = max_efforts(samples);
    let scale: Vec<f64> = (0..N_PARAMS)
        .map(|k| {
            if k >= COMPLIANCE {
                // A compliance as the largest joint displacement it explains.
                let j = k - COMPLIANCE;
                let lever = match nominal.joints[j].kind {
                    kinematics::JointKind::Revolute => o.lever_m,
                    kinematics::JointKind::Prismatic => 1.0,
                };
                effort[j] * lever
            } else if is_angle(k) {
                1.0 / o.lever_m
            } else {
                1.0
            }
        })
        .collect();
    let cols = identifiable(&j0, &scale, o.identifiability, 6);
    if 3 * samples.len() < 2 * cols.len() {
        return Err(too_few(2 * cols.len()));
    }
    let (p, report) = lm.minimize(Problem {
        nominal,
        samples,
        x,
        cols: cols.clone(),
    });
    let x = p.x;
    let after = residuals(nominal, samples, &x)
        .ok_or_else(|| CalibrationError::Model("corrected".into()))?;
    let (rms_after_mm, max_after_mm) = rms_max(&after);
    let params = corrected(nominal, &x);
    RobotModel::new(params).map_err(|e| CalibrationError::Model(format!("{e:?}")))?;
    let (tracker_rotation, tracker_translation) = tracker(&x);
    let parameters = parameter_names()
        .into_iter()
        .enumerate()
        .map(|(k, name)| Parameter {
            name,
            correction: x[k],
            identified: cols.contains(&k),
        })
        .collect();
    let mut compliance = [0.0; N_JOINTS];
    compliance.copy_from_slice(&x[COMPLIANCE..]);
    Ok(Calibration {
        params,
        compliance,
        tracker_rotation,
        tracker_translation,
        parameters,
        rms_before_mm,
        rms_after_mm,
        max_after_mm,
        evaluations: report.number_of_evaluations,
    })
}

/// Reads measurements from CSV: one sample a line, `q1..q7` (m, rad) then the tip
/// `x, y, z` (m, tracker frame), optionally followed by the joints' efforts
/// `tau1..tau7` (N, Nm); blank lines, `#` comments and a header line are skipped.
pub fn read_samples(path: &Path) -> Result<Vec<Sample>, CalibrationError> {
    let bad = |m: String| CalibrationError::File {
        path: path.display().to_string(),
        message: m,
    };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v: Result<Vec<f64>, _> = line.split(',').map(|f| f.trim().parse::<f64>()).collect();
        let v = match v {
            Ok(v) => v,
            Err(_) if out.is_empty() && n == 0 => continue,
            Err(e) => return Err(bad(format!("line {}: {e}", n + 1))),
        };
        if v.len() != N_JOINTS + 3 && v.len() != 2 * N_JOINTS + 3 {
            return Err(bad(format!(
                "line {}: expected 10 numbers (q1..q7 in m and rad, then the tip x, y, z in m) or 17 (then the efforts tau1..tau7 in N and Nm), got {}",
                n + 1,
                v.len()
            )));
        }
        out.push(Sample {
            q: JointVector::from_column_slice(&v[..N_JOINTS]),
            tip_m: Vector3::new(v[7], v[8], v[9]),
            effort: (v.len() == 2 * N_JOINTS + 3)
                .then(|| JointVector::from_column_slice(&v[N_JOINTS + 3..])),
        });
    }
    Ok(out)
}

/// The length (mm) a parameter's correction moves the tip by, about: lengths as they
/// are, angles times the lever; a compliance is not a length (0).
pub fn as_mm(p: &Parameter, lever_m: f64) -> f64 {
    let k = parameter_names()
        .iter()
        .position(|n| *n == p.name)
        .unwrap_or(3);
    if k >= COMPLIANCE {
        0.0
    } else if is_angle(k) {
        p.correction * lever_m * 1e3
    } else {
        p.correction * 1e3
    }
}
