//! Loads over the workspace: the needle force at the tip to joint efforts (`J^T F`) to
//! actuator torques (`M^T tau`), against the paper's capacities, and the tip stiffness
//! of the twin's transmission (`C_tip = J_v K^-1 J_v^T`, worst direction) against the
//! paper's 1.55 N/mm.

use kinematics::jacobian::{JacobianPoint, jacobian};
use kinematics::{JointVector, N_JOINTS, RobotModel, Vector6, rng::SplitMix64};
use serde::Serialize;
use twin::TwinParams;

/// Bearing capacities (paper): joint 4 2.49 Nm, joints 5 and 6 1.25 Nm, joint 7 177.8 N.
pub const BEARING: [(usize, f64); 4] = [(3, 2.49), (4, 1.25), (5, 1.25), (6, 177.8)];
/// The paper's joint torque bounds at 8 N: tau4 1.28 Nm, tau5 0.64 Nm.
pub const PAPER_TAU: [(usize, f64); 2] = [(3, 1.28), (4, 0.64)];
/// Rated torque of the 479:1 gearbox at its output (data sheet), Nm.
pub const GEARBOX_RATED: f64 = kinematics::urdf::ACTUATOR_RATED_TORQUE;
/// The paper's worst-case tip stiffness (N/mm).
pub const PAPER_STIFFNESS: f64 = 1.55;

/// The loads of one configuration.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct ConfigLoads {
    /// Joint efforts (Nm, N) for the force along the needle.
    pub joint: [f64; N_JOINTS],
    /// Actuator torques at the gearbox outputs (Nm).
    pub actuator: [f64; N_JOINTS],
    /// Smallest margin (capacity / load) over the bearings and gearboxes.
    pub margin: f64,
    /// Tip stiffness in its softest direction (N/mm).
    pub stiffness: f64,
}

/// The loads at `q` for an axial needle force `force` (N).
pub fn loads_at(
    model: &RobotModel,
    params: &TwinParams,
    q: &JointVector,
    force: f64,
) -> ConfigLoads {
    let j = jacobian(model, q, JacobianPoint::Tip);
    let axis = kinematics::fk_tip(model, q)
        .rotation
        .matrix()
        .column(2)
        .into_owned();
    let f = -axis * force;
    let w = Vector6::new(f.x, f.y, f.z, 0.0, 0.0, 0.0);
    let tau = j.transpose() * w;
    let tau_m = kinematics::mixing::actuator_efforts_from_joint_efforts(model, &tau);
    let mut margin = f64::INFINITY;
    for &(i, cap) in &BEARING {
        margin = margin.min(cap / tau[i].abs().max(1e-12));
    }
    for i in 0..N_JOINTS {
        margin = margin.min(GEARBOX_RATED / tau_m[i].abs().max(1e-12));
    }
    let jv = j.fixed_rows::<3>(0).into_owned();
    let mut c = nalgebra::Matrix3::zeros();
    for i in 0..N_JOINTS {
        let col = jv.column(i);
        c += col * col.transpose() / params.transmission[i].stiffness;
    }
    let worst = c.symmetric_eigenvalues().max();
    ConfigLoads {
        joint: core::array::from_fn(|i| tau[i]),
        actuator: core::array::from_fn(|i| tau_m[i]),
        margin,
        stiffness: 1.0 / worst / 1000.0,
    }
}

/// One row of the table.
#[derive(Clone, Debug, Serialize)]
pub struct LimitRow {
    /// What is loaded.
    pub what: String,
    /// Largest load over the samples (Nm or N).
    pub max_load: f64,
    /// Capacity (Nm or N).
    pub capacity: f64,
    /// capacity / max load, the load floored at 1e-12 (a limit the samples never load, up
    /// to rounding, has a margin of `capacity * 1e12`).
    pub margin: f64,
    /// The paper's figure, when it gives one.
    pub paper: Option<f64>,
}

/// Summary over the workspace.
#[derive(Clone, Debug, Serialize)]
pub struct LoadsResult {
    /// Axial needle force (N).
    pub force: f64,
    /// Configurations sampled.
    pub samples: usize,
    /// The table.
    pub rows: Vec<LimitRow>,
    /// Smallest margin over all samples and limits.
    pub min_margin: f64,
    /// Softest tip stiffness over the samples (N/mm).
    pub min_stiffness: f64,
    /// The paper's bound (N/mm).
    pub paper_stiffness: f64,
    /// Heat map over (q4, q5) with the other joints at mid-range: smallest margin.
    pub heat: Vec<f64>,
    /// Heat map side.
    pub heat_side: usize,
}

/// Samples `n` configurations within the limits (deterministic) and a `side x side`
/// (q4, q5) grid.
pub fn run(
    params: &TwinParams,
    force: f64,
    n: usize,
    side: usize,
) -> Result<LoadsResult, twin::TwinError> {
    let model =
        RobotModel::new(params.model).map_err(|e| twin::TwinError::Model(format!("{e:?}")))?;
    if n == 0 || side < 2 || !(force.is_finite() && force > 0.0) {
        return Err(twin::TwinError::Param(
            "loads: n >= 1, side >= 2, force > 0 required".into(),
        ));
    }
    let mut rng = SplitMix64::new(0x10AD5);
    let mut max_j = [0.0f64; N_JOINTS];
    let mut max_m = [0.0f64; N_JOINTS];
    let mut min_margin = f64::INFINITY;
    let mut min_stiff = f64::INFINITY;
    for _ in 0..n {
        let q = model.random_config(&mut rng);
        let l = loads_at(&model, params, &q, force);
        for i in 0..N_JOINTS {
            max_j[i] = max_j[i].max(l.joint[i].abs());
            max_m[i] = max_m[i].max(l.actuator[i].abs());
        }
        min_margin = min_margin.min(l.margin);
        min_stiff = min_stiff.min(l.stiffness);
    }
    let mut rows = Vec::new();
    for &(i, cap) in &BEARING {
        let unit = if i == 6 { "N" } else { "Nm" };
        rows.push(LimitRow {
            what: format!("joint {} bearing ({unit})", i + 1),
            max_load: max_j[i],
            capacity: cap,
            margin: cap / max_j[i].max(1e-12),
            paper: PAPER_TAU
                .iter()
                .find(|p| p.0 == i)
                .map(|p| p.1 * force / 8.0),
        });
    }
    for (i, m) in max_m.iter().enumerate() {
        rows.push(LimitRow {
            what: format!("gearbox m{} (Nm)", i + 1),
            max_load: *m,
            capacity: GEARBOX_RATED,
            margin: GEARBOX_RATED / m.max(1e-12),
            paper: None,
        });
    }
    let mid = (model.lower_limits() + model.upper_limits()) * 0.5;
    let lo = model.lower_limits();
    let hi = model.upper_limits();
    let mut heat = Vec::with_capacity(side * side);
    for r in 0..side {
        for c in 0..side {
            let mut q = mid;
            q[6] = 0.02;
            q[3] = lo[3] + (hi[3] - lo[3]) * c as f64 / (side - 1) as f64;
            q[4] = lo[4] + (hi[4] - lo[4]) * r as f64 / (side - 1) as f64;
            heat.push(loads_at(&model, params, &q, force).margin);
        }
    }
    Ok(LoadsResult {
        force,
        samples: n,
        rows,
        min_margin,
        min_stiffness: min_stiff,
        paper_stiffness: PAPER_STIFFNESS,
        heat,
        heat_side: side,
    })
}
