//! Success rate, iterations and time of the full IK solve from random seeds on random
//! reachable targets (targets are FK of random in-limit configurations; the seeds are
//! independent of them).
//!
//! ```text
//! cargo run --release -p kinematics --example ik_stats -- [N]
//! ```

use kinematics::ik::{self, IkError, SolveOptions, Target, TaskFrame};
use kinematics::rng::SplitMix64;
use kinematics::{RobotModel, fk_tip};
use std::time::Instant;

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(10_000);
    let m = RobotModel::paper();
    let opts = SolveOptions::default();
    for task in ["needle", "pose"] {
        let mut rng = SplitMix64::new(7);
        let (mut ok, mut iters, mut restarts) = (0usize, 0u64, 0u64);
        let (mut not_conv, mut limit, mut singular) = (0, 0, 0);
        let t0 = Instant::now();
        for _ in 0..n {
            let answer = m.random_config(&mut rng);
            let seed = m.random_config(&mut rng);
            let tip = fk_tip(&m, &answer);
            let t = if task == "needle" {
                Target::Needle {
                    tip: tip.translation.vector,
                    axis: tip.rotation.matrix().column(2).into_owned(),
                }
            } else {
                Target::Pose {
                    frame: TaskFrame::Tip,
                    pose: tip,
                }
            };
            match ik::solve(&m, &seed, &t, &opts) {
                Ok(s) => {
                    ok += 1;
                    iters += s.iterations as u64;
                    restarts += s.restarts as u64;
                }
                Err(IkError::NotConverged { .. }) => not_conv += 1,
                Err(IkError::JointLimit { .. }) => limit += 1,
                Err(IkError::Singular { .. }) => singular += 1,
                Err(e) => panic!("{e}"),
            }
        }
        let dt = t0.elapsed().as_secs_f64();
        println!(
            "{task:6}: success {:.3} % of {n}, mean {:.1} us per solve, mean iterations {:.1}, mean restarts {:.2}; failures: not converged {not_conv}, joint limit {limit}, singular {singular}",
            100.0 * ok as f64 / n as f64,
            dt / n as f64 * 1e6,
            iters as f64 / ok.max(1) as f64,
            restarts as f64 / ok.max(1) as f64
        );
    }
}
