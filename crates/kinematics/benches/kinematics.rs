//! Criterion benchmarks of the kinematics hot paths: FK of the tip, all frames, the
//! Jacobian, one teleoperation IK step and a full solve from a random seed.

use criterion::{Criterion, criterion_group, criterion_main};
use kinematics::ik::{self, IkOptions, SolveOptions, Target, TaskFrame};
use kinematics::rng::SplitMix64;
use kinematics::{
    JacobianPoint, JointVector, Pose, RobotModel, Vector3, fk_all, fk_frame6, fk_tip, jacobian,
    mixing,
};
use std::hint::black_box;

fn benches(c: &mut Criterion) {
    let m = RobotModel::paper();
    let mut rng = SplitMix64::new(1);
    let qs: Vec<JointVector> = (0..1024).map(|_| m.random_config(&mut rng)).collect();
    let mut k = 0usize;
    let mut next = move || {
        k = (k + 1) & 1023;
        k
    };
    c.bench_function("fk_tip", |b| b.iter(|| fk_tip(&m, black_box(&qs[next()]))));
    c.bench_function("fk_all", |b| b.iter(|| fk_all(&m, black_box(&qs[next()]))));
    c.bench_function("jacobian_tip", |b| {
        b.iter(|| jacobian(&m, black_box(&qs[next()]), JacobianPoint::Tip))
    });
    c.bench_function("counts_from_joints", |b| {
        b.iter(|| mixing::counts_from_joints(&m, black_box(&qs[next()])))
    });

    // One teleoperation step: frame 6 target moved by one 400 Hz increment
    // (50 mm/s and 20 deg/s), q7 locked, two iterations.
    let opts = IkOptions {
        locked: 1 << 6,
        ..IkOptions::default()
    };
    let steps: Vec<(JointVector, Target)> = qs
        .iter()
        .map(|q| {
            let f6 = fk_frame6(&m, q);
            let dp = Vector3::new(0.05, -0.03, 0.02).normalize() * (0.05 / 400.0);
            let dr = nalgebra::Rotation3::from_axis_angle(
                &Vector3::y_axis(),
                20f64.to_radians() / 400.0,
            );
            let pose = Pose::from_parts((f6.translation.vector + dp).into(), dr * f6.rotation);
            (
                *q,
                Target::Pose {
                    frame: TaskFrame::Frame6,
                    pose,
                },
            )
        })
        .collect();
    c.bench_function("ik_teleop_step", |b| {
        b.iter(|| {
            let (q, t) = &steps[next()];
            ik::step(&m, black_box(q), black_box(t), &opts, 2)
        })
    });

    // Full solve of the needle task and the full pose from an independent random seed.
    let problems: Vec<(JointVector, Target, Target)> = (0..1024)
        .map(|_| {
            let answer = m.random_config(&mut rng);
            let seed = m.random_config(&mut rng);
            let tip = fk_tip(&m, &answer);
            let needle = Target::Needle {
                tip: tip.translation.vector,
                axis: tip.rotation.matrix().column(2).into_owned(),
            };
            (
                seed,
                needle,
                Target::Pose {
                    frame: TaskFrame::Tip,
                    pose: tip,
                },
            )
        })
        .collect();
    let sopts = SolveOptions::default();
    c.bench_function("ik_solve_needle_random_seed", |b| {
        b.iter(|| {
            let (seed, t, _) = &problems[next()];
            ik::solve(&m, black_box(seed), black_box(t), &sopts)
        })
    });
    c.bench_function("ik_solve_pose_random_seed", |b| {
        b.iter(|| {
            let (seed, _, t) = &problems[next()];
            ik::solve(&m, black_box(seed), black_box(t), &sopts)
        })
    });
}

criterion_group!(kinematics_benches, benches);
criterion_main!(kinematics_benches);
