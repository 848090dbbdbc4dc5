//! One millisecond of the twin: a bare physics step, and the plant behind the mock FPGA
//! (ten 100 us motor sub-steps and one physics step). Real time at 1 kHz needs < 1 ms.

use criterion::{Criterion, criterion_group, criterion_main};
use kinematics::{JointVector, Vector3};
use std::hint::black_box;
use twin::drive::DriveLoad;
use twin::{Tissue, Twin, TwinParams};

fn bench(c: &mut Criterion) {
    let mut t = Twin::new(TwinParams::default()).expect("twin");
    let q = JointVector::from_column_slice(&[0.05, -0.04, 0.3, 0.2, -0.3, 0.25, 0.03]);
    t.reset(&q);
    t.set_motors(&kinematics::mixing::actuators_from_joints(t.model(), &q));
    let tip = t.tip_pose().translation.vector;
    t.set_tissue(Some(Tissue::chest_wall(
        tip - Vector3::z() * 0.01,
        Vector3::z(),
    )));
    c.bench_function("twin_step_1ms", |b| b.iter(|| black_box(&mut t).step()));

    let mut load = DriveLoad::new(TwinParams::default(), 479.0, &[0.0; 7]).expect("load");
    let mut theta = [0.0; 7];
    c.bench_function("twin_plant_1ms_10_substeps", |b| {
        b.iter(|| {
            for _ in 0..10 {
                theta[3] += 1e-3;
                black_box(load.advance(1e-4, &theta));
            }
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
