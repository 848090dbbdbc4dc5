//! The loop's step side by side on the MIRD scene near the skin: the damped-least-squares
//! step (`Teleop::cycle` with `dls`) and the QP step (`qp`: near pairs, dampers, one
//! solve) with each of its solvers (`qp_active_set`, the default; `qp_clarabel`, the
//! interior-point reference), each with its gate queries. Also prints, outside criterion, the
//! median and p99 over 20 000 cycles and the heap allocations per cycle in steady state
//! (a counting global allocator).

use criterion::{Criterion, criterion_group, criterion_main};
use kinematics::Vector3;
use kinematics::{JointVector, RobotModel};
use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;
use teleop_core::gate::SceneGate;
use teleop_core::qp::{QpBackend, QpParams, QpRequest, QpSolves, QpStep, Solver};
use teleop_core::teleop::{CycleInput, Teleop, TeleopParams};
use teleop_host::app;
use teleop_host::config::Config;

/// The system allocator, counting allocations.
struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

// SAFETY: every call forwards to the system allocator unchanged.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: the caller's contract is passed on.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: the caller's contract is passed on.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: the caller's contract is passed on.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// A slow circular motion of frame 6 that reverses, so the arm stays near the skin.
fn input(k: u64) -> CycleInput {
    let s = (k as f64 * 0.01).sin();
    CycleInput {
        twist: [
            0.003 * s,
            0.003 * (k as f64 * 0.013).cos(),
            0.001 * s,
            0.02 * s,
            0.0,
            0.0,
        ],
        gamma: 1.0,
        insert_steps: 0,
        enabled: true,
    }
}

fn bench(c: &mut Criterion) {
    let cfg = Config::default();
    let model = RobotModel::paper();
    let (scene, plan) = app::phantom_biopsy(&cfg, &model).expect("scene and plan");
    let q0: JointVector = plan.q_pre;
    let mut group = c.benchmark_group("step_mird");
    for (name, solver, backend) in [
        ("dls", Solver::Dls, QpBackend::default()),
        ("qp_active_set", Solver::Qp, QpBackend::ActiveSet),
        ("qp_clarabel", Solver::Qp, QpBackend::Clarabel),
    ] {
        let params = TeleopParams {
            solver,
            qp: QpParams {
                backend,
                ..QpParams::default()
            },
            ..TeleopParams::default()
        };
        let mut gate = SceneGate::new(scene.clone(), 0.002);
        let mut t = Teleop::new(model, params, q0);
        let mut k = 0u64;
        group.bench_function(name, |b| {
            b.iter(|| {
                k += 1;
                black_box(t.cycle(&input(k), &mut gate));
            })
        });
        // Percentiles and allocations outside criterion.
        let mut times = Vec::with_capacity(20_000);
        let switches = involuntary_switches();
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        let mut dampers = 0usize;
        let mut profile: Vec<(QpSolves, f64)> = Vec::with_capacity(20_000);
        for _ in 0..20_000 {
            k += 1;
            let inp = input(k);
            let t0 = Instant::now();
            black_box(t.cycle(&inp, &mut gate));
            let us = t0.elapsed().as_secs_f64() * 1e6;
            times.push(us);
            if let Some(qp) = t.qp() {
                profile.push((qp.last, us));
            }
            dampers += t.qp().map_or(0, |q| q.near().as_slice().len());
        }
        let allocs = ALLOCATIONS.load(Ordering::Relaxed) - before;
        println!(
            "{name}: {} involuntary context switches over 20000 cycles",
            involuntary_switches().saturating_sub(switches)
        );
        if !profile.is_empty() {
            println!("{name}: {}", solve_profile(&profile));
        }
        times.sort_by(f64::total_cmp);
        println!(
            "{name}: median {:.1} us, p99 {:.1} us, max {:.1} us over 20000 cycles; {:.3} allocations per cycle; {:.2} near pairs per cycle",
            times[10_000],
            times[19_800],
            times[19_999],
            allocs as f64 / 20_000.0,
            dampers as f64 / 20_000.0
        );
    }
    group.finish();
    // The QP step alone (no gate, no law around it), per solver, from the same start on
    // the same inputs: near pairs, dampers, cost, one or two solves.
    for backend in [QpBackend::ActiveSet, QpBackend::Clarabel] {
        let mut step = QpStep::new(QpParams {
            backend,
            ..QpParams::default()
        });
        let dt = TeleopParams::default().dt;
        let mut q = q0;
        let mut times = Vec::with_capacity(20_000);
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        for k in 0..20_000u64 {
            let t = input(k).twist;
            let req = QpRequest {
                v: Vector3::new(t[0], t[1], t[2]),
                w: Vector3::new(t[3], t[4], t[5]),
                u7: 0.0,
                inside: false,
            };
            let t0 = Instant::now();
            let o = black_box(step.step(&model, dt, &q, &req, Some(&scene)));
            times.push(t0.elapsed().as_secs_f64() * 1e6);
            q = o.q;
        }
        let allocs = ALLOCATIONS.load(Ordering::Relaxed) - before;
        times.sort_by(f64::total_cmp);
        println!(
            "QpStep::step alone ({backend:?}): median {:.1} us, p99 {:.1} us, max {:.1} us over 20000 steps; {:.3} allocations per step; levels full/relaxed/held {:?}",
            times[10_000],
            times[19_800],
            times[19_999],
            allocs as f64 / 20_000.0,
            step.levels
        );
    }
}

/// The thread's involuntary context switches so far (preemptions by other processes), 0
/// where `/proc` has no count.
fn involuntary_switches() -> u64 {
    std::fs::read_to_string("/proc/thread-self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("nonvoluntary_ctxt_switches:"))
                .and_then(|v| v.trim().parse().ok())
        })
        .unwrap_or(0)
}

/// Cycles, their median and largest time (us) and the iterations per solve, for the cycles
/// with one solve and those with two (the fallback level).
fn solve_profile(profile: &[(QpSolves, f64)]) -> String {
    let mut out = String::new();
    for solves in 1..=2 {
        let mut times: Vec<f64> = Vec::new();
        let mut iters: Vec<u32> = Vec::new();
        for (s, us) in profile.iter().filter(|(s, _)| s.solves == solves) {
            times.push(*us);
            iters.push(s.iterations);
        }
        if times.is_empty() {
            continue;
        }
        times.sort_by(f64::total_cmp);
        iters.sort_unstable();
        let n = times.len();
        let mean_it = iters.iter().map(|&i| f64::from(i)).sum::<f64>() / n as f64;
        out += &format!(
            "{n} cycles with {solves} solve(s): median {:.1} us, max {:.1} us, iterations mean {:.1} max {}; ",
            times[n / 2],
            times[n - 1],
            mean_it,
            iters[n - 1]
        );
    }
    out
}

criterion_group!(benches, bench);
criterion_main!(benches);
