//! Branch-and-bound along a capsule axis on bounds of an obstacle's signed distance:
//! the proofs behind the fast checks ([`seg_check`]) and the distance searches
//! ([`seg_min`]), and the analytic distance of a 2-D box.

use crate::math::Vector3;
use crate::robot::Capsule;

/// Smallest interval (m) the bound search refines to before deciding.
pub(super) const MIN_LEN: f64 = 1e-4;

/// Relative tolerance of [`Scene::min_distance`](super::Scene::min_distance): distances are found to
/// `max(absolute tolerance, 2% of the distance)` (velocity scaling needs no more far away).
const REL_TOL: f64 = 0.02;

/// The outcome of [`seg_check`].
pub(super) enum Seg {
    /// Proven clear of the threshold.
    Clear,
    /// Proven at or below it: the sampled upper bound that proved it.
    Hit(f64),
    /// Undecided at the finest interval.
    Unsure,
}

/// The undecided parts of a capsule axis left by [`seg_check`]: parameter intervals that
/// together cover every point the bounds could not clear (touching intervals are merged;
/// when the array is full the last one is widened, so the cover stays complete).
pub(super) struct Spans {
    n: usize,
    s: [(f64, f64); 8],
}

impl Spans {
    /// No span.
    pub(super) fn new() -> Self {
        Spans {
            n: 0,
            s: [(0.0, 0.0); 8],
        }
    }

    fn add(&mut self, t0: f64, t1: f64) {
        let full = self.n == self.s.len();
        if let Some(last) = self.s[..self.n].last_mut()
            && (last.1 == t0 || last.0 == t1 || full)
        {
            *last = (last.0.min(t0), last.1.max(t1));
            return;
        }
        self.s[self.n] = (t0, t1);
        self.n += 1;
    }

    /// The spans, as `(t0, t1)` parameter intervals.
    pub(super) fn iter(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.s[..self.n].iter().copied()
    }
}

/// Branch-and-bound along a capsule axis: whether `min_t F(c(t)) > thresh` for a
/// 1-Lipschitz `F`, given a lower bound `lo <= F` and an upper bound `up >= F` (for an
/// exact analytic `F` both are `F`). `Hit` when some sampled upper bound is at or below
/// `thresh`; `Unsure` when intervals shrink below [`MIN_LEN`] undecided, with the
/// undecided intervals in `spans`.
#[inline]
pub(super) fn seg_check(
    lo: &impl Fn(&Vector3) -> f64,
    up: &impl Fn(&Vector3) -> f64,
    c: &Capsule,
    thresh: f64,
    min_len: f64,
    spans: &mut Spans,
) -> Seg {
    let len = (c.b - c.a).norm();
    let fa = lo(&c.a);
    let fb = lo(&c.b);
    for p in [&c.a, &c.b] {
        let u = up(p);
        if u <= thresh {
            return Seg::Hit(u);
        }
    }
    let mut stack = [(0.0f64, 0.0f64, 0.0f64, 0.0f64); 48];
    let mut top = 1usize;
    stack[0] = (0.0, fa, 1.0, fb);
    let mut unsure = false;
    while top > 0 {
        top -= 1;
        let (t0, f0, t1, f1) = stack[top];
        let l = (t1 - t0) * len;
        let lb = 0.5 * (f0 + f1 - l);
        if lb > thresh {
            continue;
        }
        if l < min_len || top + 2 > stack.len() {
            // Undecided here; keep looking elsewhere for a proven hit.
            unsure = true;
            spans.add(t0, t1);
            continue;
        }
        let tm = 0.5 * (t0 + t1);
        let pm = c.at(tm);
        let fm = lo(&pm);
        let um = up(&pm);
        if um <= thresh {
            return Seg::Hit(um);
        }
        // Explore the lower half first (popped first).
        if f0 < f1 {
            stack[top] = (tm, fm, t1, f1);
            stack[top + 1] = (t0, f0, tm, fm);
        } else {
            stack[top] = (t0, f0, tm, fm);
            stack[top + 1] = (tm, fm, t1, f1);
        }
        top += 2;
    }
    if unsure { Seg::Unsure } else { Seg::Clear }
}

/// Branch-and-bound minimum of `f` (Lipschitz constant `lip`) along a capsule axis, to
/// `tol`: (min value, parameter).
///
/// Intervals that cannot go below `cap` are pruned (the caller already knows something
/// nearer); the result is then `>= cap` and only meaningful when below it.
pub(super) fn seg_min(
    f: &impl Fn(&Vector3) -> f64,
    lip: f64,
    c: &Capsule,
    tol: f64,
    cap: f64,
) -> (f64, f64) {
    let len = (c.b - c.a).norm();
    let fa = f(&c.a);
    let fb = f(&c.b);
    let (mut best, mut bt) = if fa <= fb { (fa, 0.0) } else { (fb, 1.0) };
    if best > cap && 0.5 * (fa + fb - lip * len) >= cap {
        return (best, bt);
    }
    let mut stack = [(0.0f64, 0.0f64, 0.0f64, 0.0f64); 48];
    let mut top = 1usize;
    stack[0] = (0.0, fa, 1.0, fb);
    while top > 0 {
        top -= 1;
        let (t0, f0, t1, f1) = stack[top];
        let l = (t1 - t0) * len;
        let tol = tol.max(REL_TOL * best);
        if 0.5 * (f0 + f1 - lip * l) >= best.min(cap) - tol {
            continue;
        }
        let tm = 0.5 * (t0 + t1);
        let fm = f(&c.at(tm));
        if fm < best {
            best = fm;
            bt = tm;
        }
        if lip * l > tol && top + 2 <= stack.len() {
            stack[top] = (tm, fm, t1, f1);
            stack[top + 1] = (t0, f0, tm, fm);
            top += 2;
        }
    }
    (best, bt)
}

/// Exact signed distance to a 2-D box centred at `c` with half sizes `h`.
#[inline]
pub(super) fn box2(px: f64, py: f64, cx: f64, cy: f64, hx: f64, hy: f64) -> f64 {
    let qx = (px - cx).abs() - hx;
    let qy = (py - cy).abs() - hy;
    let ox = qx.max(0.0);
    let oy = qy.max(0.0);
    (ox * ox + oy * oy).sqrt() + qx.max(qy).min(0.0)
}

/// Unit central-difference gradient of `f` at `p` with step `e` (+z where flat).
pub(super) fn num_gradient(f: &impl Fn(&Vector3) -> f64, p: &Vector3, e: f64) -> Vector3 {
    let g = Vector3::new(
        f(&(p + Vector3::x() * e)) - f(&(p - Vector3::x() * e)),
        f(&(p + Vector3::y() * e)) - f(&(p - Vector3::y() * e)),
        f(&(p + Vector3::z() * e)) - f(&(p - Vector3::z() * e)),
    );
    g.try_normalize(1e-15).unwrap_or(Vector3::z())
}
