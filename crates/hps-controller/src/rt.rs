//! The real-time loop thread: absolute-deadline sleeps on `CLOCK_MONOTONIC`
//! (`clock_nanosleep` with `TIMER_ABSTIME`, so wake-up errors never accumulate),
//! SCHED_FIFO + mlockall + CPU affinity when permitted, timing statistics, and the
//! exchange of snapshots with the network side through triple buffers (no locks the
//! loop could wait on).

use crate::N_AXES;
use crate::clock::{MockClock, MonotonicClock, Nanos};
use crate::config::{RtConfig, RtPolicy};
use crate::control::{Controller, CycleTiming};
use crate::hal::Board;
use crate::shared::{CommandSnapshot, LoopStatus, TbReader, TbWriter};
use protocol::{LATENESS_BIN_EDGES_NS, LoopTiming, N_HIST_BINS};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;

/// Errors of starting the loop.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// Real-time scheduling was required but not granted.
    #[error("real-time policy enforced but {what} failed: {source}")]
    NotPermitted {
        /// What failed (SCHED_FIFO, mlockall, affinity).
        what: &'static str,
        /// OS error.
        source: std::io::Error,
    },
    /// The thread could not be spawned.
    #[error("spawning the control thread: {0}")]
    Spawn(std::io::Error),
    /// The thread ended before reporting its start-up.
    #[error("control thread died during start-up")]
    Died,
}

/// Which real-time measures are in effect.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RtApplied {
    /// SCHED_FIFO granted.
    pub fifo: bool,
    /// Memory locked.
    pub mlock: bool,
    /// Pinned to the configured CPU.
    pub affinity: bool,
}

/// Width of the fine lateness histogram, ns.
const FINE_BIN_NS: u64 = 1_000;
/// Bins of the fine histogram (the last one is open-ended).
const FINE_BINS: usize = 5_000;

/// Loop timing statistics: period mean, lateness maximum and histogram, overruns.
pub struct TimingStats {
    period_ns: u64,
    cycles: u64,
    first_wake: Option<Nanos>,
    last_wake: Nanos,
    lateness_max: u64,
    compute_max: u64,
    overruns: u32,
    hist: [u32; N_HIST_BINS],
    fine: Box<[u32; FINE_BINS]>,
}

impl TimingStats {
    /// Empty statistics for a loop of period `period_ns`.
    pub fn new(period_ns: u64) -> Self {
        TimingStats {
            period_ns,
            cycles: 0,
            first_wake: None,
            last_wake: 0,
            lateness_max: 0,
            compute_max: 0,
            overruns: 0,
            hist: [0; N_HIST_BINS],
            fine: Box::new([0; FINE_BINS]),
        }
    }

    /// Records a wake-up at `wake` for `deadline`; returns (lateness, overrun).
    pub fn record_wake(&mut self, wake: Nanos, deadline: Nanos) -> (u64, bool) {
        let late = wake.saturating_sub(deadline);
        self.cycles += 1;
        if self.first_wake.is_none() {
            self.first_wake = Some(wake);
        }
        self.last_wake = wake;
        self.lateness_max = self.lateness_max.max(late);
        let bin = LATENESS_BIN_EDGES_NS
            .iter()
            .position(|&e| late < e as u64)
            .unwrap_or(N_HIST_BINS - 1);
        self.hist[bin] = self.hist[bin].saturating_add(1);
        let fine = ((late / FINE_BIN_NS) as usize).min(FINE_BINS - 1);
        self.fine[fine] = self.fine[fine].saturating_add(1);
        let overrun = late >= self.period_ns;
        if overrun {
            self.overruns = self.overruns.saturating_add(1);
        }
        (late, overrun)
    }

    /// Records the computation time of one cycle.
    pub fn record_compute(&mut self, ns: u64) {
        self.compute_max = self.compute_max.max(ns);
    }

    /// Mean period between wake-ups, ns.
    pub fn mean_period_ns(&self) -> f64 {
        match self.first_wake {
            Some(f) if self.cycles > 1 => (self.last_wake - f) as f64 / (self.cycles - 1) as f64,
            _ => 0.0,
        }
    }

    /// Lateness quantile `q` in (0, 1], ns (upper edge of the 1 us bin).
    pub fn lateness_quantile_ns(&self, q: f64) -> u64 {
        let need = (q * self.cycles as f64).ceil() as u64;
        let mut acc = 0u64;
        for (i, &c) in self.fine.iter().enumerate() {
            acc += c as u64;
            if acc >= need && need > 0 {
                // The last bin is open-ended: its quantile is the observed maximum.
                return if i == FINE_BINS - 1 {
                    self.lateness_max
                } else {
                    (i as u64 + 1) * FINE_BIN_NS
                };
            }
        }
        self.lateness_max
    }

    /// Largest lateness, ns.
    pub fn lateness_max_ns(&self) -> u64 {
        self.lateness_max
    }

    /// Overruns so far.
    pub fn overruns(&self) -> u32 {
        self.overruns
    }

    /// Cycles so far.
    pub fn cycles(&self) -> u64 {
        self.cycles
    }

    /// The wire form.
    pub fn snapshot(&self) -> LoopTiming {
        let sat = |v: u64| v.min(u32::MAX as u64) as u32;
        LoopTiming {
            cycles: self.cycles,
            overruns: self.overruns,
            period_mean_ns: sat(self.mean_period_ns() as u64),
            lateness_max_ns: sat(self.lateness_max),
            lateness_p99_ns: sat(self.lateness_quantile_ns(0.99)),
            compute_max_ns: sat(self.compute_max),
            histogram: self.hist,
        }
    }
}

fn os_err() -> std::io::Error {
    std::io::Error::last_os_error()
}

/// Applies SCHED_FIFO, mlockall and CPU affinity to the calling thread per `cfg`.
pub fn apply_rt(cfg: &RtConfig) -> Result<RtApplied, RtError> {
    let mut applied = RtApplied::default();
    if cfg.policy == RtPolicy::Off {
        return Ok(applied);
    }
    let enforce = cfg.policy == RtPolicy::Enforce;
    // SAFETY: plain syscalls on the calling thread with valid arguments.
    unsafe {
        if libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) == 0 {
            applied.mlock = true;
        } else if enforce {
            return Err(RtError::NotPermitted {
                what: "mlockall",
                source: os_err(),
            });
        }
        if let Some(cpu) = cfg.cpu {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            if libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
                applied.affinity = true;
            } else if enforce {
                return Err(RtError::NotPermitted {
                    what: "sched_setaffinity",
                    source: os_err(),
                });
            }
        }
        let param = libc::sched_param {
            sched_priority: cfg.priority,
        };
        if libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) == 0 {
            applied.fifo = true;
        } else if enforce {
            return Err(RtError::NotPermitted {
                what: "SCHED_FIFO",
                source: os_err(),
            });
        }
    }
    Ok(applied)
}

/// Sleeps until `deadline` on CLOCK_MONOTONIC (absolute; restarts after signals).
pub fn sleep_until(deadline: Nanos) {
    let ts = libc::timespec {
        tv_sec: (deadline / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline % 1_000_000_000) as _,
    };
    loop {
        // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let r = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                core::ptr::null_mut(),
            )
        };
        if r != libc::EINTR {
            break;
        }
    }
}

/// What the loop thread hands back when it ends.
pub struct LoopExit<B> {
    /// The board (drop it after the join to unmap the registers).
    pub board: B,
    /// Timing statistics of the whole run.
    pub stats: TimingStats,
    /// The last status.
    pub last: LoopStatus,
    /// Real-time measures that were in effect.
    pub rt: RtApplied,
}

/// A running control loop.
pub struct LoopHandle<B> {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<LoopExit<B>>>,
    ended: std::sync::Mutex<std::sync::mpsc::Receiver<LoopEnd>>,
    /// Real-time measures in effect.
    pub rt: RtApplied,
}

/// How the loop thread ended on its own.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LoopEnd {
    /// A panic in the cycle: PWM was cut and the disable mask applied in that cycle.
    Panicked,
}

impl<B> LoopHandle<B> {
    /// Waits up to `timeout` for the loop to end on its own (a panic); `None` while it
    /// runs. The daemon's main thread blocks here, so it learns of a crash at once.
    pub fn wait_end(&self, timeout: std::time::Duration) -> Option<LoopEnd> {
        let rx = self.ended.lock().unwrap_or_else(|p| p.into_inner());
        rx.recv_timeout(timeout).ok()
    }

    /// Stops the loop (it zeroes the PWM and applies the disable mask on its way out)
    /// and joins it.
    pub fn stop(mut self) -> Option<LoopExit<B>> {
        self.stop.store(true, Ordering::SeqCst);
        self.thread.take().and_then(|t| t.join().ok())
    }
}

impl<B> Drop for LoopHandle<B> {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts the control loop on its own thread.
///
/// With `plant_clock` (simulation), the loop advances that clock by exactly one period
/// per cycle before stepping: the simulated plant runs in lock-step with the control
/// cycles, so scheduling hiccups of the host machine do not disturb the simulated
/// physics (the controller's own time, used for timeouts and statistics, stays
/// CLOCK_MONOTONIC).
pub fn spawn_loop<B: Board + Send + 'static>(
    mut board: B,
    mut ctl: Controller,
    cfg: RtConfig,
    mut commands: TbReader<CommandSnapshot>,
    mut status: TbWriter<LoopStatus>,
    plant_clock: Option<MockClock>,
) -> Result<LoopHandle<B>, RtError> {
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    // Readers see a running, Disabled controller from the start (not the empty default).
    status.publish(ctl.status());
    let (tx, rx) = std::sync::mpsc::channel::<Result<RtApplied, RtError>>();
    let (end_tx, end_rx) = std::sync::mpsc::channel::<LoopEnd>();
    let thread = std::thread::Builder::new()
        .name("hps-rt".into())
        .spawn(move || {
            let rt = match apply_rt(&cfg) {
                Ok(a) => {
                    let _ = tx.send(Ok(a));
                    a
                }
                Err(e) => {
                    let _ = tx.send(Err(e));
                    let _ = board.write_pwm(&[0; N_AXES]);
                    let _ = board.set_disabled(true);
                    return LoopExit {
                        board,
                        stats: TimingStats::new(1),
                        last: LoopStatus::default(),
                        rt: RtApplied::default(),
                    };
                }
            };
            let period = cfg.period_us as u64 * 1_000;
            let mut stats = TimingStats::new(period);
            let mut next = MonotonicClock::read() + period;
            while !stop2.load(Ordering::Relaxed) {
                sleep_until(next);
                let wake = MonotonicClock::read();
                let (lateness_ns, overrun) = stats.record_wake(wake, next);
                if let Some(c) = &plant_clock {
                    c.advance(period);
                }
                let cmd = *commands.read();
                let timing = CycleTiming {
                    lateness_ns,
                    overrun,
                    stats: stats.snapshot(),
                };
                let stepped = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    *ctl.step(&mut board, wake, &cmd, &timing)
                }));
                let out = match stepped {
                    Ok(out) => out,
                    Err(_) => {
                        // A bug in the cycle: outputs off in this same cycle, then stop
                        // and tell the main thread (the daemon exits non-zero).
                        let _ = board.write_pwm(&[0; N_AXES]);
                        let _ = board.set_disabled(true);
                        let mut last = *ctl.status();
                        last.running = false;
                        last.status.outputs_enabled = false;
                        last.status.pwm = [0; N_AXES];
                        status.publish(&last);
                        let _ = end_tx.send(LoopEnd::Panicked);
                        return LoopExit {
                            board,
                            stats,
                            last,
                            rt,
                        };
                    }
                };
                status.publish(&out);
                stats.record_compute(MonotonicClock::read().saturating_sub(wake));
                next += period;
                if wake > next {
                    // Missed whole periods: resynchronise instead of bursting to catch up.
                    next = wake + period;
                }
            }
            // Shutdown: PWM zero and disable mask before anything else goes away.
            let _ = board.write_pwm(&[0; N_AXES]);
            let _ = board.set_disabled(true);
            ctl.shut_down();
            let mut last = *ctl.status();
            last.running = false;
            last.status.outputs_enabled = false;
            last.status.pwm = [0; N_AXES];
            status.publish(&last);
            LoopExit {
                board,
                stats,
                last,
                rt,
            }
        })
        .map_err(RtError::Spawn)?;
    match rx.recv() {
        Ok(Ok(rt)) => Ok(LoopHandle {
            stop,
            thread: Some(thread),
            ended: std::sync::Mutex::new(end_rx),
            rt,
        }),
        Ok(Err(e)) => {
            let _ = thread.join();
            Err(e)
        }
        Err(_) => Err(RtError::Died),
    }
}
