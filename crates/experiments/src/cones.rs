//! The exact approach map: for every skin vertex over the lungs and every direction bin
//! of the sampled analysis ([`collision::workspace::direction_bin`]), a deterministic
//! search decides the question the sampled analysis asks of its samples: is there a
//! collision-free configuration ([`Scene::check`], margin 0; q1..q6 within their limits,
//! q7 = 0) whose tip lies within the tip tolerance (5 mm, the sampled analysis's bin
//! radius) of the vertex and whose needle direction lies in the bin?
//!
//! The search, per (vertex, bin) and independent of the other bins ([`bin_witness`]):
//!
//! 1. **Coarse**: the needle-task IK ([`kinematics::ik::solve`], q7 locked) with the tip
//!    on the vertex and the needle along the bin's centre, then along four directions
//!    halfway to its corners ([`candidates`]), each from several seeds spread over the
//!    limits (the needle's roll is free, so a colliding solution does not hide a free
//!    one).
//! 2. **Fine**, only when the coarse step came near (an IK solution in the bin that
//!    collides, or a best-effort configuration whose tip is within
//!    [`ExactConfig::near_distance`] of the vertex and whose needle is within one bin
//!    width of the bin): a 5 x 5 grid of directions over the bin, edges included
//!    ([`dense_candidates`], nearest to the coarse result first), with the tip on the
//!    vertex, lifted off the skin along the outward normal, and backed off along the
//!    needle, each by 90 % of the tolerance; the IK starts from the coarse results.
//!
//! Every configuration the IK returns, converged or not (its best effort against a joint
//! limit is the nearest reachable pose), is tested against the criterion itself by FK
//! ([`meets`]), so a reached bin always has a witness that the sampled analysis would
//! have counted.

use collision::math::Vector3;
use collision::scene::Scene;
use collision::workspace::{N_DIR_BINS, WorkspaceResult, bin_directions, direction_bin, tangents};
use kinematics::ik::{self, IkError, IkOptions, SolveOptions, Target};
use kinematics::{JointVector, Point3};

/// Settings of the exact map.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExactConfig {
    /// IK seeds per direction. Default 4.
    pub attempts: u64,
    /// Random restarts of each IK solve. Default 4.
    pub restarts: u32,
    /// Collision margin (m). Default 0 (the sampled analysis's).
    pub margin: f64,
    /// Worker threads (0 = all cores).
    pub threads: usize,
    /// Largest distance of the tip from the vertex (m). Default 0.005 (the sampled
    /// analysis's bin radius).
    pub tip_tolerance: f64,
    /// The fine search runs when a coarse IK result's tip came this close to the vertex
    /// (m). Default 0.02.
    pub near_distance: f64,
}

impl Default for ExactConfig {
    fn default() -> Self {
        Self {
            attempts: 4,
            restarts: 4,
            margin: 0.0,
            threads: 0,
            tip_tolerance: 0.005,
            near_distance: 0.02,
        }
    }
}

/// The polar range `(th0, th1)` and azimuth range `(ph0, ph1)` (rad, `ph1 > ph0`, about
/// `t.0` toward `t.1`) of bin `k` at a vertex with inward normal `n_in`.
fn bin_box(k: usize, n_in: &Vector3, t: &(Vector3, Vector3)) -> (f64, f64, f64, f64) {
    let c = bin_directions(k, n_in, t);
    let polar = |d: &Vector3| d.dot(n_in).clamp(-1.0, 1.0).acos();
    let azimuth = |d: &Vector3| d.dot(&t.1).atan2(d.dot(&t.0));
    let (th0, th1) = (polar(&c[0]), polar(&c[2]));
    if th0 < 1e-9 {
        // The cap around the normal: every azimuth.
        return (0.0, th1, -std::f64::consts::PI, std::f64::consts::PI);
    }
    let ph0 = azimuth(&c[3]);
    let mut ph1 = azimuth(&c[2]);
    if ph1 <= ph0 {
        ph1 += std::f64::consts::TAU;
    }
    (th0, th1, ph0, ph1)
}

/// The direction at polar angle `th` and azimuth `ph` about `n_in`.
fn direction(n_in: &Vector3, t: &(Vector3, Vector3), th: f64, ph: f64) -> Vector3 {
    (n_in * th.cos() + (t.0 * ph.cos() + t.1 * ph.sin()) * th.sin()).normalize()
}

/// The candidate directions of bin `k` at a vertex with inward normal `n_in`: the centre,
/// then the four directions halfway to the corners.
pub fn candidates(k: usize, n_in: &Vector3) -> Vec<Vector3> {
    let t = tangents(n_in);
    let c = bin_directions(k, n_in, &t);
    let (th0, th1, ph0, ph1) = bin_box(k, n_in, &t);
    let centre = if th0 < 1e-9 {
        *n_in
    } else {
        direction(n_in, &t, 0.5 * (th0 + th1), 0.5 * (ph0 + ph1))
    };
    let mut out = vec![centre];
    out.extend(c.iter().map(|d| (centre + d.normalize()).normalize()));
    out.retain(|d| direction_bin(d, n_in, &t) == Some(k));
    out
}

/// The fine search's directions of bin `k`: a 5 x 5 grid over its polar and azimuth
/// ranges at 2 %, 25 %, 50 %, 75 % and 98 % of each (the cap: 3 polar angles x 8
/// azimuths and the normal), every one inside the bin.
pub fn dense_candidates(k: usize, n_in: &Vector3) -> Vec<Vector3> {
    let t = tangents(n_in);
    let (th0, th1, ph0, ph1) = bin_box(k, n_in, &t);
    const F: [f64; 5] = [0.02, 0.25, 0.5, 0.75, 0.98];
    let mut out = Vec::new();
    if th0 < 1e-9 {
        out.push(*n_in);
        for f in [0.33, 0.67, 0.98] {
            for j in 0..8 {
                let ph = ph0 + (j as f64 + 0.5) / 8.0 * (ph1 - ph0);
                out.push(direction(n_in, &t, f * th1, ph));
            }
        }
    } else {
        for f in F {
            for g in F {
                out.push(direction(
                    n_in,
                    &t,
                    th0 + f * (th1 - th0),
                    ph0 + g * (ph1 - ph0),
                ));
            }
        }
    }
    out.retain(|d| direction_bin(d, n_in, &t) == Some(k));
    out
}

/// The (vertex, bin) pair the search decides: the vertex `p` (scene frame), its inward
/// normal and tangents, and the bin.
#[derive(Clone, Copy, Debug)]
pub struct Approach {
    /// The skin vertex (m, scene frame).
    pub p: Vector3,
    /// Its inward unit normal.
    pub n_in: Vector3,
    /// The bin.
    pub bin: usize,
}

impl Approach {
    /// The pair of vertex `v` of `result` and bin `k`.
    pub fn of(result: &WorkspaceResult, v: usize, k: usize) -> Self {
        Self {
            p: result.skin.vertices[v],
            n_in: -result.normals[v],
            bin: k,
        }
    }
}

/// Whether `q` is an approach the sampled analysis would count for `a`: within the
/// joint limits with q7 = 0, the tip within `cfg.tip_tolerance` of the vertex, the
/// needle direction in the bin, and collision-free at `cfg.margin`.
pub fn meets(scene: &Scene, a: &Approach, q: &JointVector, cfg: &ExactConfig) -> bool {
    let model = &scene.robot().model;
    let (tip, d) = tip_of(scene, q);
    let t = tangents(&a.n_in);
    model.within_limits(q)
        && q[6] == 0.0f64.clamp(model.joint(6).lower, model.joint(6).upper)
        && (tip - a.p).norm_squared() <= cfg.tip_tolerance * cfg.tip_tolerance
        && direction_bin(&d, &a.n_in, &t) == Some(a.bin)
        && scene.check(q, cfg.margin).is_ok()
}

/// The tip position and needle direction of `q` (scene frame).
fn tip_of(scene: &Scene, q: &JointVector) -> (Vector3, Vector3) {
    let (_, tip) = scene.place(q);
    (
        tip.translation.vector,
        tip.rotation.matrix().column(2).into_owned(),
    )
}

/// The IK seed of attempt `attempt`: mid-range first, then spread over the limits; q7 = 0.
fn spread_seed(scene: &Scene, attempt: u64) -> JointVector {
    let model = &scene.robot().model;
    let mut seed = JointVector::zeros();
    for j in 0..6 {
        let jt = model.joint(j);
        let u = if attempt == 0 {
            0.5
        } else {
            collision::workspace::radical_inverse(attempt, [2, 3, 5, 7, 11, 13][j])
        };
        seed[j] = jt.lower + u * (jt.upper - jt.lower);
    }
    seed
}

/// The needle-task IK from `seed` with the tip on `p` along `d` (scene frame): the
/// solution, or the best configuration of a failed solve; `converged` tells which.
fn solve_needle(
    scene: &Scene,
    p: &Vector3,
    d: &Vector3,
    seed: &JointVector,
    restarts: u32,
    rng: u64,
) -> Option<(JointVector, bool)> {
    let inv = scene.base_pose().inverse();
    let target = Target::Needle {
        tip: inv * Point3::from(*p) - Point3::origin(),
        axis: inv.rotation * d,
    };
    let so = SolveOptions {
        ik: IkOptions {
            locked: 1 << 6,
            ..IkOptions::default()
        },
        max_restarts: restarts,
        seed: rng,
        ..SolveOptions::default()
    };
    match ik::solve(&scene.robot().model, seed, &target, &so) {
        Ok(sol) => Some((sol.q, true)),
        Err(
            IkError::NotConverged { best, .. }
            | IkError::JointLimit { best, .. }
            | IkError::Singular { best, .. },
        ) => Some((best, false)),
        Err(_) => None,
    }
}

/// A collision-free configuration with the tip on `p` and the needle along `d` (scene
/// frame), if the IK finds one.
pub fn place_needle(
    scene: &Scene,
    p: &Vector3,
    d: &Vector3,
    cfg: &ExactConfig,
) -> Option<JointVector> {
    (0..cfg.attempts).find_map(|attempt| {
        let seed = spread_seed(scene, attempt);
        match solve_needle(scene, p, d, &seed, cfg.restarts, 0xC0E5 + attempt * 7919) {
            Some((q, true)) if scene.check(&q, cfg.margin).is_ok() => Some(q),
            _ => None,
        }
    })
}

/// A witness of `a`: a configuration that [`meets`] it, found by the coarse and the fine
/// search (see the module documentation); `None` when neither finds one.
pub fn bin_witness(scene: &Scene, a: &Approach, cfg: &ExactConfig) -> Option<JointVector> {
    let t = tangents(&a.n_in);
    let (th0, th1, ph0, ph1) = bin_box(a.bin, &a.n_in, &t);
    // One bin width: the polar range, and the azimuth range at the bin's outer edge.
    let width = (th1 - th0)
        .max((ph1 - ph0) * th1.sin())
        .min(std::f64::consts::PI);
    let dense = dense_candidates(a.bin, &a.n_in);
    // The coarse step; its near results (one per seed, the nearest to the bin) start the
    // fine step.
    let mut starts: Vec<(f64, JointVector, Vector3)> = Vec::new();
    for attempt in 0..cfg.attempts {
        let seed = spread_seed(scene, attempt);
        let mut best: Option<(f64, JointVector, Vector3)> = None;
        for d in candidates(a.bin, &a.n_in) {
            let rng = 0xC0E5 + attempt * 7919;
            let Some((q, _)) = solve_needle(scene, &a.p, &d, &seed, cfg.restarts, rng) else {
                continue;
            };
            if meets(scene, a, &q, cfg) {
                return Some(q);
            }
            let (tip, dq) = tip_of(scene, &q);
            let angle = dense
                .iter()
                .map(|c| c.dot(&dq).clamp(-1.0, 1.0).acos())
                .fold(f64::INFINITY, f64::min);
            let off = (tip - a.p).norm();
            if off <= cfg.near_distance && angle <= width {
                let score = off / cfg.tip_tolerance + angle / width;
                if best.as_ref().is_none_or(|b| score < b.0) {
                    best = Some((score, q, dq));
                }
            }
        }
        starts.extend(best);
    }
    starts.sort_by(|x, y| x.0.total_cmp(&y.0));
    for (_, start, dq) in &starts {
        let mut dirs = dense.clone();
        dirs.sort_by(|x, y| y.dot(dq).total_cmp(&x.dot(dq)));
        for d in &dirs {
            let lift = 0.9 * cfg.tip_tolerance;
            for tip in [a.p, a.p - a.n_in * lift, a.p - d * lift] {
                if let Some((q, _)) = solve_needle(scene, &tip, d, start, 0, 0)
                    && meets(scene, a, &q, cfg)
                {
                    return Some(q);
                }
            }
        }
    }
    None
}

/// The reachable bins (bit `k` = bin `k`) of vertex `v` of `result`, over the bins of
/// `bins` (all when `None`). Each bin is decided on its own: the answer for a bin does
/// not depend on which other bins are asked.
pub fn vertex_map(
    scene: &Scene,
    result: &WorkspaceResult,
    v: usize,
    bins: Option<&[usize]>,
    cfg: &ExactConfig,
) -> u128 {
    let all: Vec<usize> = (0..N_DIR_BINS).collect();
    let mut bits = 0u128;
    for &k in bins.unwrap_or(&all) {
        if bin_witness(scene, &Approach::of(result, v, k), cfg).is_some() {
            bits |= 1u128 << k;
        }
    }
    bits
}

/// The exact map of `vertices` (indices into `result`'s skin): one direction set per
/// skin vertex of `result` (0 for the vertices not listed). Parallel over the vertices.
pub fn exact_map(
    scene: &Scene,
    result: &WorkspaceResult,
    vertices: &[usize],
    bins: Option<&[usize]>,
    cfg: &ExactConfig,
) -> Vec<u128> {
    let threads = if cfg.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        cfg.threads
    };
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut out = vec![0u128; result.skin.vertices.len()];
    let found: Vec<Vec<(usize, u128)>> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some(&v) = vertices.get(i) else { break };
                        mine.push((v, vertex_map(scene, result, v, bins, cfg)));
                    }
                    mine
                })
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    for (v, b) in found.into_iter().flatten() {
        out[v] = b;
    }
    out
}

/// Where the exact map and the sampled analysis disagree over `vertices`: (pairs only
/// the sampled analysis reached, pairs only the exact map reached).
pub fn disagreement(
    sampled: &[u128],
    exact: &[u128],
    vertices: &[usize],
    bins: u128,
) -> (u32, u32) {
    vertices.iter().fold((0, 0), |(a, b), &v| {
        let s = sampled[v] & bins;
        (
            a + (s & !exact[v]).count_ones(),
            b + (exact[v] & !s).count_ones(),
        )
    })
}
