//! The exact approach map: for every skin vertex over the lungs and every direction bin
//! of the sampled analysis ([`collision::workspace::direction_bin`]), the needle-task IK
//! ([`kinematics::ik::solve`], q7 held at 0 as in the sampled analysis) places the tip on
//! the vertex with the needle along the bin's centre direction (then, if that fails,
//! along four directions halfway to the bin's corners), and the scene's collision check
//! ([`Scene::check`], margin 0) decides. The needle's roll is free: each direction is
//! tried from several IK seeds, so a colliding solution does not hide a free one.

use collision::math::Vector3;
use collision::scene::Scene;
use collision::workspace::{N_DIR_BINS, WorkspaceResult, bin_directions, direction_bin, tangents};
use kinematics::ik::{self, IkOptions, SolveOptions, Target};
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
}

impl Default for ExactConfig {
    fn default() -> Self {
        Self {
            attempts: 4,
            restarts: 4,
            margin: 0.0,
            threads: 0,
        }
    }
}

/// The candidate directions of bin `k` at a vertex with inward normal `n_in`: the centre,
/// then the four directions halfway to the corners.
pub fn candidates(k: usize, n_in: &Vector3) -> Vec<Vector3> {
    let t = tangents(n_in);
    let c = bin_directions(k, n_in, &t);
    // Corners: (th0, ph0), (th0, ph1), (th1, ph1), (th1, ph0); the first ring (th0 = 0)
    // is the cap around the normal.
    let polar = |d: &Vector3| d.dot(n_in).clamp(-1.0, 1.0).acos();
    let azimuth = |d: &Vector3| d.dot(&t.1).atan2(d.dot(&t.0));
    let (th0, th1) = (polar(&c[0]), polar(&c[2]));
    let centre = if th0 < 1e-9 {
        *n_in
    } else {
        let ph0 = azimuth(&c[3]);
        let mut ph1 = azimuth(&c[2]);
        if ph1 <= ph0 {
            ph1 += std::f64::consts::TAU;
        }
        let (th, ph) = (0.5 * (th0 + th1), 0.5 * (ph0 + ph1));
        (n_in * th.cos() + (t.0 * ph.cos() + t.1 * ph.sin()) * th.sin()).normalize()
    };
    let mut out = vec![centre];
    out.extend(c.iter().map(|d| (centre + d.normalize()).normalize()));
    out.retain(|d| direction_bin(d, n_in, &t) == Some(k));
    out
}

/// A collision-free configuration with the tip on `p` and the needle along `d` (scene
/// frame), if the IK finds one.
pub fn place_needle(
    scene: &Scene,
    p: &Vector3,
    d: &Vector3,
    cfg: &ExactConfig,
) -> Option<JointVector> {
    let model = &scene.robot().model;
    let inv = scene.base_pose().inverse();
    let target = Target::Needle {
        tip: inv * Point3::from(*p) - Point3::origin(),
        axis: inv.rotation * d,
    };
    for attempt in 0..cfg.attempts {
        let mut seed = JointVector::zeros();
        for j in 0..6 {
            let jt = model.joint(j);
            // Seeds spread over the limits (the first at mid-range).
            let u = if attempt == 0 {
                0.5
            } else {
                collision::workspace::radical_inverse(attempt, [2, 3, 5, 7, 11, 13][j])
            };
            seed[j] = jt.lower + u * (jt.upper - jt.lower);
        }
        let so = SolveOptions {
            ik: IkOptions {
                locked: 1 << 6,
                ..IkOptions::default()
            },
            max_restarts: cfg.restarts,
            seed: 0xC0E5 + attempt * 7919,
            ..SolveOptions::default()
        };
        let Ok(sol) = ik::solve(model, &seed, &target, &so) else {
            continue;
        };
        if scene.check(&sol.q, cfg.margin).is_ok() {
            return Some(sol.q);
        }
    }
    None
}

/// The reachable bins (bit `k` = bin `k`) of vertex `v` of `result`, over the bins of
/// `bins` (all when `None`).
pub fn vertex_map(
    scene: &Scene,
    result: &WorkspaceResult,
    v: usize,
    bins: Option<&[usize]>,
    cfg: &ExactConfig,
) -> u128 {
    let n_in = -result.normals[v];
    let p = result.skin.vertices[v];
    let all: Vec<usize> = (0..N_DIR_BINS).collect();
    let mut bits = 0u128;
    for &k in bins.unwrap_or(&all) {
        if candidates(k, &n_in)
            .iter()
            .any(|d| place_needle(scene, &p, d, cfg).is_some())
        {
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
