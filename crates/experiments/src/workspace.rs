//! The workspace over the skin (the paper's experiment 1) through the collision crate's
//! analysis ([`collision::workspace::run`]), with the coverage of the skin over the lungs
//! split into anterior, lateral and posterior skin.
//!
//! **Side rule.** A skin vertex's outward normal `n` (scene frame: +x the patient's left,
//! +y posterior, +z toward the head) is projected onto the transverse plane, `(n_x,
//! n_y)`. Its angle from the anterior direction `-y` decides: within 45 deg anterior,
//! within 45 deg of `+y` posterior, otherwise lateral. A normal with a transverse part
//! shorter than 0.1 (a cap facing the head or the feet) counts as lateral.

use collision::math::Vector3;
use collision::scene::{Scene, SceneConfig};
use collision::workspace::{self, WorkspaceConfig, WorkspaceResult};
use serde::Serialize;

/// Which side of the trunk a skin vertex faces.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum Side {
    /// Toward the ceiling in the supine position (`-y`).
    Anterior,
    /// Left or right (or a cap).
    Lateral,
    /// Toward the table (`+y`).
    Posterior,
}

impl Side {
    /// The three sides in table order.
    pub const ALL: [Side; 3] = [Side::Anterior, Side::Lateral, Side::Posterior];

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Side::Anterior => "anterior",
            Side::Lateral => "lateral",
            Side::Posterior => "posterior",
        }
    }
}

/// The side of a skin vertex with outward normal `n` (scene frame); see the module
/// documentation for the rule.
pub fn classify(n: &Vector3) -> Side {
    let t = (n.x * n.x + n.y * n.y).sqrt();
    if t < 0.1 {
        return Side::Lateral;
    }
    let c = -n.y / t; // cosine of the angle from anterior
    let lim = std::f64::consts::FRAC_1_SQRT_2;
    if c >= lim {
        Side::Anterior
    } else if c <= -lim {
        Side::Posterior
    } else {
        Side::Lateral
    }
}

/// Coverage of the skin over the lungs on one side.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CoverageRow {
    /// The side (`"all"` for the total row).
    pub side: String,
    /// Skin vertices over the lungs on this side.
    pub vertices: usize,
    /// Of these, reached from at least one direction bin.
    pub reached: usize,
    /// `reached / vertices` (0 when there are none).
    pub share: f64,
    /// Mean reached direction bins over the reached vertices (0 when none).
    pub mean_directions: f64,
    /// Mean reached direction bins over all the vertices of the side.
    pub mean_directions_all: f64,
}

/// The coverage table (anterior, lateral, posterior, all) of direction sets `dirs` (bit
/// `k` = bin `k`, one per skin vertex of `result`) over the vertices of `subset` (the
/// vertices over the lungs when `None`).
pub fn coverage(
    result: &WorkspaceResult,
    dirs: &[u128],
    subset: Option<&[usize]>,
) -> Vec<CoverageRow> {
    let over: Vec<usize> = match subset {
        Some(s) => s.to_vec(),
        None => (0..result.over_lung.len())
            .filter(|&v| result.over_lung[v])
            .collect(),
    };
    let row = |name: &str, vs: &[usize]| {
        let reached: Vec<usize> = vs.iter().copied().filter(|&v| dirs[v] != 0).collect();
        let total: u32 = vs.iter().map(|&v| dirs[v].count_ones()).sum();
        CoverageRow {
            side: name.into(),
            vertices: vs.len(),
            reached: reached.len(),
            share: reached.len() as f64 / vs.len().max(1) as f64,
            mean_directions: if reached.is_empty() {
                0.0
            } else {
                total as f64 / reached.len() as f64
            },
            mean_directions_all: total as f64 / vs.len().max(1) as f64,
        }
    };
    let mut rows: Vec<CoverageRow> = Side::ALL
        .iter()
        .map(|&s| {
            let vs: Vec<usize> = over
                .iter()
                .copied()
                .filter(|&v| classify(&result.normals[v]) == s)
                .collect();
            row(s.name(), &vs)
        })
        .collect();
    rows.push(row("all", &over));
    rows
}

/// The coverage table as markdown.
pub fn coverage_markdown(rows: &[CoverageRow]) -> String {
    let mut md = String::from(
        "| skin over the lungs | vertices | reached | share | mean bins (reached) | mean bins (all) |\n|---|---|---|---|---|---|\n",
    );
    for r in rows {
        md.push_str(&format!(
            "| {} | {} | {} | {:.1} % | {:.2} | {:.2} |\n",
            r.side,
            r.vertices,
            r.reached,
            100.0 * r.share,
            r.mean_directions,
            r.mean_directions_all
        ));
    }
    md
}

/// The default MIRD scene of `ctbot workspace`.
pub fn default_scene() -> Result<Scene, String> {
    Scene::new(&SceneConfig::default()).map_err(|e| e.to_string())
}

/// One protocol's run: the result and its coverage table.
#[derive(Clone, Debug, Serialize)]
pub struct ProtocolRun {
    /// `"halton"` (the paper's sampled protocol) or `"grid"`.
    pub protocol: String,
    /// The collision crate's summary.
    pub summary: workspace::WorkspaceSummary,
    /// Coverage by side.
    pub coverage: Vec<CoverageRow>,
}

/// Runs the sampled analysis with `samples` configurations on `scene` (Halton, or the
/// regular grid of `floor(samples^(1/6))^6` with `grid`).
pub fn run_protocol(
    scene: &Scene,
    samples: u64,
    grid: bool,
) -> Result<(WorkspaceResult, ProtocolRun), workspace::WorkspaceError> {
    let cfg = WorkspaceConfig {
        samples,
        grid,
        ..WorkspaceConfig::default()
    };
    let r = workspace::run(scene, &cfg, &|_, _| {})?;
    let cov = coverage(&r, &r.directions, None);
    let run = ProtocolRun {
        protocol: if grid { "grid" } else { "halton" }.into(),
        summary: r.summary.clone(),
        coverage: cov,
    };
    Ok((r, run))
}
