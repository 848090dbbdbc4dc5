//! The collision-free workspace analysis (the paper's experiment 1) as arrays.

use crate::invalid;
use crate::scene::{Scene, collision_err, mesh_arrays};
use collision::workspace as ws;
use collision::workspace::{N_DIR_BINS, WorkspaceConfig};
use numpy::ndarray::Array2;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Mutex;

/// Per-vertex results of `ctbot.workspace` over the skin mesh, with the summary.
///
/// Arrays are fresh copies on every access (vertices (V, 3), faces (F, 3), counts (V,),
/// dexterity (V,), ...), ready for matplotlib's `plot_trisurf` / `tripcolor`.
#[pyclass(module = "ctbot", frozen)]
pub struct WorkspaceResult {
    inner: ws::WorkspaceResult,
    cfg: WorkspaceConfig,
}

#[pymethods]
impl WorkspaceResult {
    /// Skin vertices (V, 3) in m (scene frame).
    #[getter]
    fn vertices<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        mesh_arrays(py, &self.inner.skin).0
    }

    /// Skin triangles (F, 3) int64, vertex indices, outward.
    #[getter]
    fn faces<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        mesh_arrays(py, &self.inner.skin).1
    }

    /// Outward unit normals of the skin vertices (V, 3).
    #[getter]
    fn normals<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let n = &self.inner.normals;
        PyArray2::from_owned_array(py, Array2::from_shape_fn((n.len(), 3), |(i, k)| n[i][k]))
    }

    /// Collision-free tip poses within the bin radius of each vertex with the needle
    /// pointing into the body (V,) int64.
    #[getter]
    fn counts<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        PyArray1::from_vec(py, self.inner.counts.iter().map(|&c| c as i64).collect())
    }

    /// Distinct approach directions per vertex (V,) int64: populated bins of the 71
    /// direction bins over the inward hemisphere.
    #[getter]
    fn dexterity<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        PyArray1::from_vec(
            py,
            self.inner
                .directions
                .iter()
                .map(|d| d.count_ones() as i64)
                .collect(),
        )
    }

    /// Which direction bins are populated (V, 71) bool.
    #[getter]
    fn direction_bins<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<bool>> {
        let d = &self.inner.directions;
        PyArray2::from_owned_array(
            py,
            Array2::from_shape_fn((d.len(), N_DIR_BINS), |(v, k)| d[v] & (1u128 << k) != 0),
        )
    }

    /// Whether each vertex lies over a lung (V,) bool.
    #[getter]
    fn over_lung<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.inner.over_lung)
    }

    /// Configurations sampled.
    #[getter]
    fn samples(&self) -> u64 {
        self.inner.summary.samples
    }

    /// Colliding configurations (any pair).
    #[getter]
    fn colliding(&self) -> u64 {
        self.inner.summary.colliding
    }

    /// Share of colliding configurations (0..1).
    #[getter]
    fn colliding_share(&self) -> f64 {
        self.inner.summary.colliding_share
    }

    /// Samples per second of the run.
    #[getter]
    fn samples_per_second(&self) -> f64 {
        self.inner.summary.samples_per_second
    }

    /// Wall time of the run (s).
    #[getter]
    fn seconds(&self) -> f64 {
        self.inner.summary.seconds
    }

    /// Share of the skin vertices over the lungs that are reached (0..1).
    #[getter]
    fn over_lungs_reachable_share(&self) -> f64 {
        self.inner.summary.over_lungs_reachable_share
    }

    /// Mean number of approach directions over the reached vertices over the lungs.
    #[getter]
    fn over_lungs_mean_directions(&self) -> f64 {
        self.inner.summary.over_lungs_mean_directions
    }

    /// Largest number of approach directions of any vertex.
    #[getter]
    fn max_directions(&self) -> u32 {
        self.inner.summary.max_directions
    }

    /// Every summary number as a dict (what `summary.json` holds): samples, colliding,
    /// colliding_self/_bore/_table/_patient, colliding_share, free_near_skin, vertices,
    /// vertices_reachable, vertices_over_lungs, vertices_over_lungs_reachable,
    /// over_lungs_reachable_share, over_lungs_mean_directions, max_directions,
    /// direction_bins, seconds, samples_per_second, threads.
    #[getter]
    fn summary<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let v = serde_json::to_value(&self.inner.summary).map_err(collision_err)?;
        crate::log::to_py(py, &v)
    }

    /// Writes heatmap.ply, heatmap_front.png, heatmap_side.png, cones.ply, summary.json
    /// and vertices.csv into `dir` (created if missing); returns the paths (GIL
    /// released). Raises CollisionError when a file cannot be written.
    fn write_outputs(&self, py: Python<'_>, dir: PathBuf) -> PyResult<Vec<PathBuf>> {
        py.detach(|| collision::report::write_outputs(&self.inner, &self.cfg, &dir))
            .map_err(collision_err)
    }

    fn __repr__(&self) -> String {
        let s = &self.inner.summary;
        format!(
            "WorkspaceResult(samples={}, colliding_share={:.3}, vertices={}, vertices_reachable={}, over_lungs_reachable_share={:.3})",
            s.samples,
            s.colliding_share,
            s.vertices,
            s.vertices_reachable,
            s.over_lungs_reachable_share
        )
    }
}

/// Runs the collision-free workspace analysis over the scene's skin: `n`
/// deterministic Halton samples of q1..q6 (q7 = 0) are checked with `margin` (m); each
/// free tip pose within `bin_radius` (m) of a skin vertex with the needle pointing into
/// the body counts for that vertex and marks one of 71 direction bins. `threads` = 0
/// uses all cores; `block` is the work/progress granularity; `cone_vertices` and
/// `cone_length` shape the cones written by `write_outputs`. `progress`: False, True
/// (a progress line on stderr) or a callable `f(done, total)` (called with the GIL from
/// the workers; its exceptions are re-raised after the run). The GIL is released
/// during the run; the result is the same for any thread count.
#[pyfunction]
#[pyo3(signature = (scene, n = 1_770_000, margin = 0.0, bin_radius = 0.005, threads = 0, block = 8192, cone_vertices = None, cone_length = 0.04, progress = None))]
#[allow(clippy::too_many_arguments)]
pub fn workspace(
    py: Python<'_>,
    scene: &Bound<'_, Scene>,
    n: u64,
    margin: f64,
    bin_radius: f64,
    threads: usize,
    block: u64,
    cone_vertices: Option<Vec<usize>>,
    cone_length: f64,
    progress: Option<Bound<'_, PyAny>>,
) -> PyResult<WorkspaceResult> {
    if !(margin.is_finite() && margin >= 0.0) {
        return Err(invalid(format!("margin must be >= 0, got {margin}")));
    }
    if !(bin_radius.is_finite() && bin_radius > 0.0) {
        return Err(invalid(format!(
            "bin_radius must be positive, got {bin_radius}"
        )));
    }
    if !(cone_length.is_finite() && cone_length > 0.0) {
        return Err(invalid(format!(
            "cone_length must be positive, got {cone_length}"
        )));
    }
    if n == 0 {
        return Err(invalid("n must be at least 1"));
    }
    let cfg = WorkspaceConfig {
        samples: n,
        margin,
        bin_radius,
        threads,
        block: block.max(1),
        cone_vertices: cone_vertices.unwrap_or_default(),
        cone_length,
        grid: false,
    };
    enum Progress {
        Off,
        Stderr,
        Call(Py<PyAny>),
    }
    let mode = match progress {
        None => Progress::Off,
        Some(p) if p.is_callable() => Progress::Call(p.unbind()),
        Some(p) => {
            if p.extract::<bool>()
                .map_err(|_| invalid("progress must be a bool or a callable f(done, total)"))?
            {
                Progress::Stderr
            } else {
                Progress::Off
            }
        }
    };
    let failure: Mutex<Option<PyErr>> = Mutex::new(None);
    let s = scene.get();
    let report = |done: u64, total: u64| match &mode {
        Progress::Off => {}
        Progress::Stderr => {
            let mut e = std::io::stderr().lock();
            let _ = write!(
                e,
                "\rworkspace: {done}/{total} ({:.0} %)",
                100.0 * done as f64 / total.max(1) as f64
            );
            if done >= total {
                let _ = writeln!(e);
            }
        }
        Progress::Call(f) => Python::attach(|py| {
            if let Err(e) = f.call1(py, (done, total))
                && let Ok(mut slot) = failure.lock()
                && slot.is_none()
            {
                *slot = Some(e);
            }
        }),
    };
    let result = py
        .detach(|| ws::run(&s.inner, &cfg, &report))
        .map_err(collision_err)?;
    if let Some(e) = failure.into_inner().ok().flatten() {
        return Err(e);
    }
    Ok(WorkspaceResult { inner: result, cfg })
}
