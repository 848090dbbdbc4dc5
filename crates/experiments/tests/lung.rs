//! The lung-access experiments: the side rule, the coverage split, the regular grid, and
//! the exact approach map against the sampled analysis.

use collision::math::Vector3;
use collision::workspace::{N_DIR_BINS, direction_bin, tangents};
use experiments::cones::{self, ExactConfig};
use experiments::workspace::{Side, classify, coverage, default_scene, run_protocol};

#[test]
fn sides_follow_the_outward_normal_in_the_transverse_plane() {
    let side = |x: f64, y: f64, z: f64| classify(&Vector3::new(x, y, z).normalize());
    assert_eq!(side(0.0, -1.0, 0.0), Side::Anterior);
    assert_eq!(side(0.0, 1.0, 0.0), Side::Posterior);
    assert_eq!(side(1.0, 0.0, 0.0), Side::Lateral);
    assert_eq!(side(-1.0, 0.0, 0.0), Side::Lateral);
    // 40 deg from anterior, tilted toward the head: still anterior.
    let a = 40f64.to_radians();
    assert_eq!(side(a.sin(), -a.cos(), 0.8), Side::Anterior);
    // 50 deg from anterior: lateral; 50 deg from posterior: lateral; 40: posterior.
    let b = 50f64.to_radians();
    assert_eq!(side(-b.sin(), -b.cos(), 0.0), Side::Lateral);
    assert_eq!(side(b.sin(), b.cos(), 0.0), Side::Lateral);
    assert_eq!(side(a.sin(), a.cos(), 0.0), Side::Posterior);
    // A cap facing the head.
    assert_eq!(side(0.01, -0.05, 1.0), Side::Lateral);
}

#[test]
fn coverage_splits_the_vertices_over_the_lungs_and_the_grid_runs() {
    let scene = default_scene().expect("scene");
    let (r, run) = run_protocol(&scene, 4096, true).expect("grid run");
    assert_eq!(run.summary.samples, 4096, "4^6 grid configurations");
    assert_eq!(run.protocol, "grid");
    let rows = coverage(&r, &r.directions, None);
    assert_eq!(rows.len(), 4);
    let total = &rows[3];
    assert_eq!(total.vertices, r.summary.vertices_over_lungs);
    assert_eq!(
        rows[..3].iter().map(|x| x.vertices).sum::<usize>(),
        total.vertices
    );
    assert_eq!(
        rows[..3].iter().map(|x| x.reached).sum::<usize>(),
        total.reached
    );
    assert_eq!(total.reached, r.summary.vertices_over_lungs_reachable);
    // The MIRD trunk has skin over the lungs on all three sides.
    assert!(rows[..3].iter().all(|x| x.vertices > 0), "{rows:?}");
    // A hand-made direction set: one bin on every anterior vertex.
    let dirs: Vec<u128> = r
        .normals
        .iter()
        .map(|n| u128::from(classify(n) == Side::Anterior))
        .collect();
    let rows = coverage(&r, &dirs, None);
    assert_eq!(rows[0].reached, rows[0].vertices);
    assert_eq!((rows[1].reached, rows[2].reached), (0, 0));
    assert_eq!(rows[0].mean_directions, 1.0);
}

#[test]
fn exact_map_contains_every_bin_the_sampled_analysis_reached() {
    // The paper's full protocol (1.77e6 samples): every (vertex, bin) pair over the lungs
    // that a sample reached, among them the pairs reached only near a bin's edge or with
    // the tip off the vertex, must be in the exact map.
    let scene = default_scene().expect("scene");
    let (r, _) = run_protocol(&scene, 1_770_000, false).expect("sampled run");
    let reached: Vec<usize> = (0..r.over_lung.len())
        .filter(|&v| r.over_lung[v] && r.directions[v] != 0)
        .collect();
    assert!(
        reached.len() > 100,
        "the sampled run reaches {}",
        reached.len()
    );
    let cfg = ExactConfig::default();
    let mut missed = Vec::new();
    let mut checked = 0;
    for &v in &reached {
        let bins: Vec<usize> = (0..128).filter(|k| r.directions[v] >> k & 1 == 1).collect();
        let exact = cones::vertex_map(&scene, &r, v, Some(&bins), &cfg);
        for &k in &bins {
            if exact >> k & 1 == 0 {
                missed.push((v, k));
            }
        }
        checked += bins.len();
    }
    assert!(checked > reached.len());
    assert!(
        missed.is_empty(),
        "sampled-only (vertex, bin) pairs: {missed:?}"
    );
}

#[test]
fn every_exact_bin_has_a_witness_the_sampled_analysis_would_count() {
    let scene = default_scene().expect("scene");
    let (r, _) = run_protocol(&scene, 2000, false).expect("sampled run");
    let over: Vec<usize> = (0..r.over_lung.len()).filter(|&v| r.over_lung[v]).collect();
    // An anterior and a lateral vertex over the lungs.
    let cfg = ExactConfig::default();
    let model = &scene.robot().model;
    let mut reached = 0;
    for side in [Side::Anterior, Side::Lateral] {
        let v = *over
            .iter()
            .find(|&&v| classify(&r.normals[v]) == side)
            .expect("a vertex on the side");
        let n_in = -r.normals[v];
        let t = tangents(&n_in);
        let mut bits = 0u128;
        for k in 0..N_DIR_BINS {
            let Some(q) = cones::bin_witness(&scene, &cones::Approach::of(&r, v, k), &cfg) else {
                continue;
            };
            bits |= 1 << k;
            let (_, tip) = scene.place(&q);
            let d = tip.rotation.matrix().column(2).into_owned();
            assert!(
                (tip.translation.vector - r.skin.vertices[v]).norm() <= 0.005,
                "bin {k}"
            );
            assert_eq!(direction_bin(&d, &n_in, &t), Some(k));
            assert!(scene.check(&q, 0.0).is_ok(), "bin {k}: {q:?}");
            assert!(model.within_limits(&q) && q[6] == 0.0, "bin {k}: {q:?}");
        }
        reached += bits.count_ones();
        // Each bin is decided on its own: asking for a subset gives the same answer.
        let odd: Vec<usize> = (1..N_DIR_BINS).step_by(2).collect();
        let mask = odd.iter().fold(0u128, |m, &k| m | 1 << k);
        assert_eq!(
            cones::vertex_map(&scene, &r, v, Some(&odd), &cfg),
            bits & mask
        );
    }
    assert!(reached > 0, "some bin of the two vertices is reached");
}

#[test]
fn exact_map_places_the_needle_on_the_vertex_along_the_bin() {
    let scene = default_scene().expect("scene");
    let (r, _) = run_protocol(&scene, 2000, false).expect("sampled run");
    let v = (0..r.over_lung.len())
        .find(|&v| r.over_lung[v] && classify(&r.normals[v]) == Side::Anterior)
        .expect("an anterior vertex over the lungs");
    let n_in = -r.normals[v];
    let d = cones::candidates(0, &n_in)[0];
    assert!(
        (d - n_in).norm() < 1e-9,
        "bin 0's centre is the inward normal"
    );
    if let Some(q) = cones::place_needle(&scene, &r.skin.vertices[v], &d, &ExactConfig::default()) {
        let (_, tip) = scene.place(&q);
        assert!((tip.translation.vector - r.skin.vertices[v]).norm() < 1e-5);
        assert!(tip.rotation.matrix().column(2).dot(&d) > 1.0 - 1e-6);
        assert!(scene.check(&q, 0.0).is_ok());
    }
    // Every candidate direction lies in its own bin.
    let t = tangents(&n_in);
    for k in 0..N_DIR_BINS {
        for ds in [
            cones::candidates(k, &n_in),
            cones::dense_candidates(k, &n_in),
        ] {
            assert!(!ds.is_empty(), "bin {k}");
            assert!(
                ds.iter().all(|d| direction_bin(d, &n_in, &t) == Some(k)),
                "bin {k}"
            );
        }
    }
}

#[test]
fn reports_are_written_with_the_coverage_by_side() {
    let out = std::env::temp_dir().join(format!("ctbot-lung-{}", std::process::id()));
    let opts = experiments::Options {
        size: Some(729),
        ..Default::default()
    };
    let w = experiments::run("workspace", &out, &opts).expect("workspace");
    assert_eq!(w["runs"].as_array().map(Vec::len), Some(2));
    assert_eq!(w["runs"][1]["summary"]["samples"], 729, "3^6 grid");
    for f in [
        "report.md",
        "result.json",
        "halton/summary.json",
        "grid/summary.json",
    ] {
        assert!(out.join("workspace").join(f).is_file(), "{f}");
    }
    for f in ["halton_map.png", "grid_map.png"] {
        let b = std::fs::read(out.join("workspace").join(f)).expect("png");
        assert_eq!(&b[..4], b"\x89PNG");
    }
    let opts = experiments::Options {
        vertices: Some(3),
        bins: Some(4),
        ..opts
    };
    let c = experiments::run("cones", &out, &opts).expect("cones");
    assert_eq!(
        (c["vertices"].as_u64(), c["bins"].as_u64()),
        (Some(3), Some(4))
    );
    assert_eq!(c["exact"].as_array().map(Vec::len), Some(4));
    let md = std::fs::read_to_string(out.join("cones/report.md")).expect("report");
    assert!(md.contains("| anterior |") && md.contains("| posterior |"));
    for f in ["exact_map.png", "sampled_map.png"] {
        let b = std::fs::read(out.join("cones").join(f)).expect("png");
        assert_eq!(&b[..4], b"\x89PNG");
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn bad_options_are_refused_before_anything_runs() {
    use experiments::{ExperimentError, Options, run};
    let out = std::env::temp_dir().join(format!("ctbot-lung-bad-{}", std::process::id()));
    let refused = |name: &str, opts: Options| match run(name, &out, &opts) {
        Err(e @ ExperimentError::Options(_)) => {
            assert!(e.is_bad_input());
            e.to_string()
        }
        other => panic!("{name} {opts:?}: {other:?}"),
    };
    let bins = |b| Options {
        bins: Some(b),
        ..Default::default()
    };
    assert!(refused("cones", bins(0)).contains("bins must be at least 1"));
    assert!(refused("cones", bins(72)).contains("bins must be at most 71, got 72"));
    let vertices = Options {
        vertices: Some(0),
        ..Default::default()
    };
    assert!(refused("cones", vertices).contains("vertices must be at least 1"));
    let size = Options {
        size: Some(0),
        ..Default::default()
    };
    assert!(refused("workspace", size).contains("size must be at least 1"));
    // An option the experiment does not use is refused, not ignored.
    let msg = refused("workspace", bins(4));
    assert!(
        msg.starts_with("workspace: option bins does not apply"),
        "{msg}"
    );
    let compliance = Options {
        compliance: Some(f64::NAN),
        ..Default::default()
    };
    assert!(refused("loads", compliance).contains("compliance must be a finite scale"));
    assert!(matches!(
        run("nope", &out, &Options::default()),
        Err(ExperimentError::Unknown(_))
    ));
    // Nothing was written.
    assert!(!out.exists());
}
