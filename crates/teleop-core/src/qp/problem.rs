//! The QP as clarabel sees it, with a sparsity pattern fixed at construction so every
//! cycle only overwrites the values in place (`DefaultSolver::update_P/q/A/b`): no
//! solver is built and no matrix is allocated in the loop.
//!
//! Variables `z = [qdot_1 .. qdot_7]` (joint velocities in m/s or rad/s).
//! `minimize 1/2 z' P z + c' z` subject to, in this row order:
//!
//! - `LOCK_ROWS` equalities (zero cone; only in the locked problem): the insertion lock;
//! - `2 N_VARS` bounds `lo_i <= z_i <= hi_i` (nonnegative cone);
//! - `NEAR_CAPACITY` damper rows `a_k' qdot <= b_k` (nonnegative cone); unused rows are
//!   `0 <= 1`;
//! - `MOTOR_ROWS` motor speed rows `+-motor_a_i' qdot <= 1` (nonnegative cone).

use super::QpParams;
use super::dense::DenseProblem;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use collision::scene::NEAR_CAPACITY;
use kinematics::{JointVector, RobotModel};
use nalgebra::{SMatrix, SVector};

/// Number of variables: the seven joint velocities.
pub const N_VARS: usize = 7;
/// Equality rows of the insertion lock: two lateral tip velocities, three angular.
pub const LOCK_ROWS: usize = 5;
/// Damper rows (one per near pair).
pub const DAMPER_ROWS: usize = NEAR_CAPACITY;
/// Motor speed rows: each motor's speed (through the mixing) within its limit, both ways.
pub const MOTOR_ROWS: usize = 2 * N_VARS;

/// The values of one cycle's problem, written by the caller.
#[derive(Clone, Debug)]
pub struct ProblemData {
    /// `P` (dense, symmetric; only the upper triangle is read).
    pub p: [[f64; N_VARS]; N_VARS],
    /// Linear cost `c`.
    pub c: [f64; N_VARS],
    /// Lower and upper bounds of each variable.
    pub lo: [f64; N_VARS],
    /// Upper bounds.
    pub hi: [f64; N_VARS],
    /// What set each lower bound.
    pub lo_kind: [BoundKind; N_VARS],
    /// What set each upper bound.
    pub hi_kind: [BoundKind; N_VARS],
    /// Damper rows over the joint velocities (`a_k' qdot <= b_k`).
    pub damper_a: [[f64; 7]; DAMPER_ROWS],
    /// Damper right-hand sides.
    pub damper_b: [f64; DAMPER_ROWS],
    /// Insertion-lock rows over the joint velocities (`g_k' qdot = h_k`).
    pub lock_a: [[f64; 7]; LOCK_ROWS],
    /// Lock right-hand sides.
    pub lock_b: [f64; LOCK_ROWS],
    /// Motor speeds per joint velocity, each row divided by the motor's speed limit: the
    /// rows `-1 <= motor_a_i' qdot <= 1`.
    pub motor_a: [[f64; 7]; N_VARS],
}

impl Default for ProblemData {
    fn default() -> Self {
        let mut p = [[0.0; N_VARS]; N_VARS];
        for (i, row) in p.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        Self {
            p,
            c: [0.0; N_VARS],
            lo: [-1.0; N_VARS],
            hi: [1.0; N_VARS],
            lo_kind: [BoundKind::Speed; N_VARS],
            hi_kind: [BoundKind::Speed; N_VARS],
            damper_a: [[0.0; 7]; DAMPER_ROWS],
            damper_b: [1.0; DAMPER_ROWS],
            lock_a: [[0.0; 7]; LOCK_ROWS],
            lock_b: [0.0; LOCK_ROWS],
            motor_a: [[0.0; 7]; N_VARS],
        }
    }
}

impl ProblemData {
    /// Writes the problem as the dense solver's (`>=` rows): the lock equalities when
    /// `locked`, the bounds, the dampers in use, the motor speed rows.
    pub fn to_dense(&self, locked: bool, dp: &mut DenseProblem) {
        dp.g = SMatrix::from_fn(|i, j| 0.5 * (self.p[i][j] + self.p[j][i]));
        dp.a = SVector::from(self.c);
        dp.clear_rows();
        if locked {
            for (a, b) in self.lock_a.iter().zip(self.lock_b) {
                dp.push_eq(*a, b);
            }
        }
        for i in 0..N_VARS {
            let mut e = [0.0; N_VARS];
            e[i] = 1.0;
            dp.push_ge(e, self.lo[i]);
            e[i] = -1.0;
            dp.push_ge(e, -self.hi[i]);
        }
        for (a, b) in self.damper_a.iter().zip(self.damper_b) {
            if a.iter().all(|v| *v == 0.0) {
                continue;
            }
            dp.push_ge(core::array::from_fn(|j| -a[j]), -b);
        }
        for a in &self.motor_a {
            dp.push_ge(*a, -1.0);
            dp.push_ge(core::array::from_fn(|j| -a[j]), -1.0);
        }
    }
}

/// What set a velocity bound.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BoundKind {
    /// The joint's speed limit.
    Speed,
    /// The joint's position limit (the bound reaches it in one cycle).
    Position,
    /// The acceleration limit around the previous velocity.
    Acceleration,
    /// The request itself (q7 between 0 and the insertion asked for; the arm held in a
    /// pure insertion).
    Request,
}

/// Narrowest velocity box given to the interior-point solver (m/s or rad/s): it needs an
/// interior, so a narrower box (a joint at a limit, q7 without a key step) is widened to
/// it; the step clamps the configuration to the limits and q7 to its request afterwards.
const MIN_BOX: f64 = 2e-4;

impl ProblemData {
    /// Writes the variable bounds: joint limits as velocity bounds, speed limits and (when
    /// `accel`) the acceleration limits around the previous velocity `prev_qd`; q7
    /// between 0 and the requested insertion speed `u7`; q1..q6 at zero when `arm_held`.
    #[allow(clippy::too_many_arguments)]
    pub fn bounds(
        &mut self,
        model: &RobotModel,
        p: &QpParams,
        q: &JointVector,
        prev_qd: &JointVector,
        u7: f64,
        dt: f64,
        accel: bool,
        arm_held: bool,
    ) {
        for i in 0..N_VARS {
            let j = model.joint(i);
            let vmax = p.joint_speed_max[i];
            let (mut lo, mut lo_kind) = ((-vmax).min(0.0), BoundKind::Speed);
            let (mut hi, mut hi_kind) = (vmax.max(0.0), BoundKind::Speed);
            let to_lower = ((j.lower - q[i]) / dt).min(0.0);
            let to_upper = ((j.upper - q[i]) / dt).max(0.0);
            if to_lower >= lo {
                (lo, lo_kind) = (to_lower, BoundKind::Position);
            }
            if to_upper <= hi {
                (hi, hi_kind) = (to_upper, BoundKind::Position);
            }
            if i == 6 {
                if u7.min(0.0) > lo {
                    (lo, lo_kind) = (u7.min(0.0), BoundKind::Request);
                }
                if u7.max(0.0) < hi {
                    (hi, hi_kind) = (u7.max(0.0), BoundKind::Request);
                }
            }
            // q7 moves by the insertion key steps (the paper's 0.1 mm): no acceleration
            // limit, so a single step is taken in one cycle.
            if accel && i < 6 {
                let (alo, ahi) = (
                    prev_qd[i] - p.joint_acceleration_max[i] * dt,
                    prev_qd[i] + p.joint_acceleration_max[i] * dt,
                );
                // The acceleration limit yields to the joint and speed limits.
                if alo <= hi && ahi >= lo {
                    if alo > lo {
                        (lo, lo_kind) = (alo, BoundKind::Acceleration);
                    }
                    if ahi < hi {
                        (hi, hi_kind) = (ahi, BoundKind::Acceleration);
                    }
                }
            }
            if arm_held && i < 6 {
                (lo, hi) = (0.0, 0.0);
                (lo_kind, hi_kind) = (BoundKind::Request, BoundKind::Request);
            }
            self.lo[i] = lo;
            self.hi[i] = hi;
            self.lo_kind[i] = lo_kind;
            self.hi_kind[i] = hi_kind;
        }
    }
}

/// Why a solve gave no usable answer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SolveError {
    /// The solver refused the data update (should not happen: the pattern is fixed).
    Update,
    /// The solver ended without a solution (infeasible, iteration limit, numerics).
    Status(SolverStatus),
}

/// One clarabel solver with its fixed pattern and reused value buffers.
pub struct Problem {
    solver: DefaultSolver<f64>,
    locked: bool,
    p_vals: Vec<f64>,
    a_vals: Vec<f64>,
    q_vals: Vec<f64>,
    b_vals: Vec<f64>,
    iterations: u32,
}

fn settings() -> DefaultSettings<f64> {
    let mut s = DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false)
        .input_sparse_dropzeros(false)
        .equilibrate_enable(false)
        .build()
        .unwrap_or_default();
    // A velocity step of 2.5 ms needs no more than 1e-7 (the cost is of order one, the
    // velocities below 0.5): the dampers then hold to 1e-7 m/s, 2.5e-10 m per cycle.
    s.tol_gap_abs = 1e-7;
    s.tol_gap_rel = 1e-7;
    s.tol_feas = 1e-7;
    // About 10 iterations are typical; a solve that needs more falls back (a level down,
    // then the command holds), so the step's time stays bounded.
    s.max_iter = 30;
    s
}

/// Rows of the constraint matrix.
fn n_rows(locked: bool) -> usize {
    (if locked { LOCK_ROWS } else { 0 }) + 2 * N_VARS + DAMPER_ROWS + MOTOR_ROWS
}

impl Problem {
    /// A problem with the insertion lock rows (`locked`) or without; built once.
    pub fn new(locked: bool) -> Self {
        let d = ProblemData::default();
        // P: the dense upper triangle, column by column.
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        for j in 0..N_VARS {
            rowval.extend(0..=j);
            colptr.push(rowval.len());
        }
        let mut p_vals = vec![0.0; rowval.len()];
        let pm = CscMatrix::new(N_VARS, N_VARS, colptr, rowval, p_vals.clone());
        // A: per column the lock rows, its two bound rows, the damper rows (joints only).
        let m = n_rows(locked);
        let off = if locked { LOCK_ROWS } else { 0 };
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        for j in 0..N_VARS {
            if locked {
                rowval.extend(0..LOCK_ROWS);
            }
            rowval.extend([off + 2 * j, off + 2 * j + 1]);
            rowval.extend((0..DAMPER_ROWS).map(|k| off + 2 * N_VARS + k));
            rowval.extend((0..MOTOR_ROWS).map(|k| off + 2 * N_VARS + DAMPER_ROWS + k));
            colptr.push(rowval.len());
        }
        let mut a_vals = vec![0.0; rowval.len()];
        let mut q_vals = vec![0.0; N_VARS];
        let mut b_vals = vec![0.0; m];
        Self::values(
            &d,
            locked,
            &mut p_vals,
            &mut q_vals,
            &mut a_vals,
            &mut b_vals,
        );
        let pm = CscMatrix {
            nzval: p_vals.clone(),
            ..pm
        };
        let am = CscMatrix::new(m, N_VARS, colptr, rowval, a_vals.clone());
        let mut cones = Vec::new();
        if locked {
            cones.push(SupportedConeT::ZeroConeT(LOCK_ROWS));
        }
        cones.push(SupportedConeT::NonnegativeConeT(
            2 * N_VARS + DAMPER_ROWS + MOTOR_ROWS,
        ));
        let solver = DefaultSolver::new(&pm, &q_vals, &am, &b_vals, &cones, settings())
            .expect("the problem's fixed dimensions are consistent");
        Self {
            solver,
            locked,
            p_vals,
            a_vals,
            q_vals,
            b_vals,
            iterations: 0,
        }
    }

    /// Writes the values of `d` in the pattern's order.
    fn values(
        d: &ProblemData,
        locked: bool,
        p_vals: &mut [f64],
        q_vals: &mut [f64],
        a_vals: &mut [f64],
        b_vals: &mut [f64],
    ) {
        let mut k = 0;
        for j in 0..N_VARS {
            for i in 0..=j {
                p_vals[k] = 0.5 * (d.p[i][j] + d.p[j][i]);
                k += 1;
            }
        }
        q_vals.copy_from_slice(&d.c);
        let mut k = 0;
        for j in 0..N_VARS {
            if locked {
                for row in &d.lock_a {
                    a_vals[k] = row[j];
                    k += 1;
                }
            }
            a_vals[k] = 1.0;
            a_vals[k + 1] = -1.0;
            k += 2;
            for row in &d.damper_a {
                a_vals[k] = row[j];
                k += 1;
            }
            for row in &d.motor_a {
                a_vals[k] = row[j];
                a_vals[k + 1] = -row[j];
                k += 2;
            }
        }
        let mut r = 0;
        if locked {
            b_vals[..LOCK_ROWS].copy_from_slice(&d.lock_b);
            r = LOCK_ROWS;
        }
        for j in 0..N_VARS {
            let (mut lo, mut hi) = (d.lo[j], d.hi[j]);
            if hi - lo < MIN_BOX && hi >= lo {
                let mid = 0.5 * (hi + lo);
                lo = mid - 0.5 * MIN_BOX;
                hi = mid + 0.5 * MIN_BOX;
            }
            b_vals[r + 2 * j] = hi;
            b_vals[r + 2 * j + 1] = -lo;
        }
        b_vals[r + 2 * N_VARS..r + 2 * N_VARS + DAMPER_ROWS].copy_from_slice(&d.damper_b);
        b_vals[r + 2 * N_VARS + DAMPER_ROWS..].fill(1.0);
    }

    /// Whether this is the problem with the insertion lock.
    pub fn locked(&self) -> bool {
        self.locked
    }

    /// Interior-point iterations of the last solve.
    pub fn iterations(&self) -> u32 {
        self.iterations
    }

    /// Overwrites the values with `d` and solves; the solution `z` on success.
    pub fn solve(&mut self, d: &ProblemData) -> Result<[f64; N_VARS], SolveError> {
        Self::values(
            d,
            self.locked,
            &mut self.p_vals,
            &mut self.q_vals,
            &mut self.a_vals,
            &mut self.b_vals,
        );
        let s = &mut self.solver;
        s.update_P(&self.p_vals).map_err(|_| SolveError::Update)?;
        s.update_q(&self.q_vals).map_err(|_| SolveError::Update)?;
        s.update_A(&self.a_vals).map_err(|_| SolveError::Update)?;
        s.update_b(&self.b_vals).map_err(|_| SolveError::Update)?;
        s.solve();
        self.iterations = s.solution.iterations;
        match s.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {
                let x = &s.solution.x;
                if x.iter().all(|v| v.is_finite()) {
                    Ok(core::array::from_fn(|i| x[i]))
                } else {
                    Err(SolveError::Status(SolverStatus::NumericalError))
                }
            }
            st => Err(SolveError::Status(st)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_box_constrained_least_squares_problem_is_solved_in_place_twice() {
        for locked in [false, true] {
            let mut pr = Problem::new(locked);
            // min 1/2 |z - t|^2 with t outside the box for variable 0.
            let mut d = ProblemData {
                c: [-2.0, 0.5, 0.0, 0.0, 0.0, 0.0, -0.3],
                ..ProblemData::default()
            };
            let z = pr.solve(&d).expect("solved");
            assert!((z[0] - 1.0).abs() < 1e-6, "{z:?}");
            assert!((z[1] + 0.5).abs() < 1e-6);
            assert!((z[6] - 0.3).abs() < 1e-6);
            // A damper row z0 + z1 <= 0.2 and new data in the same solver.
            d.damper_a[3][0] = 1.0;
            d.damper_a[3][1] = 1.0;
            d.damper_b[3] = 0.2;
            d.c[1] = 0.0;
            let z = pr.solve(&d).expect("solved");
            assert!(z[0] + z[1] <= 0.2 + 1e-7, "{z:?}");
            // KKT: z0 = 1 on its bound, z1 = -0.8 on the damper row.
            assert!(
                (z[0] - 1.0).abs() < 1e-6 && (z[1] + 0.8).abs() < 1e-6,
                "{z:?}"
            );
            if locked {
                // z2 = 0.25 as an equality.
                d.lock_a[0][2] = 1.0;
                d.lock_b[0] = 0.25;
                let z = pr.solve(&d).expect("solved");
                assert!((z[2] - 0.25).abs() < 1e-7, "{z:?}");
            }
            // Contradicting bounds: reported, not answered.
            d.lo[4] = 0.5;
            d.hi[4] = 0.4;
            assert!(pr.solve(&d).is_err());
        }
    }
}
