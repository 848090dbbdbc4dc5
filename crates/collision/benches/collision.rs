//! Criterion benchmarks of the collision queries (the teleoperation host calls them at
//! 400 Hz) and of a small workspace run.
//!
//! `cargo bench -p collision -- --warm-up-time 1 --measurement-time 3`

use collision::math::Vector3;
use collision::phantom::trunk_mesh;
use collision::workspace::{self, WorkspaceConfig};
use collision::{Scene, SceneConfig, Structure, StructureKind};
use criterion::{Criterion, criterion_group, criterion_main};
use kinematics::JointVector;
use std::hint::black_box;

/// Free and mixed configurations from the workspace sequence.
fn configs(scene: &Scene) -> (Vec<JointVector>, Vec<JointVector>) {
    let mixed: Vec<JointVector> = (0..512).map(|i| workspace::sample(scene, i)).collect();
    let free: Vec<JointVector> = (0..20_000)
        .map(|i| workspace::sample(scene, i))
        .filter(|q| scene.check(q, 0.005).is_ok())
        .take(512)
        .collect();
    (free, mixed)
}

fn bench_scene(c: &mut Criterion, name: &str, scene: &Scene) {
    let (free, mixed) = configs(scene);
    let q0 = JointVector::zeros();
    c.bench_function(&format!("{name}/check q=0 margin 5 mm"), |b| {
        b.iter(|| black_box(scene.check(black_box(&q0), 0.005)))
    });
    let mut i = 0;
    c.bench_function(&format!("{name}/check free configs"), |b| {
        b.iter(|| {
            i = (i + 1) % free.len();
            black_box(scene.check(&free[i], 0.005))
        })
    });
    let mut i = 0;
    c.bench_function(&format!("{name}/check mixed configs"), |b| {
        b.iter(|| {
            i = (i + 1) % mixed.len();
            black_box(scene.check(&mixed[i], 0.005))
        })
    });
    // Near contact: clear at 5 mm but not at 10 mm (the fallback to exact queries).
    let near: Vec<JointVector> = (0..40_000)
        .map(|i| workspace::sample(scene, i))
        .filter(|q| scene.check(q, 0.005).is_ok() && scene.check(q, 0.010).is_err())
        .take(256)
        .collect();
    eprintln!("{name}: {} near-contact configs", near.len());
    let mut i = 0;
    c.bench_function(&format!("{name}/check near-contact configs"), |b| {
        b.iter(|| {
            i = (i + 1) % near.len();
            black_box(scene.check(&near[i], 0.005))
        })
    });
    c.bench_function(&format!("{name}/min_distance q=0"), |b| {
        b.iter(|| black_box(scene.min_distance(black_box(&q0))))
    });
    let mut i = 0;
    c.bench_function(&format!("{name}/min_distance free configs"), |b| {
        b.iter(|| {
            i = (i + 1) % free.len();
            black_box(scene.min_distance(&free[i]))
        })
    });
    let mut i = 0;
    c.bench_function(&format!("{name}/min_distance_exact free configs"), |b| {
        b.iter(|| {
            i = (i + 1) % free.len();
            black_box(scene.min_distance_exact(&free[i]))
        })
    });
    c.bench_function(&format!("{name}/needle_state q=0"), |b| {
        b.iter(|| black_box(scene.needle_state(black_box(&q0))))
    });
    // Tips inside the skin (q7 pushed in by 5 cm): the point-in-solid tests run.
    let inside: Vec<JointVector> = free
        .iter()
        .map(|q| {
            let mut q = *q;
            q[6] = 0.05;
            q
        })
        .filter(|q| scene.needle_state(q).tip_inside_skin)
        .take(64)
        .collect();
    eprintln!(
        "{name}: {} configs with the tip inside the skin",
        inside.len()
    );
    if !inside.is_empty() {
        let mut i = 0;
        c.bench_function(&format!("{name}/needle_state tip inside skin"), |b| {
            b.iter(|| {
                i = (i + 1) % inside.len();
                black_box(scene.needle_state(&inside[i]))
            })
        });
    }
}

/// The inside test: the voxel sides against parry's projection alone, on a grid of
/// points over each structure's box (most far from its surface: in the ribs' box, the
/// lungs).
fn bench_contains(c: &mut Criterion, scene: &Scene) {
    let n = scene.structures().len();
    let points: Vec<(usize, Vector3)> = (0..n)
        .flat_map(|s| {
            let (lo, hi) = scene.structures()[s].mesh.bbox();
            (0..512).map(move |k| {
                let f = |m: u32| ((k * m) % 1000) as f64 / 1000.0;
                let t = Vector3::new(f(7919), f(104_729), f(1_299_709));
                (s, lo + (hi - lo).component_mul(&t))
            })
        })
        .collect();
    type InsideTest = fn(&Scene, usize, &Vector3) -> bool;
    let tests: [(&str, InsideTest); 2] = [
        ("contains (voxel sides)", Scene::contains),
        ("contains_exact (parry)", Scene::contains_exact),
    ];
    for (name, test) in tests {
        let mut i = 0;
        c.bench_function(
            &format!("mird/{name}, points in every structure's box"),
            |b| {
                b.iter(|| {
                    i = (i + 1) % points.len();
                    let (s, p) = &points[i];
                    black_box(test(scene, *s, p))
                })
            },
        );
    }
}

fn benches(c: &mut Criterion) {
    let t0 = std::time::Instant::now();
    let mird = Scene::new(&SceneConfig::default()).expect("MIRD scene");
    eprintln!("mird: scene built in {:.2} s", t0.elapsed().as_secs_f64());
    bench_contains(c, &mird);
    bench_scene(c, "mird", &mird);
    c.bench_function("mird/needle_path_distances q=0 (+10 cm)", |b| {
        b.iter(|| black_box(mird.needle_path_distances(&JointVector::zeros(), 0.1)))
    });
    // A ~100k-triangle body mesh as the patient.
    let body = trunk_mesh(0.0042).expect("body mesh");
    eprintln!("100k scene: {} triangles", body.len());
    let big = Scene::from_structures(
        &SceneConfig::default(),
        vec![Structure {
            name: "body".into(),
            kind: StructureKind::Skin,
            mesh: body,
        }],
    )
    .expect("100k scene");
    bench_scene(c, "mesh100k", &big);
    let cfg = WorkspaceConfig {
        samples: 20_000,
        ..Default::default()
    };
    let mut g = c.benchmark_group("workspace");
    g.sample_size(10);
    g.bench_function("run N=20000 (2 threads)", |b| {
        b.iter(|| black_box(workspace::run(&mird, &cfg, &|_, _| {})))
    });
    g.finish();
}

criterion_group!(collision_benches, benches);
criterion_main!(collision_benches);
