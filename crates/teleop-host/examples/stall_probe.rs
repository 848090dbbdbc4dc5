//! Measures how long this machine stalls a thread that never sleeps: reads the monotonic
//! clock in a tight loop for a while and counts the gaps between two reads. Whatever the
//! loop computes, a stall of the machine lands in its cycle's compute time; run this next
//! to the live demo's `/loop/timing` to tell the two apart (docs/BENCHMARKS.md).
//!
//! ```text
//! cargo run --release -p teleop-host --example stall_probe -- [seconds]
//! ```

use std::time::{Duration, Instant};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let secs: f64 = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(20.0);
    if !(secs > 0.0 && secs.is_finite()) {
        return Err(
            format!("the duration must be a positive number of seconds, not {secs}").into(),
        );
    }
    let limits_us = [50u64, 100, 250, 500, 1000];
    let mut over = [0u64; 5];
    let mut worst = Duration::ZERO;
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(secs);
    let mut last = start;
    loop {
        let now = Instant::now();
        let gap = now - last;
        last = now;
        worst = worst.max(gap);
        for (n, l) in over.iter_mut().zip(limits_us) {
            if gap > Duration::from_micros(l) {
                *n += 1;
            }
        }
        if now >= end {
            break;
        }
    }
    let counts: Vec<String> = limits_us
        .iter()
        .zip(over)
        .map(|(l, n)| format!("over {l} us: {n}"))
        .collect();
    println!(
        "{secs} s spinning: {}; longest {:.0} us",
        counts.join(", "),
        worst.as_secs_f64() * 1e6
    );
    Ok(())
}
