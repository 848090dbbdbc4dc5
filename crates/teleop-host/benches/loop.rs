//! One iteration of the 400 Hz loop on the MIRD scene: input guard, IK step (inside
//! `Teleop::cycle`), collision gate (clearance of the current and candidate
//! configurations), conversion to motor counts and encoding of the setpoint frame.

use criterion::{Criterion, criterion_group, criterion_main};
use kinematics::{JointVector, RobotModel, mixing};
use protocol::session::Sealer;
use protocol::{MAX_FRAME, Message, Setpoints, Units};
use std::hint::black_box;
use teleop_core::gate::SceneGate;
use teleop_core::teleop::{CycleInput, Teleop, TeleopParams};
use teleop_host::app;
use teleop_host::config::Config;
use teleop_host::input::guard::{DeadmanSource, InputGuard};
use teleop_host::input::{InputEvent, InputReading};

fn bench(c: &mut Criterion) {
    let cfg = Config::default();
    let model = RobotModel::paper();
    let (scene, plan) = app::phantom_biopsy(&cfg, &model).expect("scene and plan");
    let mut gate = SceneGate::new(scene, 0.002);
    let mut gc = app::settings(&cfg).expect("settings").guard;
    gc.deadman = DeadmanSource::None;
    let mut guard = InputGuard::new(gc);
    let q0: JointVector = plan.q_pre;
    let mut teleop = Teleop::new(model, TeleopParams::default(), q0);
    let mut k = 0u64;
    let mut buf = [0u8; MAX_FRAME];
    let mut sealer = Sealer::with_key(&[7; 32]);
    c.bench_function("loop_iteration_mird", |b| {
        b.iter(|| {
            k += 1;
            // A slow circular motion of the puck, reversing so the arm stays near the plan.
            let s = (k as f64 * 0.01).sin();
            let axes = [
                0.3 * s,
                0.3 * (k as f64 * 0.013).cos(),
                0.1 * s,
                0.05 * s,
                0.0,
                0.0,
            ];
            let reading = InputReading {
                axes,
                buttons: 0,
                t: k as f64 / 400.0,
                connected: true,
            };
            let ev = [InputEvent::Motion {
                axes,
                period_ms: Some(3),
            }];
            let g = guard.update(reading.t, &reading, &ev);
            let out = teleop.cycle(
                &CycleInput {
                    twist: g.twist,
                    gamma: g.gamma,
                    insert_steps: 0,
                    enabled: g.inhibit.is_none(),
                },
                &mut gate,
            );
            let counts = mixing::counts_from_joints(&model, &out.q).expect("counts");
            let mut values = [0.0; 8];
            for i in 0..7 {
                values[i] = counts[i] as f64;
            }
            let msg = Message::Setpoints(Setpoints {
                seq: k as u32,
                host_time_ns: k,
                units: Units::Counts,
                axis_mask: 0x7F,
                values,
            });
            black_box(sealer.seal(&msg, &mut buf).expect("seal"))
        })
    });
}

criterion_group!(loop_benches, bench);
criterion_main!(loop_benches);
