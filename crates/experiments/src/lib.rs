//! The paper's experiments on the dynamic twin (the `twin` crate keeps the physics), each
//! writing a report directory: `report.md` (our numbers beside the paper's),
//! `result.json` and PNG plots; [`cli`] is `ctbot experiments <name>`.
//!
//! - `repeatability`: 64 poses x 5 visits ([`repeatability`]);
//! - `accuracy`: 16 targets, the operator closing the loop on the tracker ([`accuracy`]);
//! - `loads`: needle force to joint and actuator torques, margins and stiffness over the
//!   workspace ([`loads`]);
//! - `workspace`: the sampled workspace over the skin, Halton and grid, by side
//!   ([`workspace`], [`lung`]);
//! - `cones`: the exact approach map beside the sampled analysis ([`cones`], [`lung`]);
//! - `fit`: the twin fitted to the paper's figures, with the residuals ([`fit`]).
//!
//! `repeatability` and `accuracy` also give their error budget ([`budget`]): the
//! experiment again with each source off.

pub mod accuracy;
pub mod bench;
pub mod budget;
pub mod cli;
pub mod cones;
pub mod fit;
pub mod loads;
pub mod lung;
pub mod plot;
pub mod repeatability;
mod report;
pub mod workspace;

use plot::heat_map;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use twin::TwinParams;

/// The experiments by name.
pub const NAMES: [&str; 6] = [
    "repeatability",
    "accuracy",
    "loads",
    "workspace",
    "cones",
    "fit",
];

/// Sizes and seeds of a run (`None`: the paper's protocol).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Options {
    /// Poses (repeatability), grid side (accuracy) or sampled configurations (loads,
    /// workspace, cones).
    pub size: Option<usize>,
    /// Repetitions (repeatability).
    pub reps: Option<usize>,
    /// Seed.
    pub seed: Option<u64>,
    /// Transmission compliance scale (1: the twin's numbers).
    pub compliance: Option<f64>,
    /// Skin vertices over the lungs of the exact map (cones; default all).
    pub vertices: Option<usize>,
    /// Direction bins of the exact map (cones; default all 71).
    pub bins: Option<usize>,
    /// The error budget (repeatability, accuracy; default on).
    pub budget: Option<bool>,
}

impl Options {
    /// The options experiment `name` uses (the others must be `None`).
    fn used_by(name: &str) -> &'static [&'static str] {
        match name {
            "repeatability" => &["size", "reps", "seed", "compliance", "budget"],
            "accuracy" => &["size", "seed", "compliance", "budget"],
            "fit" => &["size", "reps", "seed"],
            "loads" => &["size", "compliance"],
            "workspace" => &["size"],
            "cones" => &["size", "vertices", "bins"],
            _ => &[],
        }
    }

    /// Checks the options for experiment `name`: each must apply to it and lie in its
    /// range (sizes and counts at least 1, at most [`N_DIR_BINS`] bins, a finite
    /// compliance scale of at least 0). The experiments check their own limits too
    /// (e.g. at most 64 repeatability poses).
    ///
    /// [`N_DIR_BINS`]: collision::workspace::N_DIR_BINS
    pub fn check(&self, name: &str) -> Result<(), ExperimentError> {
        if !NAMES.contains(&name) {
            return Err(ExperimentError::Unknown(name.into()));
        }
        let bad = |msg: String| Err(ExperimentError::Options(format!("{name}: {msg}")));
        let given = [
            ("size", self.size.is_some()),
            ("reps", self.reps.is_some()),
            ("seed", self.seed.is_some()),
            ("compliance", self.compliance.is_some()),
            ("vertices", self.vertices.is_some()),
            ("bins", self.bins.is_some()),
            ("budget", self.budget.is_some()),
        ];
        let used = Self::used_by(name);
        if let Some((o, _)) = given.iter().find(|(o, g)| *g && !used.contains(o)) {
            return bad(format!("option {o} does not apply (options: {used:?})"));
        }
        for (o, v) in [
            ("size", self.size),
            ("reps", self.reps),
            ("vertices", self.vertices),
            ("bins", self.bins),
        ] {
            if v == Some(0) {
                return bad(format!("{o} must be at least 1"));
            }
        }
        let n_bins = collision::workspace::N_DIR_BINS;
        if let Some(b) = self.bins.filter(|&b| b > n_bins) {
            return bad(format!("bins must be at most {n_bins}, got {b}"));
        }
        if let Some(c) = self.compliance.filter(|c| !(c.is_finite() && *c >= 0.0)) {
            return bad(format!("compliance must be a finite scale >= 0, got {c}"));
        }
        Ok(())
    }
}

/// Why an experiment failed.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// Unknown name.
    #[error("unknown experiment {0:?}; expected one of {NAMES:?}")]
    Unknown(String),
    /// An option does not apply to the experiment or is out of range.
    #[error("{0}")]
    Options(String),
    /// The twin refused the set-up.
    #[error(transparent)]
    Twin(#[from] twin::TwinError),
    /// Writing the report failed.
    #[error("writing {path}: {msg}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What failed.
        msg: String,
    },
}

impl ExperimentError {
    /// Whether the caller's input was refused (the name or an option), as opposed to a
    /// failure while running or writing the report.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            ExperimentError::Unknown(_)
                | ExperimentError::Options(_)
                | ExperimentError::Twin(twin::TwinError::Param(_))
        )
    }
}

fn write(path: &Path, text: &str) -> Result<(), ExperimentError> {
    std::fs::write(path, text).map_err(|e| ExperimentError::Write {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })
}

fn png(path: PathBuf, r: Result<(), String>) -> Result<(), ExperimentError> {
    r.map_err(|msg| ExperimentError::Write { path, msg })
}

/// Runs experiment `name`, writes its report into `out/<name>/` and returns the result
/// as JSON (the content of `result.json`).
pub fn run(name: &str, out: &Path, opts: &Options) -> Result<serde_json::Value, ExperimentError> {
    opts.check(name)?;
    let dir = out.join(name);
    std::fs::create_dir_all(&dir).map_err(|e| ExperimentError::Write {
        path: dir.clone(),
        msg: e.to_string(),
    })?;
    let params = TwinParams::default();
    let (json, md) = match name {
        "repeatability" => report::run_repeatability(&params, &dir, opts)?,
        "accuracy" => report::run_accuracy(&params, &dir, opts)?,
        "loads" => run_loads(&params, &dir, opts)?,
        "workspace" => lung::run_workspace(&dir, opts)?,
        "cones" => lung::run_cones(&dir, opts)?,
        "fit" => report::run_fit(&params, &dir, opts)?,
        other => return Err(ExperimentError::Unknown(other.into())),
    };
    let text = serde_json::to_string_pretty(&json).unwrap_or_default();
    write(&dir.join("result.json"), &text)?;
    write(&dir.join("report.md"), &md)?;
    Ok(json)
}

fn run_loads(
    params: &TwinParams,
    dir: &Path,
    opts: &Options,
) -> Result<(serde_json::Value, String), ExperimentError> {
    let p = match opts.compliance {
        Some(c) if c > 0.0 => params.clone().with_compliance_scale(c),
        _ => params.clone(),
    };
    let r = loads::run(&p, 8.0, opts.size.unwrap_or(20_000), 41)?;
    let model = kinematics::RobotModel::new(p.model)
        .map_err(|e| twin::TwinError::Model(format!("{e:?}")))?;
    let (lo, hi) = (model.lower_limits(), model.upper_limits());
    let cells: Vec<Option<f64>> = r.heat.iter().map(|m| Some(m.min(10.0))).collect();
    png(
        dir.join("margin_q4_q5.png"),
        heat_map(
            &dir.join("margin_q4_q5.png"),
            "smallest margin at 8 N",
            ("q4 (rad)", (lo[3], hi[3])),
            ("q5 (rad)", (lo[4], hi[4])),
            r.heat_side,
            r.heat_side,
            &cells,
            (0.0, 10.0),
        ),
    )?;
    let mut md = String::new();
    let _ = writeln!(md, "# Loads and stiffness over the workspace\n");
    let _ = writeln!(
        md,
        "An {} N force along the needle (resisting insertion) at the tip of {} configurations sampled within the joint limits: joint efforts `J^T F`, actuator torques `M^T tau`.\n",
        r.force, r.samples
    );
    let _ = writeln!(
        md,
        "| load | max over the workspace | capacity | margin | paper's bound |\n|---|---|---|---|---|"
    );
    for row in &r.rows {
        let paper = row
            .paper
            .map(|v| format!("{v:.2}"))
            .unwrap_or_else(|| "-".into());
        let margin = if row.margin > 1e6 {
            "no load".to_string()
        } else {
            format!("{:.2}", row.margin)
        };
        let _ = writeln!(
            md,
            "| {} | {:.3} | {:.2} | {margin} | {} |",
            row.what, row.max_load, row.capacity, paper
        );
    }
    let _ = writeln!(
        md,
        "\nSmallest margin: {:.2}. Softest tip stiffness of the twin's transmission: {:.2} N/mm (paper: >= {:.2} N/mm).\n",
        r.min_margin, r.min_stiffness, r.paper_stiffness
    );
    let _ = writeln!(
        md,
        "Heat map `margin_q4_q5.png` (x: q4, y: q5, rad): the smallest margin, the other joints at mid-range and q7 = 20 mm (clipped at 10)."
    );
    Ok((serde_json::to_value(&r).unwrap_or_default(), md))
}
