//! The paper's experiment 1: the collision-free workspace over the patient's skin.
//!
//! Deterministic samples of q1..q6 (a Halton sequence in bases 2, 3, 5, 7, 11, 13 over
//! the joint limits; q7 = 0) are placed by FK and checked against the scene
//! ([`Scene::check_placed_fast`]: same free/colliding answer as [`Scene::check`]).
//! Every free tip pose within `bin_radius` (5 mm) of a skin vertex whose needle axis
//! points into the body (`d . n_in > 0`) counts for that vertex, and sets one of
//! [`N_DIR_BINS`] direction bins over the inward hemisphere: rings of 15 deg of polar
//! angle from the inward normal with 1, 6, 10, 14, 18 and 22 azimuth sectors (about
//! equal solid angle). The dexterity of a vertex is its number of populated bins.
//!
//! Parallel on a rayon pool; each worker owns one accumulator (`4 + 16` bytes per
//! vertex), so memory is bounded by `threads x vertices`, whatever N.

use crate::math::Vector3;
use crate::mesh::TriMesh;
use crate::phantom::inside_lung;
use crate::scene::{Obstacle, Other, Scene};
use kinematics::JointVector;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicU64, Ordering};

/// Number of direction bins over the hemisphere.
pub const N_DIR_BINS: usize = 71;
const RINGS: [usize; 6] = [1, 6, 10, 14, 18, 22];
const RING_START: [usize; 6] = [0, 1, 7, 17, 31, 49];

/// Parameters of the analysis (TOML section `[workspace]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorkspaceConfig {
    /// Number of configurations (default 1.77e6, the paper's).
    pub samples: u64,
    /// Safety margin of the collision check (m). Default 0.
    pub margin: f64,
    /// Radius around each skin vertex within which a tip pose counts (m). Default 0.005.
    pub bin_radius: f64,
    /// Worker threads (0 = all cores).
    pub threads: usize,
    /// Samples per work block (progress granularity). Default 8192.
    pub block: u64,
    /// Skin vertices whose approach cones are written (empty = the three most dexterous
    /// vertices over the lungs).
    pub cone_vertices: Vec<usize>,
    /// Length of the drawn approach cones (m). Default 0.04.
    pub cone_length: f64,
    /// Sample a regular grid of `n^6` configurations (`n = floor(samples^(1/6))`,
    /// cell centres over the joint limits) instead of the Halton sequence. Default false.
    pub grid: bool,
}

impl Default for WorkspaceConfig {
    fn default() -> Self {
        Self {
            samples: 1_770_000,
            margin: 0.0,
            bin_radius: 0.005,
            threads: 0,
            block: 8192,
            cone_vertices: Vec::new(),
            cone_length: 0.04,
            grid: false,
        }
    }
}

/// Why the analysis could not run or write its outputs.
#[derive(Debug, thiserror::Error)]
pub enum WorkspaceError {
    /// The scene has no skin structure to bin on.
    #[error("the scene has no skin mesh to bin tip poses on")]
    NoSkin,
    /// Invalid parameter.
    #[error("workspace config: {0}")]
    Config(String),
    /// Writing an output failed.
    #[error("writing {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// PNG encoding failed.
    #[error("encoding {path}: {message}")]
    Png {
        /// The file.
        path: String,
        /// The encoder's message.
        message: String,
    },
}

/// Numbers of the run (written as `summary.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorkspaceSummary {
    /// Configurations sampled.
    pub samples: u64,
    /// Colliding configurations (any pair).
    pub colliding: u64,
    /// Of which self-collisions.
    pub colliding_self: u64,
    /// Of which with the bore.
    pub colliding_bore: u64,
    /// Of which with the table.
    pub colliding_table: u64,
    /// Of which with the patient.
    pub colliding_patient: u64,
    /// Share of colliding configurations.
    pub colliding_share: f64,
    /// Free configurations whose tip lies within the bin radius of some skin vertex
    /// with the needle pointing into the body.
    pub free_near_skin: u64,
    /// Skin vertices.
    pub vertices: usize,
    /// Skin vertices with at least one approach.
    pub vertices_reachable: usize,
    /// Skin vertices over the lungs.
    pub vertices_over_lungs: usize,
    /// Of these, reachable.
    pub vertices_over_lungs_reachable: usize,
    /// Share of skin vertices over the lungs that are reachable.
    pub over_lungs_reachable_share: f64,
    /// Mean number of approach directions over the reachable vertices over the lungs
    /// (0 when none is reached).
    pub over_lungs_mean_directions: f64,
    /// Maximum number of approach directions of any vertex.
    pub max_directions: u32,
    /// Direction bins per vertex.
    pub direction_bins: usize,
    /// Wall time (s).
    pub seconds: f64,
    /// Samples per second.
    pub samples_per_second: f64,
    /// Threads used.
    pub threads: usize,
}

/// Per-vertex results and the summary.
#[derive(Clone, Debug, PartialEq)]
pub struct WorkspaceResult {
    /// The skin mesh binned on (scene frame, m).
    pub skin: TriMesh,
    /// Outward unit normals of the skin vertices.
    pub normals: Vec<Vector3>,
    /// Approach tip poses per vertex.
    pub counts: Vec<u32>,
    /// Populated direction bins per vertex (bit `k` = bin `k`).
    pub directions: Vec<u128>,
    /// Whether the vertex lies over a lung.
    pub over_lung: Vec<bool>,
    /// The summary numbers.
    pub summary: WorkspaceSummary,
}

impl WorkspaceResult {
    /// Number of approach directions of vertex `v`.
    pub fn dexterity(&self, v: usize) -> u32 {
        self.directions[v].count_ones()
    }
}

/// Radical inverse of `i` in base `b` (the Halton coordinate).
pub fn radical_inverse(mut i: u64, b: u64) -> f64 {
    let inv = 1.0 / b as f64;
    let mut f = inv;
    let mut r = 0.0;
    while i > 0 {
        r += f * (i % b) as f64;
        i /= b;
        f *= inv;
    }
    r
}

/// The `i`-th sample (0-based) of joints 1..6 over the model's limits; q7 = 0.
pub fn sample(scene: &Scene, i: u64) -> JointVector {
    const BASES: [u64; 6] = [2, 3, 5, 7, 11, 13];
    let m = &scene.robot().model;
    let mut q = JointVector::zeros();
    for (j, &b) in BASES.iter().enumerate() {
        let u = radical_inverse(i + 1, b);
        let jt = m.joint(j);
        q[j] = jt.lower + u * (jt.upper - jt.lower);
    }
    q[6] = 0.0f64.clamp(m.joint(6).lower, m.joint(6).upper);
    q
}

/// Points per joint of the regular grid for a budget of `samples` (`floor(samples^(1/6))`,
/// at least 1).
pub fn grid_side(samples: u64) -> u64 {
    let mut n = (samples as f64).powf(1.0 / 6.0).floor().max(1.0) as u64;
    while (n + 1).pow(6) <= samples {
        n += 1;
    }
    while n > 1 && n.pow(6) > samples {
        n -= 1;
    }
    n
}

/// The `i`-th configuration of the regular grid with `side` points per joint (cell
/// centres over the limits of joints 1..6, joint 1 fastest); q7 = 0.
pub fn grid_sample(scene: &Scene, side: u64, i: u64) -> JointVector {
    let m = &scene.robot().model;
    let mut q = JointVector::zeros();
    let mut r = i;
    for j in 0..6 {
        let u = ((r % side) as f64 + 0.5) / side as f64;
        r /= side;
        let jt = m.joint(j);
        q[j] = jt.lower + u * (jt.upper - jt.lower);
    }
    q[6] = 0.0f64.clamp(m.joint(6).lower, m.joint(6).upper);
    q
}

/// The `i`-th configuration of the run `cfg` (Halton or grid).
fn config_sample(scene: &Scene, cfg: &WorkspaceConfig, i: u64) -> JointVector {
    if cfg.grid {
        grid_sample(scene, grid_side(cfg.samples), i)
    } else {
        sample(scene, i)
    }
}

/// Configurations the run `cfg` evaluates (`samples`, or `n^6` on the grid).
pub fn sample_count(cfg: &WorkspaceConfig) -> u64 {
    if cfg.grid {
        grid_side(cfg.samples).pow(6)
    } else {
        cfg.samples
    }
}

/// Tangent basis (t1, t2) of a unit normal.
pub fn tangents(n: &Vector3) -> (Vector3, Vector3) {
    let a = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let t1 = n.cross(&a).normalize();
    (t1, n.cross(&t1))
}

/// The direction bin of needle direction `d` at a vertex with inward normal `n_in` and
/// tangents `(t1, t2)`; `None` when the needle does not point into the body.
pub fn direction_bin(d: &Vector3, n_in: &Vector3, t: &(Vector3, Vector3)) -> Option<usize> {
    let c = d.dot(n_in);
    if c <= 0.0 {
        return None;
    }
    let theta = c.min(1.0).acos();
    let ring = ((theta / (std::f64::consts::FRAC_PI_2 / 6.0)) as usize).min(5);
    let phi = d.dot(&t.1).atan2(d.dot(&t.0)); // -pi..pi
    let u = (phi / std::f64::consts::TAU + 0.5).clamp(0.0, 0.999_999);
    Some(RING_START[ring] + (u * RINGS[ring] as f64) as usize)
}

/// The centre direction (inward) of bin `k` and its four corner directions.
pub fn bin_directions(k: usize, n_in: &Vector3, t: &(Vector3, Vector3)) -> [Vector3; 4] {
    let ring = RING_START.iter().rposition(|&s| s <= k).unwrap_or(0);
    let j = k - RING_START[ring];
    let dth = std::f64::consts::FRAC_PI_2 / 6.0;
    let (th0, th1) = (ring as f64 * dth, (ring as f64 + 1.0) * dth);
    let dph = std::f64::consts::TAU / RINGS[ring] as f64;
    let (ph0, ph1) = (
        -std::f64::consts::PI + j as f64 * dph,
        -std::f64::consts::PI + (j as f64 + 1.0) * dph,
    );
    let dir = |th: f64, ph: f64| n_in * th.cos() + (t.0 * ph.cos() + t.1 * ph.sin()) * th.sin();
    [dir(th0, ph0), dir(th0, ph1), dir(th1, ph1), dir(th1, ph0)]
}

/// Uniform grid of skin vertices for the 5 mm neighbourhood search.
struct VertexGrid {
    lo: Vector3,
    cell: f64,
    n: [usize; 3],
    start: Vec<u32>,
    items: Vec<u32>,
}

impl VertexGrid {
    fn new(v: &[Vector3], cell: f64) -> Self {
        let (lo, hi) = crate::math::bbox_of(v.iter());
        // Two cells of border below and above the vertices: every point within one cell of
        // a vertex then has a full 3x3x3 neighbourhood inside the grid.
        let lo = lo - Vector3::repeat(2.0 * cell);
        let n = ((hi - lo) / cell).map(|x| x.ceil() as usize + 3);
        let n = [n.x, n.y, n.z];
        let key = |p: &Vector3| {
            let g = (p - lo) / cell;
            (g.z as usize * n[1] + g.y as usize) * n[0] + g.x as usize
        };
        let mut count = vec![0u32; n[0] * n[1] * n[2] + 1];
        for p in v {
            count[key(p) + 1] += 1;
        }
        for i in 1..count.len() {
            count[i] += count[i - 1];
        }
        let mut fill = count.clone();
        let mut items = vec![0u32; v.len()];
        for (i, p) in v.iter().enumerate() {
            let k = key(p);
            items[fill[k] as usize] = i as u32;
            fill[k] += 1;
        }
        Self {
            lo,
            cell,
            n,
            start: count,
            items,
        }
    }

    /// Calls `f` for each vertex index in the 3x3x3 cells around `p`.
    #[inline]
    fn near(&self, p: &Vector3, mut f: impl FnMut(u32)) {
        let g = (p - self.lo) / self.cell;
        if g.x < 1.0 || g.y < 1.0 || g.z < 1.0 {
            return;
        }
        let (i, j, k) = (g.x as usize, g.y as usize, g.z as usize);
        if i + 1 >= self.n[0] || j + 1 >= self.n[1] || k + 1 >= self.n[2] {
            return;
        }
        for kk in k - 1..=k + 1 {
            for jj in j - 1..=j + 1 {
                let row = (kk * self.n[1] + jj) * self.n[0];
                let (s, e) = (
                    self.start[row + i - 1] as usize,
                    self.start[row + i + 2] as usize,
                );
                for &v in &self.items[s..e] {
                    f(v);
                }
            }
        }
    }
}

/// Whether a skin vertex lies over a lung: a lung (MIRD equations) is met within 12 cm
/// along the inward normal.
fn over_lung(v: &Vector3, n_in: &Vector3) -> bool {
    (1..=24).any(|k| {
        let p = v + n_in * (0.005 * k as f64);
        inside_lung(&p, true) || inside_lung(&p, false)
    })
}

struct Acc {
    counts: Vec<u32>,
    dirs: Vec<u128>,
    colliding: [u64; 4],
    near: u64,
}

/// The precomputed per-vertex data.
struct Bins<'a> {
    verts: &'a [Vector3],
    n_in: Vec<Vector3>,
    tang: Vec<(Vector3, Vector3)>,
    grid: VertexGrid,
    r2: f64,
}

impl Bins<'_> {
    /// Evaluates sample `i` into `acc`.
    #[inline]
    fn eval(&self, scene: &Scene, cfg: &WorkspaceConfig, i: u64, acc: &mut Acc) {
        let margin = cfg.margin;
        let q = config_sample(scene, cfg, i);
        let (caps, tip) = scene.place(&q);
        if let Err(c) = scene.check_placed_fast(&caps, margin) {
            let k = match c.other {
                Other::Part(_) => 0,
                Other::Obstacle(Obstacle::Bore) => 1,
                Other::Obstacle(Obstacle::Table) => 2,
                Other::Obstacle(Obstacle::Structure(_)) => 3,
            };
            acc.colliding[k] += 1;
            return;
        }
        let p = tip.translation.vector;
        let d = tip.rotation.matrix().column(2).into_owned();
        let mut hit = false;
        self.grid.near(&p, |v| {
            let v = v as usize;
            if (self.verts[v] - p).norm_squared() <= self.r2
                && let Some(b) = direction_bin(&d, &self.n_in[v], &self.tang[v])
            {
                acc.counts[v] += 1;
                acc.dirs[v] |= 1u128 << b;
                hit = true;
            }
        });
        if hit {
            acc.near += 1;
        }
    }
}

/// Runs the analysis. `progress(done, total)` is called after every block (from worker
/// threads). Deterministic: the same inputs give the same result for any thread count.
pub fn run(
    scene: &Scene,
    cfg: &WorkspaceConfig,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<WorkspaceResult, WorkspaceError> {
    let skin_i = scene.skin_index().ok_or(WorkspaceError::NoSkin)?;
    if !(cfg.bin_radius > 0.0 && cfg.bin_radius.is_finite()) {
        return Err(WorkspaceError::Config("bin_radius must be positive".into()));
    }
    let skin = scene.structures()[skin_i].mesh.clone();
    let normals = skin.vertex_normals();
    let n_in: Vec<Vector3> = normals.iter().map(|n| -n).collect();
    let tang: Vec<_> = n_in.iter().map(tangents).collect();
    let bins = Bins {
        verts: &skin.vertices,
        grid: VertexGrid::new(&skin.vertices, cfg.bin_radius),
        r2: cfg.bin_radius * cfg.bin_radius,
        n_in,
        tang,
    };
    let over: Vec<bool> = skin
        .vertices
        .iter()
        .zip(&bins.n_in)
        .map(|(v, n)| over_lung(v, n))
        .collect();
    let threads = if cfg.threads == 0 {
        rayon::current_num_threads().max(1)
    } else {
        cfg.threads
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| WorkspaceError::Config(e.to_string()))?;
    let total = sample_count(cfg);
    let block = cfg.block.max(1);
    let next = AtomicU64::new(0);
    let done = AtomicU64::new(0);
    let nv = skin.vertices.len();
    let t0 = std::time::Instant::now();
    let accs: Vec<Acc> = pool.install(|| {
        use rayon::prelude::*;
        (0..threads)
            .into_par_iter()
            .map(|_| {
                let mut acc = Acc {
                    counts: vec![0; nv],
                    dirs: vec![0; nv],
                    colliding: [0; 4],
                    near: 0,
                };
                loop {
                    let s = next.fetch_add(block, Ordering::Relaxed);
                    if s >= total {
                        break;
                    }
                    let e = (s + block).min(total);
                    for i in s..e {
                        bins.eval(scene, cfg, i, &mut acc);
                    }
                    let d = done.fetch_add(e - s, Ordering::Relaxed) + (e - s);
                    progress(d, total);
                }
                acc
            })
            .collect()
    });
    let seconds = t0.elapsed().as_secs_f64();
    let mut counts = vec![0u32; nv];
    let mut dirs = vec![0u128; nv];
    let mut coll = [0u64; 4];
    let mut near = 0;
    for a in &accs {
        for v in 0..nv {
            counts[v] += a.counts[v];
            dirs[v] |= a.dirs[v];
        }
        for (c, a) in coll.iter_mut().zip(a.colliding) {
            *c += a;
        }
        near += a.near;
    }
    let colliding: u64 = coll.iter().sum();
    let reach = |v: usize| dirs[v] != 0;
    let over_n = over.iter().filter(|&&o| o).count();
    let over_reach: Vec<usize> = (0..nv).filter(|&v| over[v] && reach(v)).collect();
    let summary = WorkspaceSummary {
        samples: total,
        colliding,
        colliding_self: coll[0],
        colliding_bore: coll[1],
        colliding_table: coll[2],
        colliding_patient: coll[3],
        colliding_share: colliding as f64 / total.max(1) as f64,
        free_near_skin: near,
        vertices: nv,
        vertices_reachable: (0..nv).filter(|&v| reach(v)).count(),
        vertices_over_lungs: over_n,
        vertices_over_lungs_reachable: over_reach.len(),
        over_lungs_reachable_share: over_reach.len() as f64 / over_n.max(1) as f64,
        over_lungs_mean_directions: if over_reach.is_empty() {
            0.0
        } else {
            over_reach
                .iter()
                .map(|&v| dirs[v].count_ones() as f64)
                .sum::<f64>()
                / over_reach.len() as f64
        },
        max_directions: dirs.iter().map(|d| d.count_ones()).max().unwrap_or(0),
        direction_bins: N_DIR_BINS,
        seconds,
        samples_per_second: total as f64 / seconds.max(1e-9),
        threads,
    };
    Ok(WorkspaceResult {
        skin,
        normals,
        counts,
        directions: dirs,
        over_lung: over,
        summary,
    })
}

/// Brute-force reference for some vertices: loops over all samples, checks each with
/// [`Scene::check`] (not the fast variant) and counts the approaches at each vertex by a
/// direct distance test (no vertex grid): (count, direction bits) per vertex.
pub fn brute_force_vertices(
    scene: &Scene,
    cfg: &WorkspaceConfig,
    result: &WorkspaceResult,
    vertices: &[usize],
) -> Vec<(u32, u128)> {
    let frames: Vec<(Vector3, (Vector3, Vector3))> = vertices
        .iter()
        .map(|&v| {
            let n_in = -result.normals[v];
            (n_in, tangents(&n_in))
        })
        .collect();
    let mut out = vec![(0u32, 0u128); vertices.len()];
    for i in 0..sample_count(cfg) {
        let q = config_sample(scene, cfg, i);
        if scene.check(&q, cfg.margin).is_err() {
            continue;
        }
        let (_, tip) = scene.place(&q);
        let p = tip.translation.vector;
        let d = tip.rotation.matrix().column(2).into_owned();
        for (k, &v) in vertices.iter().enumerate() {
            if (p - result.skin.vertices[v]).norm() <= cfg.bin_radius
                && let Some(b) = direction_bin(&d, &frames[k].0, &frames[k].1)
            {
                out[k].0 += 1;
                out[k].1 |= 1u128 << b;
            }
        }
    }
    out
}
