//! The workspace analysis on a small N.

use crate::common::{scene, temp_dir};
use collision::workspace::{self, WorkspaceConfig};

fn small() -> WorkspaceConfig {
    WorkspaceConfig {
        samples: 3000,
        bin_radius: 0.03,
        threads: 2,
        block: 256,
        ..Default::default()
    }
}

#[test]
fn small_run_is_deterministic_agrees_with_brute_force_and_writes_outputs() {
    let s = scene();
    let cfg = small();
    let calls = std::sync::atomic::AtomicU64::new(0);
    let a = workspace::run(s, &cfg, &|done, total| {
        assert!(done <= total);
        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    })
    .expect("run");
    assert!(calls.load(std::sync::atomic::Ordering::Relaxed) >= 3000 / 256);
    let b = workspace::run(
        s,
        &WorkspaceConfig {
            threads: 1,
            block: 1000,
            ..cfg.clone()
        },
        &|_, _| {},
    )
    .expect("run");
    assert_eq!(a.counts, b.counts);
    assert_eq!(a.directions, b.directions);
    assert_eq!(a.summary.colliding, b.summary.colliding);
    let sm = &a.summary;
    assert_eq!(sm.samples, 3000);
    assert_eq!(
        sm.colliding,
        sm.colliding_self + sm.colliding_bore + sm.colliding_table + sm.colliding_patient
    );
    assert!(sm.colliding > 0 && sm.colliding < 3000);
    assert!(sm.vertices_reachable > 0, "{sm:?}");
    // Brute force on a handful of vertices: two reached, one over the lungs, one not reached.
    let mut picks: Vec<usize> = (0..a.counts.len())
        .filter(|&v| a.counts[v] > 0)
        .take(2)
        .collect();
    picks.extend((0..a.counts.len()).filter(|&v| a.over_lung[v]).take(1));
    picks.extend((0..a.counts.len()).filter(|&v| a.counts[v] == 0).take(1));
    let brute = workspace::brute_force_vertices(s, &cfg, &a, &picks);
    for (k, &v) in picks.iter().enumerate() {
        assert_eq!(brute[k], (a.counts[v], a.directions[v]), "vertex {v}");
    }
    // Outputs.
    let dir = temp_dir("ws");
    let files = collision::report::write_outputs(&a, &cfg, &dir).expect("outputs");
    assert_eq!(files.len(), 6);
    let ply = std::fs::read_to_string(dir.join("heatmap.ply")).expect("ply");
    assert!(
        ply.contains(&format!("element vertex {}", a.counts.len()))
            && ply.contains("property uchar red")
    );
    let dec = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(dir.join("heatmap_front.png")).expect("png"),
    ));
    let reader = dec.read_info().expect("png header");
    assert_eq!(reader.info().height, 800);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).expect("json"))
            .expect("parse");
    assert_eq!(json["samples"], 3000);
    let csv = std::fs::read_to_string(dir.join("vertices.csv")).expect("csv");
    assert_eq!(csv.lines().count(), a.counts.len() + 1);
}

#[test]
fn halton_samples_cover_the_joint_ranges() {
    let s = scene();
    let m = &s.robot().model;
    let qs: Vec<_> = (0..512).map(|i| workspace::sample(s, i)).collect();
    for j in 0..6 {
        let (lo, hi) = (m.joint(j).lower, m.joint(j).upper);
        assert!(qs.iter().all(|q| q[j] >= lo && q[j] <= hi));
        let below = qs.iter().filter(|q| q[j] < 0.5 * (lo + hi)).count();
        assert!((200..=312).contains(&below), "joint {j}: {below}");
    }
    assert!(qs.iter().all(|q| q[6] == 0.0));
    assert_eq!(workspace::radical_inverse(1, 2), 0.5);
    assert!((workspace::radical_inverse(5, 3) - 7.0 / 9.0).abs() < 1e-15);
}
