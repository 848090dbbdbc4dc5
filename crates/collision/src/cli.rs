//! The flags and the run of `ctbot workspace`, the workspace analysis (the binary edge:
//! errors are anyhow here). The host's command line flattens [`Args`] in.
//!
//! ```text
//! ctbot workspace --out out/ws                 # default N = 1.77e6, MIRD phantom
//! ctbot workspace -n 100000 --mesh body.stl --units millimetres --bore-radius 0.35
//! ctbot workspace --print-config > scene.toml  # then --scene scene.toml
//! ```

use crate::{
    MeshLoadOptions, MeshUnits, PatientConfig, Scene, SceneConfig, WorkspaceConfig, workspace,
};
use anyhow::Context;
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};

/// Flags of the workspace analysis (`ctbot workspace`).
#[derive(Parser, Debug)]
#[command(
    name = "ctbot workspace",
    about = "Collision-free workspace analysis (the paper's experiment 1)"
)]
pub struct Args {
    /// Number of configurations of q1..q6.
    #[arg(short = 'n', long, default_value_t = 1_770_000)]
    samples: u64,
    /// Phantom organ resolution (m) (MIRD only).
    #[arg(long)]
    resolution: Option<f64>,
    /// Skin mesh resolution (m) (MIRD only).
    #[arg(long)]
    skin_resolution: Option<f64>,
    /// A body mesh (PLY/STL/OBJ) instead of the MIRD phantom.
    #[arg(long)]
    mesh: Option<String>,
    /// Units of the mesh file: metres, centimetres, millimetres or auto.
    #[arg(long, default_value = "auto")]
    units: String,
    /// Bore radius (m).
    #[arg(long)]
    bore_radius: Option<f64>,
    /// Safety margin (m).
    #[arg(long)]
    margin: Option<f64>,
    /// Skin vertex whose approach cone is written (repeatable; default: the three most
    /// dexterous vertices over the lungs).
    #[arg(long = "cone-vertex")]
    cone_vertices: Vec<usize>,
    /// Output directory.
    #[arg(short, long, default_value = "workspace-out")]
    out: std::path::PathBuf,
    /// Worker threads (0 = all cores).
    #[arg(short = 'j', long, default_value_t = 0)]
    threads: usize,
    /// Scene + workspace file (TOML with `[scene]` and `[workspace]` tables; the
    /// command's own file, not ctbot's `--config`).
    #[arg(long)]
    scene: Option<std::path::PathBuf>,
    /// Print the default configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

/// The TOML file of `--config`: a `[scene]` and a `[workspace]` table, both optional,
/// every field defaulted. Unknown keys are refused.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FileConfig {
    /// The scene.
    pub scene: SceneConfig,
    /// The analysis.
    pub workspace: WorkspaceConfig,
}

/// Why a `--config` file was refused: the key path where it went wrong and what.
#[derive(Debug, PartialEq, thiserror::Error)]
#[error("{path}: {message}{}", line.map(|l| format!(" (line {l})")).unwrap_or_default())]
pub struct FileConfigError {
    /// Dotted key path of what was refused (`scene.bore.radiu` for an unknown key).
    pub path: String,
    /// What is wrong (e.g. "unknown field `radiu`, expected one of ...").
    pub message: String,
    /// 1-based line in the file, when known.
    pub line: Option<usize>,
}

impl FileConfig {
    /// Parses the TOML text.
    pub fn parse(text: &str) -> Result<Self, FileConfigError> {
        let located = |e: toml::de::Error, path: String| FileConfigError {
            path,
            message: e.message().trim().to_string(),
            line: e
                .span()
                .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1),
        };
        let de = toml::Deserializer::parse(text).map_err(|e| located(e, ".".into()))?;
        serde_path_to_error::deserialize(de).map_err(|e| {
            let mut path = e.path().to_string();
            let e = e.into_inner();
            // Inside a tagged table (`[scene.patient]`) the path stops at the table.
            if let Some(key) = e
                .message()
                .strip_prefix("unknown field `")
                .and_then(|m| m.split('`').next())
                && path.rsplit('.').next() != Some(key)
            {
                path = if path == "." {
                    key.to_string()
                } else {
                    format!("{path}.{key}")
                };
            }
            located(e, path)
        })
    }

    /// The TOML text, with every matrix written a row per line.
    pub fn to_toml(&self) -> Result<String, toml::ser::Error> {
        Ok(matrix_rows(&toml::to_string(self)?))
    }
}

/// Rewrites every `key = [[..], [..]]` line (an array of arrays) as one row per line.
fn matrix_rows(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        let rows = line.split_once(" = [[").and_then(|(key, _)| {
            let doc: toml::Table = toml::from_str(line).ok()?;
            let rows = doc.get(key.trim())?.as_array()?;
            rows.iter()
                .all(toml::Value::is_array)
                .then(|| (key, rows.clone()))
        });
        match rows {
            Some((key, rows)) => {
                out.push_str(key);
                out.push_str(" = [\n");
                for r in rows {
                    out.push_str(&format!("    {r},\n"));
                }
                out.push_str("]\n");
            }
            None => {
                out.push_str(line);
                out.push('\n');
            }
        }
    }
    out
}

/// Runs the analysis with already-parsed flags: builds the scene, warns about an
/// implausible patient placement, shows a progress bar, writes the outputs and prints
/// the summary.
pub fn run(args: &Args) -> anyhow::Result<()> {
    if args.print_config {
        print!("{}", FileConfig::default().to_toml()?);
        return Ok(());
    }
    let mut fc = match &args.scene {
        Some(p) => FileConfig::parse(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("scene file {}", p.display()))?,
        None => FileConfig::default(),
    };
    fc.workspace.samples = args.samples;
    fc.workspace.threads = args.threads;
    if !args.cone_vertices.is_empty() {
        fc.workspace.cone_vertices = args.cone_vertices.clone();
    }
    if let Some(m) = args.margin {
        fc.workspace.margin = m;
    }
    if let Some(r) = args.bore_radius {
        fc.scene.bore.radius = r;
    }
    if let Some(path) = &args.mesh {
        let units = match args.units.as_str() {
            "metres" | "m" => MeshUnits::Metres,
            "centimetres" | "cm" => MeshUnits::Centimetres,
            "millimetres" | "mm" => MeshUnits::Millimetres,
            "auto" => MeshUnits::Auto,
            other => anyhow::bail!("unknown units {other}"),
        };
        fc.scene.patient = PatientConfig::Mesh {
            path: path.clone(),
            options: MeshLoadOptions {
                units,
                ..Default::default()
            },
        };
    } else if let PatientConfig::Mird(p) = &mut fc.scene.patient {
        if let Some(r) = args.resolution {
            p.organ_resolution = r;
        }
        if let Some(r) = args.skin_resolution {
            p.skin_resolution = r;
        }
    }
    let t = std::time::Instant::now();
    let scene = Scene::new(&fc.scene).context("building the scene")?;
    eprintln!(
        "scene: {} structures, {} triangles, built in {:.2} s",
        scene.structures().len(),
        scene
            .structures()
            .iter()
            .map(|s| s.mesh.len())
            .sum::<usize>(),
        t.elapsed().as_secs_f64()
    );
    if let Some(r) = scene.patient_repair_report() {
        eprintln!("mesh repairs: {r}");
    }
    for issue in scene.placement_warnings() {
        eprintln!("warning: {issue}");
    }
    let bar = ProgressBar::new(fc.workspace.samples);
    bar.set_style(ProgressStyle::with_template(
        "{bar:40} {pos}/{len} configs  {per_sec}  eta {eta}",
    )?);
    let result = workspace::run(&scene, &fc.workspace, &|done, _| bar.set_position(done))?;
    bar.finish();
    let files = crate::report::write_outputs(&result, &fc.workspace, &args.out)?;
    print!("{}", crate::report::summary_text(&result.summary));
    for f in files {
        println!("wrote              {}", f.display());
    }
    Ok(())
}
