//! The QP as clarabel sees it, with a sparsity pattern fixed at construction so every
//! cycle only overwrites the values in place (`DefaultSolver::update_P/q/A/b`): no
//! solver is built and no matrix is allocated in the loop.
//!
//! Variables `z = [qdot_1 .. qdot_7, s]` (joint velocities in m/s or rad/s, the task scale
//! `s` in [0, 1]). `minimize 1/2 z' P z + c' z` subject to, in this row order:
//!
//! - `LOCK_ROWS` equalities (zero cone; only in the locked problem): the insertion lock;
//! - `2 N_VARS` bounds `lo_i <= z_i <= hi_i` (nonnegative cone);
//! - `NEAR_CAPACITY` damper rows `a_k' qdot <= b_k` (nonnegative cone); unused rows are
//!   `0 <= 1`.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use collision::scene::NEAR_CAPACITY;

/// Number of variables: seven joint velocities and the task scale.
pub const N_VARS: usize = 8;
/// Equality rows of the insertion lock: two lateral tip velocities, three angular.
pub const LOCK_ROWS: usize = 5;
/// Damper rows (one per near pair).
pub const DAMPER_ROWS: usize = NEAR_CAPACITY;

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
    /// Damper rows over the joint velocities (`a_k' qdot <= b_k`).
    pub damper_a: [[f64; 7]; DAMPER_ROWS],
    /// Damper right-hand sides.
    pub damper_b: [f64; DAMPER_ROWS],
    /// Insertion-lock rows over the joint velocities (`g_k' qdot = h_k`).
    pub lock_a: [[f64; 7]; LOCK_ROWS],
    /// Lock right-hand sides.
    pub lock_b: [f64; LOCK_ROWS],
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
            damper_a: [[0.0; 7]; DAMPER_ROWS],
            damper_b: [1.0; DAMPER_ROWS],
            lock_a: [[0.0; 7]; LOCK_ROWS],
            lock_b: [0.0; LOCK_ROWS],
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
    (if locked { LOCK_ROWS } else { 0 }) + 2 * N_VARS + DAMPER_ROWS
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
            if j < 7 && locked {
                rowval.extend(0..LOCK_ROWS);
            }
            rowval.extend([off + 2 * j, off + 2 * j + 1]);
            if j < 7 {
                rowval.extend((0..DAMPER_ROWS).map(|k| off + 2 * N_VARS + k));
            }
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
        cones.push(SupportedConeT::NonnegativeConeT(2 * N_VARS + DAMPER_ROWS));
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
            if j < 7 && locked {
                for row in &d.lock_a {
                    a_vals[k] = row[j];
                    k += 1;
                }
            }
            a_vals[k] = 1.0;
            a_vals[k + 1] = -1.0;
            k += 2;
            if j < 7 {
                for row in &d.damper_a {
                    a_vals[k] = row[j];
                    k += 1;
                }
            }
        }
        let mut r = 0;
        if locked {
            b_vals[..LOCK_ROWS].copy_from_slice(&d.lock_b);
            r = LOCK_ROWS;
        }
        for j in 0..N_VARS {
            b_vals[r + 2 * j] = d.hi[j];
            b_vals[r + 2 * j + 1] = -d.lo[j];
        }
        b_vals[r + 2 * N_VARS..].copy_from_slice(&d.damper_b);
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
                c: [-2.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, -0.3],
                ..ProblemData::default()
            };
            let z = pr.solve(&d).expect("solved");
            assert!((z[0] - 1.0).abs() < 1e-6, "{z:?}");
            assert!((z[1] + 0.5).abs() < 1e-6);
            assert!((z[7] - 0.3).abs() < 1e-6);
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
