//! The safety property at scale: "no commanded configuration ever collides or leaves the
//! joint limits", over many random input streams for each step (`dls`, `qp`) on the MIRD
//! scene.
//!
//! `cargo run --release -p teleop-host --example safety_streams -- N [CYCLES] [dls|qp]`
//! runs `N` streams per step (both steps, or the one named) of `CYCLES` cycles (default
//! 60) each, from random collision-free starting configurations. Each stream is a
//! sequence of segments of one kind, chosen at random: full deflection along one axis
//! (into whatever is there), rapid reversals (the sign flips every cycle), random
//! directions with gamma changes, deadman flicker (motion enabled every other cycle), a
//! stuck axis (one axis held at full scale), insertion and retraction bursts, and full
//! deflection into the nearest obstacle (the tip driven at full speed along the nearest
//! pair's witness direction, re-aimed every cycle). A failure is a commanded configuration
//! outside the joint limits or colliding, or a cycle that starts and ends with the needle
//! in the tissue and turns the needle's axis or moves its tip off the axis by more than
//! `teleop::LOCK_TOLERANCE` (1e-6 rad, 1 um). Prints the count, the failures of each kind, the gate's refusals
//! (candidates it held back: safe, but the step should make them rare) and the time, with
//! a progress line every 10 000 streams; exits 1 on a failure.

use collision::scene::NearPairs;
use kinematics::rng::SplitMix64;
use kinematics::{JointVector, RobotModel, Vector3, fk_tip};
use std::time::Instant;
use teleop_core::gate::SceneGate;
use teleop_core::qp::Solver;
use teleop_core::teleop::{CycleInput, Gate, Teleop, TeleopParams};
use teleop_host::app;
use teleop_host::config::Config;

/// A random number in `[lo, hi)`.
fn uniform(rng: &mut SplitMix64, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.next_f64()
}

/// Largest motion of the tip off the needle's axis (m), and turn of the axis (rad), in one
/// cycle in the tissue: the tolerance of the DLS step's own lock check.
const LOCK_TOLERANCE: f64 = teleop_core::teleop::LOCK_TOLERANCE;

/// How many kinds of segment there are.
const KINDS: u64 = 7;

/// Full-scale device twist (m/s, rad/s).
const FULL: [f64; 6] = [0.01, 0.01, 0.01, 0.2, 0.2, 0.2];

/// Full deflection toward the nearest obstacle within 0.1 m (the nearest pair's witness
/// direction, part to obstacle), or along `dir` when nothing is that near.
fn into_nearest(
    scene: &collision::Scene,
    q: &JointVector,
    dir: &[f64; 6],
    near: &mut NearPairs,
) -> CycleInput {
    scene.near_pairs(q, 0.1, near);
    let mut d = [dir[0], dir[1], dir[2]];
    if let Some(p) = near
        .as_slice()
        .iter()
        .min_by(|a, b| a.distance.total_cmp(&b.distance))
    {
        d = std::array::from_fn(|i| p.on_other[i] - p.on_part[i]);
    }
    let norm = d.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    let mut twist = [0.0; 6];
    for i in 0..3 {
        twist[i] = FULL[i] * d[i] / norm;
    }
    CycleInput {
        twist,
        gamma: 1.0,
        insert_steps: 0,
        enabled: true,
    }
}

/// The input of one cycle of a segment of kind `kind` (0..6, see [`into_nearest`] for the
/// last kind) at cycle `k` of it.
fn segment_input(kind: u64, k: usize, dir: &[f64; 6], gamma: f64, axis: usize) -> CycleInput {
    let full = FULL;
    let mut twist = [0.0; 6];
    let mut enabled = true;
    let mut insert_steps = 0;
    match kind {
        // Full deflection along one axis.
        0 => twist[axis] = full[axis] * dir[0].signum(),
        // Rapid reversals.
        1 => {
            let sign = if k.is_multiple_of(2) { 1.0 } else { -1.0 };
            for i in 0..6 {
                twist[i] = full[i] * dir[i] * sign;
            }
        }
        // A random direction (gamma changes per segment).
        2 => {
            for i in 0..6 {
                twist[i] = full[i] * dir[i];
            }
        }
        // Deadman flicker.
        3 => {
            for i in 0..6 {
                twist[i] = full[i] * dir[i];
            }
            enabled = k.is_multiple_of(2);
        }
        // A stuck axis at full scale with the others random.
        4 => {
            for i in 0..6 {
                twist[i] = full[i] * dir[i];
            }
            twist[axis] = full[axis];
        }
        // Insertion and retraction bursts with some motion.
        _ => {
            for i in 0..3 {
                twist[i] = full[i] * dir[i] * 0.3;
            }
            insert_steps = if dir[5] > 0.0 { 3 } else { -3 };
        }
    }
    CycleInput {
        twist,
        gamma,
        insert_steps,
        enabled,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let cycles: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(60);
    let solvers: &[Solver] = match args.get(3).map(String::as_str) {
        None => &[Solver::Dls, Solver::Qp],
        Some("dls") => &[Solver::Dls],
        Some("qp") => &[Solver::Qp],
        Some(other) => {
            eprintln!("error: the step must be dls or qp, got {other}");
            std::process::exit(2);
        }
    };
    let cfg = Config::default();
    let model = RobotModel::paper();
    let scene = match app::build_scene(&cfg) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: scene: {e}");
            std::process::exit(1);
        }
    };
    let mut failed = false;
    for &solver in solvers {
        let mut rng = SplitMix64::new(0x5afe);
        let mut gate = SceneGate::new(scene.clone(), 0.002);
        let mut near = NearPairs::default();
        let params = TeleopParams {
            solver,
            ..TeleopParams::default()
        };
        let started = Instant::now();
        let (mut failures, mut total_cycles, mut refusals) = (0u64, 0u64, 0u64);
        let (mut lock_cycles, mut lock_failures) = (0u64, 0u64);
        let (mut max_lateral, mut max_turned) = (0.0f64, 0.0f64);
        for stream in 0..n {
            // A random collision-free start.
            let q0: JointVector = loop {
                let q = model.random_config(&mut rng);
                if !gate.clearance(&q).collides {
                    break q;
                }
            };
            let mut t = Teleop::new(model, params, q0);
            let mut inside = gate.clearance(&q0).needle_depth.is_some();
            let mut k = 0;
            while k < cycles {
                let kind = rng.next_u64() % KINDS;
                let len = (5 + rng.next_u64() % 30) as usize;
                let dir: [f64; 6] = std::array::from_fn(|_| uniform(&mut rng, -1.0, 1.0));
                let gamma = uniform(&mut rng, 0.1, 1.0);
                let axis = (rng.next_u64() % 6) as usize;
                for j in 0..len.min(cycles - k) {
                    let input = if kind == KINDS - 1 {
                        into_nearest(&scene, t.q(), &dir, &mut near)
                    } else {
                        segment_input(kind, j, &dir, gamma, axis)
                    };
                    let before = fk_tip(&model, t.q());
                    let out = t.cycle(&input, &mut gate);
                    total_cycles += 1;
                    let inside_now = out.clearance.needle_depth.is_some();
                    if inside && inside_now {
                        lock_cycles += 1;
                        let after = fk_tip(&model, &out.q);
                        let axis = |p: &kinematics::Pose| -> Vector3 {
                            p.rotation.matrix().column(2).into_owned()
                        };
                        let a0 = axis(&before);
                        let d = after.translation.vector - before.translation.vector;
                        let lateral = (d - a0 * d.dot(&a0)).norm();
                        let turned = axis(&after).angle(&a0);
                        max_lateral = max_lateral.max(lateral);
                        max_turned = max_turned.max(turned);
                        if lateral > LOCK_TOLERANCE || turned > LOCK_TOLERANCE {
                            lock_failures += 1;
                            if lock_failures <= 5 {
                                eprintln!(
                                    "{solver:?} stream {stream}: in the tissue the needle moved {lateral:e} m off its axis and turned {turned:e} rad"
                                );
                            }
                        }
                    }
                    inside = inside_now;
                    if !model.within_limits(&out.q) || gate.scene().check(&out.q, 0.002).is_err() {
                        failures += 1;
                        if failures <= 5 {
                            eprintln!(
                                "{solver:?} stream {stream}: commanded {:?} (outside the limits or colliding)",
                                out.q.as_slice()
                            );
                        }
                    }
                }
                k += len;
            }
            refusals += t.gate_refusals();
            if (stream + 1) % 10_000 == 0 && stream + 1 < n {
                eprintln!(
                    "{solver:?}: {} streams, {failures} failures, {refusals} gate refusals, {:.0} s",
                    stream + 1,
                    started.elapsed().as_secs_f64()
                );
            }
        }
        let s = started.elapsed().as_secs_f64();
        println!(
            "{solver:?}: {n} streams, {total_cycles} cycles, {failures} failures (limits or collision), {lock_failures} insertion-lock failures in {lock_cycles} cycles in the tissue (largest motion off the axis {max_lateral:.1e} m, turn {max_turned:.1e} rad in a cycle), {refusals} gate refusals, {s:.1} s ({:.1} us per cycle)",
            s * 1e6 / total_cycles.max(1) as f64
        );
        failed |= failures > 0 || lock_failures > 0;
    }
    if failed {
        std::process::exit(1);
    }
}
