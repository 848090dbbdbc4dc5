//! The workspace-analysis command line, shared by the `ctbot-workspace` binary and the
//! host's `ctbot workspace` subcommand (the binary edge: errors are anyhow here).
//!
//!
//! ```text
//! ctbot-workspace --out out/ws                 # default N = 1.77e6, MIRD phantom
//! ctbot-workspace -n 100000 --mesh body.stl --units millimetres --bore-radius 0.35
//! ctbot-workspace --print-config > scene.toml  # then --config scene.toml
//! ```

use crate::{
    MeshLoadOptions, MeshUnits, PatientConfig, Scene, SceneConfig, WorkspaceConfig, workspace,
};
use anyhow::Context;
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};

/// Flags of the workspace analysis (`ctbot-workspace` and `ctbot workspace`).
#[derive(Parser, Debug)]
#[command(
    name = "ctbot-workspace",
    version,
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
    /// Scene + workspace config (TOML with `[scene]` and `[workspace]` tables).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Print the default configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

#[derive(serde::Serialize, serde::Deserialize, Default)]
#[serde(default)]
struct FileConfig {
    scene: SceneConfig,
    workspace: WorkspaceConfig,
}

/// Runs the analysis with already-parsed flags: builds the scene, shows a progress bar,
/// writes the outputs and prints the summary.
pub fn run(args: &Args) -> anyhow::Result<()> {
    if args.print_config {
        println!("{}", toml::to_string_pretty(&FileConfig::default())?);
        return Ok(());
    }
    let mut fc = match &args.config {
        Some(p) => toml::from_str::<FileConfig>(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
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
        eprintln!("mesh repairs: {r:?}");
    }
    let bar = ProgressBar::new(fc.workspace.samples);
    bar.set_style(ProgressStyle::with_template(
        "{bar:40} {pos}/{len} configs  {per_sec}  eta {eta}",
    )?);
    let result = workspace::run(&scene, &fc.workspace, &|done, _| bar.set_position(done))?;
    bar.finish();
    let files = crate::report::write_outputs(&result, &fc.workspace, &args.out)?;
    let s = &result.summary;
    println!("samples            {}", s.samples);
    println!(
        "time               {:.2} s ({:.0} samples/s, {} threads)",
        s.seconds, s.samples_per_second, s.threads
    );
    println!(
        "colliding          {:.1} % (self {}, bore {}, table {}, patient {})",
        100.0 * s.colliding_share,
        s.colliding_self,
        s.colliding_bore,
        s.colliding_table,
        s.colliding_patient
    );
    println!("free near skin     {}", s.free_near_skin);
    println!(
        "skin vertices      {} ({} reachable)",
        s.vertices, s.vertices_reachable
    );
    println!(
        "over the lungs     {} vertices, {:.1} % reachable, mean {:.1} of {} directions",
        s.vertices_over_lungs,
        100.0 * s.over_lungs_reachable_share,
        s.over_lungs_mean_directions,
        s.direction_bins
    );
    for f in files {
        println!("wrote              {}", f.display());
    }
    Ok(())
}
