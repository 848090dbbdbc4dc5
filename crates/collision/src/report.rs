//! Presentation of a workspace result: the heat-map colours, the approach cones and
//! the output files (PLY meshes, PNG images drawn by [`crate::render`], JSON summary,
//! CSV per vertex). The analysis ([`crate::workspace`]) and the rasteriser know nothing
//! of each other; this module joins them.

use crate::mesh::TriMesh;
use crate::render;
use crate::workspace::{
    N_DIR_BINS, WorkspaceConfig, WorkspaceError, WorkspaceResult, WorkspaceSummary, bin_directions,
    tangents,
};

/// Heat-map colour of a share in [0, 1] (blue - cyan - green - yellow - red); grey for
/// unreachable vertices (`None`).
pub fn heat_colour(share: Option<f64>) -> [u8; 3] {
    let Some(s) = share else {
        return [170, 170, 170];
    };
    let s = s.clamp(0.0, 1.0);
    let stops: [(f64, [f64; 3]); 5] = [
        (0.0, [0.0, 0.0, 1.0]),
        (0.25, [0.0, 1.0, 1.0]),
        (0.5, [0.0, 1.0, 0.0]),
        (0.75, [1.0, 1.0, 0.0]),
        (1.0, [1.0, 0.0, 0.0]),
    ];
    for w in stops.windows(2) {
        let ((a, ca), (b, cb)) = (w[0], w[1]);
        if s <= b {
            let t = (s - a) / (b - a);
            return core::array::from_fn(|k| ((ca[k] + (cb[k] - ca[k]) * t) * 255.0).round() as u8);
        }
    }
    [255, 0, 0]
}

/// Per-vertex colours: dexterity relative to the maximum over the mesh.
pub fn vertex_colours(result: &WorkspaceResult) -> Vec<[u8; 3]> {
    let max = result.summary.max_directions.max(1) as f64;
    (0..result.counts.len())
        .map(|v| {
            let d = result.dexterity(v);
            heat_colour(if d == 0 { None } else { Some(d as f64 / max) })
        })
        .collect()
}

/// The approach cones of the given vertices as one mesh (a pyramid per populated
/// direction bin, apex at the vertex, extending `length` outward along the needle's
/// approach) with a colour per vertex.
pub fn approach_cones(
    result: &WorkspaceResult,
    vertices: &[usize],
    length: f64,
) -> (TriMesh, Vec<[u8; 3]>) {
    let mut m = TriMesh::default();
    let mut col = Vec::new();
    for &v in vertices {
        if v >= result.counts.len() {
            continue;
        }
        let apex = result.skin.vertices[v];
        let n_in = -result.normals[v];
        let t = tangents(&n_in);
        for k in 0..N_DIR_BINS {
            if result.directions[v] & (1u128 << k) == 0 {
                continue;
            }
            let dirs = bin_directions(k, &n_in, &t);
            let base = m.vertices.len() as u32;
            m.vertices.push(apex);
            col.push([255, 255, 255]);
            for d in &dirs {
                m.vertices.push(apex - d * length);
                col.push(heat_colour(Some(k as f64 / N_DIR_BINS as f64)));
            }
            for j in 0..4u32 {
                m.triangles
                    .push([base, base + 1 + j, base + 1 + (j + 1) % 4]);
            }
            m.triangles.push([base + 1, base + 3, base + 2]);
            m.triangles.push([base + 1, base + 4, base + 3]);
        }
    }
    (m, col)
}

/// The vertices whose cones are drawn: `cfg.cone_vertices`, or the three most dexterous
/// vertices over the lungs.
pub fn cone_vertices(result: &WorkspaceResult, cfg: &WorkspaceConfig) -> Vec<usize> {
    if !cfg.cone_vertices.is_empty() {
        return cfg.cone_vertices.clone();
    }
    let mut v: Vec<usize> = (0..result.counts.len())
        .filter(|&v| result.over_lung[v] && result.directions[v] != 0)
        .collect();
    v.sort_by_key(|&v| (std::cmp::Reverse(result.dexterity(v)), v));
    v.truncate(3);
    v
}

/// Writes `heatmap.ply`, `heatmap_front.png`, `heatmap_side.png`, `cones.ply`,
/// `summary.json` and `vertices.csv` into `dir` (created if missing). Returns the paths.
pub fn write_outputs(
    result: &WorkspaceResult,
    cfg: &WorkspaceConfig,
    dir: &std::path::Path,
) -> Result<Vec<std::path::PathBuf>, WorkspaceError> {
    let io = |p: &std::path::Path| {
        let path = p.display().to_string();
        move |source| WorkspaceError::Io {
            path: path.clone(),
            source,
        }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut out = Vec::new();
    let colours = vertex_colours(result);
    let p = dir.join("heatmap.ply");
    let mut w = std::io::BufWriter::new(std::fs::File::create(&p).map_err(io(&p))?);
    result
        .skin
        .write_ply(&mut w, Some(&colours))
        .map_err(io(&p))?;
    drop(w);
    out.push(p);
    for (view, name) in [
        (render::View::Front, "heatmap_front.png"),
        (render::View::Side, "heatmap_side.png"),
    ] {
        let p = dir.join(name);
        let img = render::render_heatmap(
            &result.skin,
            &colours,
            view,
            &render::Legend {
                max_value: result.summary.max_directions,
                bins: N_DIR_BINS,
                palette: heat_colour,
            },
        );
        img.write_png(&p).map_err(|e| WorkspaceError::Png {
            path: p.display().to_string(),
            message: e,
        })?;
        out.push(p);
    }
    let (cones, ccol) = approach_cones(result, &cone_vertices(result, cfg), cfg.cone_length);
    let p = dir.join("cones.ply");
    let mut w = std::io::BufWriter::new(std::fs::File::create(&p).map_err(io(&p))?);
    cones.write_ply(&mut w, Some(&ccol)).map_err(io(&p))?;
    drop(w);
    out.push(p);
    let p = dir.join("summary.json");
    let json = serde_json::to_string_pretty(&result.summary)
        .map_err(|e| WorkspaceError::Config(e.to_string()))?;
    std::fs::write(&p, json).map_err(io(&p))?;
    out.push(p);
    let p = dir.join("vertices.csv");
    let mut csv = String::from("vertex,x_m,y_m,z_m,samples,directions,over_lung\n");
    for v in 0..result.counts.len() {
        let x = result.skin.vertices[v];
        csv.push_str(&format!(
            "{v},{:.5},{:.5},{:.5},{},{},{}\n",
            x.x,
            x.y,
            x.z,
            result.counts[v],
            result.dexterity(v),
            result.over_lung[v] as u8
        ));
    }
    std::fs::write(&p, csv).map_err(io(&p))?;
    out.push(p);
    Ok(out)
}

/// `x` with `decimals` decimals for people: "none" when not finite, never "-0.0".
pub fn human_number(x: f64, decimals: usize) -> String {
    if !x.is_finite() {
        return "none".into();
    }
    let t = format!("{x:.decimals$}");
    match t.strip_prefix('-') {
        Some(abs) if abs.chars().all(|c| c == '0' || c == '.') => abs.to_string(),
        _ => t,
    }
}

/// The summary as the command prints it, a line per quantity. Says "none" or "no
/// samples" where there is nothing to count (never `inf`, `NaN` or `-0.0`).
pub fn summary_text(s: &WorkspaceSummary) -> String {
    let n = human_number;
    let mut t = String::new();
    let mut line = |text: String| {
        t.push_str(&text);
        t.push('\n');
    };
    line(format!("samples            {}", s.samples));
    line(format!(
        "time               {} s ({} samples/s, {} threads)",
        n(s.seconds, 2),
        n(s.samples_per_second, 0),
        s.threads
    ));
    line(if s.samples == 0 {
        "colliding          none (no samples)".into()
    } else {
        format!(
            "colliding          {} % (self {}, bore {}, table {}, patient {})",
            n(100.0 * s.colliding_share, 1),
            s.colliding_self,
            s.colliding_bore,
            s.colliding_table,
            s.colliding_patient
        )
    });
    line(format!("free near skin     {}", s.free_near_skin));
    line(format!(
        "skin vertices      {} ({} reachable)",
        s.vertices, s.vertices_reachable
    ));
    line(
        match (s.vertices_over_lungs, s.vertices_over_lungs_reachable) {
            (0, _) => "over the lungs     no vertices".into(),
            (v, 0) => format!("over the lungs     {v} vertices, none reached"),
            (v, _) => format!(
                "over the lungs     {v} vertices, {} % reachable, mean {} of {} directions",
                n(100.0 * s.over_lungs_reachable_share, 1),
                n(s.over_lungs_mean_directions, 1),
                s.direction_bins
            ),
        },
    );
    t
}
