//! A dense dual active-set QP solver (Goldfarb and Idnani, 1983) for the loop's problem:
//! seven variables, a few equalities, a few dozen inequalities, all on the stack.
//!
//! ```text
//! minimize    1/2 x' G x + a' x          (G symmetric positive definite)
//! subject to  e_k' x  = f_k              (k < n_eq)
//!             c_i' x >= b_i
//! ```
//!
//! The method starts at the unconstrained minimum and adds violated constraints one at a
//! time, keeping the dual iterate feasible: each addition is a step along the primal
//! direction `z = J2 J2' n` and the dual direction `r = R^-1 J1' n`, which may first drop
//! an active constraint whose multiplier reaches zero. `J = L^-T Q` and `R` are the
//! factors of the active set (`L L' = G`, `Q R` the QR factorisation of `L^-1 N`), updated
//! by Givens rotations. The solution is exact for the active set it ends with (no
//! tolerances of an interior point), and that set says which constraints bind.
//!
//! Warm start: among the violated constraints, those active in the previous solve are
//! added first, so a cycle that keeps its active set needs one addition per constraint
//! and no drops.

use nalgebra::{SMatrix, SVector};

/// Variables.
pub const N: usize = 7;
/// Most constraints of one problem (equalities and inequalities).
pub const MAX_ROWS: usize = 64;

type Mat = SMatrix<f64, N, N>;
type Vec7 = SVector<f64, N>;

/// Why the solver found no solution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DenseError {
    /// `G` is not positive definite.
    NotConvex,
    /// The constraints have no common point (or the equalities are dependent).
    Infeasible,
    /// The iteration limit was reached (degenerate cycling).
    IterationLimit,
}

/// One problem's data (rows beyond the counts are ignored).
#[derive(Clone, Debug)]
pub struct DenseProblem {
    /// `G` (symmetric positive definite).
    pub g: Mat,
    /// Linear cost `a`.
    pub a: Vec7,
    /// Constraint rows: the `n_eq` equalities first, then the inequalities.
    pub rows: [[f64; N]; MAX_ROWS],
    /// Right-hand sides.
    pub rhs: [f64; MAX_ROWS],
    /// Equalities (the first rows).
    pub n_eq: usize,
    /// All rows.
    pub n_rows: usize,
}

impl Default for DenseProblem {
    fn default() -> Self {
        Self {
            g: Mat::identity(),
            a: Vec7::zeros(),
            rows: [[0.0; N]; MAX_ROWS],
            rhs: [0.0; MAX_ROWS],
            n_eq: 0,
            n_rows: 0,
        }
    }
}

impl DenseProblem {
    /// Clears the rows (the cost stays).
    pub fn clear_rows(&mut self) {
        self.n_eq = 0;
        self.n_rows = 0;
    }

    /// Appends the equality `e' x = f` (before any inequality).
    pub fn push_eq(&mut self, e: [f64; N], f: f64) {
        debug_assert_eq!(self.n_eq, self.n_rows, "equalities come first");
        self.push(e, f);
        self.n_eq += 1;
    }

    /// Appends the inequality `c' x >= b`; returns its row index.
    pub fn push_ge(&mut self, c: [f64; N], b: f64) -> usize {
        self.push(c, b);
        self.n_rows - 1
    }

    fn push(&mut self, c: [f64; N], b: f64) {
        assert!(self.n_rows < MAX_ROWS, "more than {MAX_ROWS} rows");
        self.rows[self.n_rows] = c;
        self.rhs[self.n_rows] = b;
        self.n_rows += 1;
    }

    fn row(&self, i: usize) -> Vec7 {
        Vec7::from(self.rows[i])
    }
}

/// The solver's state: the factors, the active set and its multipliers, the previous
/// active set for the warm start.
#[derive(Clone, Debug)]
pub struct DenseQp {
    j: Mat,
    r: Mat,
    active: [usize; N],
    u: [f64; N],
    q: usize,
    prev: [bool; MAX_ROWS],
    /// Iterations (additions and drops) of the last solve.
    pub iterations: u32,
}

impl Default for DenseQp {
    fn default() -> Self {
        Self {
            j: Mat::identity(),
            r: Mat::zeros(),
            active: [0; N],
            u: [0.0; N],
            q: 0,
            prev: [false; MAX_ROWS],
            iterations: 0,
        }
    }
}

/// Feasibility tolerance of a row (relative to the row's norm).
const FEAS_TOL: f64 = 1e-12;
/// Limit on additions and drops per solve.
const MAX_ITER: u32 = 200;

impl DenseQp {
    /// A solver with no warm start.
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets the warm start.
    pub fn forget(&mut self) {
        self.prev = [false; MAX_ROWS];
    }

    /// The rows active at the last solution (indices into the problem's rows).
    pub fn active(&self) -> &[usize] {
        &self.active[..self.q]
    }

    /// The multipliers of [`active`](Self::active) (`>= 0` for inequalities).
    pub fn multipliers(&self) -> &[f64] {
        &self.u[..self.q]
    }

    /// Solves `p`. On success the active set is kept for the next call's warm start.
    pub fn solve(&mut self, p: &DenseProblem) -> Result<Vec7, DenseError> {
        self.iterations = 0;
        let chol = nalgebra::Cholesky::new(p.g).ok_or(DenseError::NotConvex)?;
        let mut x = -chol.solve(&p.a);
        // J = L^-T.
        let l_inv = chol
            .l()
            .solve_lower_triangular(&Mat::identity())
            .ok_or(DenseError::NotConvex)?;
        self.j = l_inv.transpose();
        self.r = Mat::zeros();
        self.q = 0;
        let res = self.run(p, &mut x);
        self.prev = [false; MAX_ROWS];
        if res.is_ok() {
            for k in 0..self.q {
                self.prev[self.active[k]] = true;
            }
        }
        res.map(|_| x)
    }

    fn run(&mut self, p: &DenseProblem, x: &mut Vec7) -> Result<(), DenseError> {
        // Equalities: full steps of either sign, never dropped.
        for k in 0..p.n_eq {
            let n = p.row(k);
            let (z, r) = self.directions(&n);
            let zn = z.dot(&n);
            if zn.abs() <= 1e-14 * n.norm_squared().max(1e-300) {
                return Err(DenseError::Infeasible);
            }
            let t = (p.rhs[k] - n.dot(x)) / zn;
            *x += z * t;
            self.dual_step(t, &r);
            if !self.add(&n) {
                return Err(DenseError::Infeasible);
            }
            self.active[self.q - 1] = k;
            self.u[self.q - 1] = t;
        }
        loop {
            let Some(pi) = self.most_violated(p, x) else {
                return Ok(());
            };
            let n = p.row(pi);
            let mut up = 0.0;
            loop {
                self.iterations += 1;
                if self.iterations > MAX_ITER {
                    return Err(DenseError::IterationLimit);
                }
                let (z, r) = self.directions(&n);
                // Partial step: the active inequality whose multiplier reaches zero first.
                let mut t1 = f64::INFINITY;
                let mut drop = None;
                for (i, ri) in r.iter().enumerate().take(self.q) {
                    if self.active[i] >= p.n_eq && *ri > 0.0 {
                        let t = self.u[i] / ri;
                        if t < t1 {
                            t1 = t;
                            drop = Some(i);
                        }
                    }
                }
                let zn = z.dot(&n);
                let t2 = if zn > 1e-14 * n.norm_squared().max(1e-300) {
                    (p.rhs[pi] - n.dot(x)) / zn
                } else {
                    f64::INFINITY
                };
                if t2.is_infinite() {
                    // No primal step: a dual step, or infeasible.
                    let Some(k) = drop else {
                        return Err(DenseError::Infeasible);
                    };
                    self.dual_step(t1, &r);
                    up += t1;
                    self.remove(k);
                    continue;
                }
                let t = t1.min(t2);
                *x += z * t;
                self.dual_step(t, &r);
                up += t;
                if t2 <= t1 {
                    if !self.add(&n) {
                        return Err(DenseError::Infeasible);
                    }
                    self.active[self.q - 1] = pi;
                    self.u[self.q - 1] = up;
                    break;
                }
                self.remove(drop.expect("a partial step drops a constraint"));
            }
        }
    }

    /// The violated inequality to add: previously active ones first, then the most
    /// violated (by distance, the residual over the row's norm).
    fn most_violated(&self, p: &DenseProblem, x: &Vec7) -> Option<usize> {
        let mut best: Option<(bool, f64, usize)> = None;
        'rows: for i in p.n_eq..p.n_rows {
            for &a in self.active() {
                if a == i {
                    continue 'rows;
                }
            }
            let n = p.row(i);
            let norm = n.norm();
            if norm == 0.0 {
                continue;
            }
            let viol = (p.rhs[i] - n.dot(x)) / norm;
            if viol <= FEAS_TOL * (1.0 + p.rhs[i].abs() / norm) {
                continue;
            }
            let key = (self.prev[i], viol, i);
            best = match best {
                Some(b) if (b.0, b.1) >= (key.0, key.1) => Some(b),
                _ => Some(key),
            };
        }
        best.map(|b| b.2)
    }

    /// The multipliers of the active set after a step of length `t` along the dual
    /// direction `r`.
    fn dual_step(&mut self, t: f64, r: &[f64; N]) {
        for (u, ri) in self.u.iter_mut().zip(r).take(self.q) {
            *u -= t * ri;
        }
    }

    /// The primal direction `z = J2 J2' n` and the dual direction `r = R^-1 J1' n`.
    fn directions(&self, n: &Vec7) -> (Vec7, [f64; N]) {
        let d = self.j.transpose() * n;
        let mut z = Vec7::zeros();
        for c in self.q..N {
            z += self.j.column(c) * d[c];
        }
        let mut r = [0.0; N];
        for i in (0..self.q).rev() {
            let mut s = d[i];
            for (k, rk) in r.iter().enumerate().take(self.q).skip(i + 1) {
                s -= self.r[(i, k)] * rk;
            }
            r[i] = s / self.r[(i, i)];
        }
        (z, r)
    }

    /// Adds `n` to the active set's factors; `false` when it depends on the active rows.
    fn add(&mut self, n: &Vec7) -> bool {
        if self.q >= N {
            return false;
        }
        let mut d = self.j.transpose() * n;
        for c in (self.q + 1..N).rev() {
            let (a, b) = (d[c - 1], d[c]);
            if b == 0.0 {
                continue;
            }
            let h = a.hypot(b);
            let (cs, sn) = (a / h, b / h);
            d[c - 1] = h;
            d[c] = 0.0;
            for k in 0..N {
                let (t1, t2) = (self.j[(k, c - 1)], self.j[(k, c)]);
                self.j[(k, c - 1)] = cs * t1 + sn * t2;
                self.j[(k, c)] = -sn * t1 + cs * t2;
            }
        }
        if d[self.q].abs() <= 1e-12 * n.norm().max(1e-300) {
            return false;
        }
        for i in 0..=self.q {
            self.r[(i, self.q)] = d[i];
        }
        self.q += 1;
        true
    }

    /// Drops the active constraint at position `l` and restores the factors.
    fn remove(&mut self, l: usize) {
        let q = self.q;
        for c in l..q - 1 {
            for i in 0..N {
                self.r[(i, c)] = self.r[(i, c + 1)];
            }
            self.active[c] = self.active[c + 1];
            self.u[c] = self.u[c + 1];
        }
        for i in 0..N {
            self.r[(i, q - 1)] = 0.0;
        }
        self.q -= 1;
        // The columns after l have one element below the diagonal: rotate it away.
        for j in l..self.q {
            let (a, b) = (self.r[(j, j)], self.r[(j + 1, j)]);
            if b == 0.0 {
                continue;
            }
            let h = a.hypot(b);
            let (cs, sn) = (a / h, b / h);
            for k in j..self.q {
                let (t1, t2) = (self.r[(j, k)], self.r[(j + 1, k)]);
                self.r[(j, k)] = cs * t1 + sn * t2;
                self.r[(j + 1, k)] = -sn * t1 + cs * t2;
            }
            for k in 0..N {
                let (t1, t2) = (self.j[(k, j)], self.j[(k, j + 1)]);
                self.j[(k, j)] = cs * t1 + sn * t2;
                self.j[(k, j + 1)] = -sn * t1 + cs * t2;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qp::problem::{DAMPER_ROWS, LOCK_ROWS, N_VARS, Problem, ProblemData};
    use proptest::prelude::*;

    /// The textbook case: min 1/2 (x^2 + y^2) + x s.t. x + 2 y >= 1 (others free).
    #[test]
    fn a_single_active_inequality_is_found() {
        let mut p = DenseProblem::default();
        p.a[0] = 1.0;
        let mut c = [0.0; N];
        c[0] = 1.0;
        c[1] = 2.0;
        p.push_ge(c, 1.0);
        let mut s = DenseQp::new();
        let x = s.solve(&p).expect("solved");
        assert!(
            (x[0] + 0.6).abs() < 1e-12 && (x[1] - 0.8).abs() < 1e-12,
            "{x}"
        );
        assert_eq!(s.active(), &[0]);
        assert!(s.multipliers()[0] > 0.0);
        // The warm start adds the same row first and needs no drop.
        s.solve(&p).expect("solved");
        assert_eq!(s.iterations, 1);
    }

    #[test]
    fn contradicting_rows_and_an_indefinite_cost_are_refused() {
        let mut p = DenseProblem::default();
        let mut e = [0.0; N];
        e[2] = 1.0;
        p.push_ge(e, 0.5);
        e[2] = -1.0;
        p.push_ge(e, -0.4);
        assert_eq!(DenseQp::new().solve(&p), Err(DenseError::Infeasible));
        let mut p = DenseProblem::default();
        p.g[(3, 3)] = -1.0;
        assert_eq!(DenseQp::new().solve(&p), Err(DenseError::NotConvex));
    }

    /// A random problem of the loop's shape: a positive definite cost, boxes around
    /// zero, up to `DAMPER_ROWS` dampers, the lock's equalities or none.
    fn problem() -> impl Strategy<Value = (ProblemData, bool)> {
        (
            prop::collection::vec(-1.0f64..1.0, 7 * 9),
            prop::collection::vec(-1.0f64..1.0, 7),
            prop::collection::vec(0.01f64..0.5, 14),
            prop::collection::vec(-1.0f64..1.0, 7 * DAMPER_ROWS),
            prop::collection::vec(-0.05f64..0.2, DAMPER_ROWS),
            0usize..=DAMPER_ROWS,
            prop::collection::vec(-1.0f64..1.0, 7 * LOCK_ROWS),
            any::<bool>(),
            prop::collection::vec(-8.0f64..8.0, 7 * N_VARS),
        )
            .prop_map(|(m, c, bx, da, db, nd, la, locked, ma)| {
                let mut d = ProblemData::default();
                let m = nalgebra::SMatrix::<f64, 9, 7>::from_column_slice(&m);
                let g = m.transpose() * m + SMatrix::<f64, 7, 7>::identity() * 1e-3;
                for i in 0..7 {
                    for j in 0..7 {
                        d.p[i][j] = g[(i, j)];
                    }
                    d.c[i] = c[i];
                    d.lo[i] = -bx[2 * i];
                    d.hi[i] = bx[2 * i + 1];
                }
                for k in 0..nd {
                    d.damper_a[k] = core::array::from_fn(|j| da[7 * k + j]);
                    // Zero is feasible for every damper with b >= 0; a negative b (an
                    // escape) may make the problem infeasible, which both must say.
                    d.damper_b[k] = db[k];
                }
                for k in 0..LOCK_ROWS {
                    d.lock_a[k] = core::array::from_fn(|j| la[7 * k + j]);
                }
                for k in 0..N_VARS {
                    d.motor_a[k] = core::array::from_fn(|j| ma[7 * k + j]);
                }
                (d, locked)
            })
    }

    fn dense_of(d: &ProblemData, locked: bool) -> DenseProblem {
        let mut p = DenseProblem::default();
        d.to_dense(locked, &mut p);
        p
    }

    fn cost(d: &ProblemData, x: &[f64]) -> f64 {
        let mut f = 0.0;
        for i in 0..N {
            f += d.c[i] * x[i];
            for j in 0..N {
                f += 0.5 * d.p[i][j] * x[i] * x[j];
            }
        }
        f
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        /// The active-set solution satisfies every row and costs no more than clarabel's
        /// (the problem is strictly convex, so both find the one minimum); where clarabel
        /// solves, the active-set solver solves too.
        #[test]
        fn the_active_set_solver_agrees_with_clarabel((d, locked) in problem()) {
            let mut reference = Problem::new(locked);
            let p = dense_of(&d, locked);
            let mut s = DenseQp::new();
            let ours = s.solve(&p);
            match reference.solve(&d) {
                Ok(z) => {
                    let x = ours.expect("clarabel solved, the active set did not");
                    for i in 0..p.n_rows {
                        let lhs = p.row(i).dot(&x);
                        if i < p.n_eq {
                            prop_assert!((lhs - p.rhs[i]).abs() < 1e-9, "equality {i}: {lhs} vs {}", p.rhs[i]);
                        } else {
                            prop_assert!(lhs >= p.rhs[i] - 1e-9, "row {i}: {lhs} < {}", p.rhs[i]);
                        }
                    }
                    let (fo, fr) = (cost(&d, x.as_slice()), cost(&d, &z));
                    prop_assert!(fo <= fr + 1e-6 * (1.0 + fr.abs()), "ours {fo} clarabel {fr}");
                    let gap = (x - Vec7::from(z)).norm();
                    prop_assert!(gap < 1e-3, "solutions differ by {gap}");
                    // Warm-started again: the same solution.
                    let again = s.solve(&p).expect("solved again");
                    prop_assert!((again - x).norm() < 1e-9);
                }
                Err(_) => {
                    // clarabel's interior point may give up on a problem whose feasible set is
                    // thin; whatever the active-set solver returns must then be feasible.
                    if let Ok(x) = ours {
                        for i in p.n_eq..p.n_rows {
                            prop_assert!(p.row(i).dot(&x) >= p.rhs[i] - 1e-9);
                        }
                    }
                }
            }
        }
    }
}
