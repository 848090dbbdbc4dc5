//! Injected time. Control code never reads the wall clock itself: it receives the time
//! of the cycle, and the mock plant advances with the [`MockClock`], so tests run
//! thousands of cycles in simulated time without sleeping.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// Nanoseconds since an arbitrary epoch (monotonic).
pub type Nanos = u64;

/// A monotonic time source.
pub trait Clock: Send + Sync {
    /// Current time, ns.
    fn now_ns(&self) -> Nanos;
}

/// `CLOCK_MONOTONIC`.
#[derive(Clone, Copy, Debug, Default)]
pub struct MonotonicClock;

impl MonotonicClock {
    /// Reads `CLOCK_MONOTONIC` directly (also used by the RT loop's absolute sleeps).
    pub fn read() -> Nanos {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime writes into the valid timespec we pass.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    }
}

impl Clock for MonotonicClock {
    fn now_ns(&self) -> Nanos {
        Self::read()
    }
}

/// A clock that only moves when told to; clones share the same time.
#[derive(Clone, Debug, Default)]
pub struct MockClock(Arc<AtomicU64>);

impl MockClock {
    /// A clock at `t` ns.
    pub fn new(t: Nanos) -> Self {
        MockClock(Arc::new(AtomicU64::new(t)))
    }
    /// Moves time forward by `dt` ns.
    pub fn advance(&self, dt: Nanos) {
        self.0.fetch_add(dt, Ordering::SeqCst);
    }
    /// Sets the time (must not go backwards for the plant to integrate).
    pub fn set(&self, t: Nanos) {
        self.0.store(t, Ordering::SeqCst);
    }
}

impl Clock for MockClock {
    fn now_ns(&self) -> Nanos {
        self.0.load(Ordering::SeqCst)
    }
}

impl<C: Clock + ?Sized> Clock for Arc<C> {
    fn now_ns(&self) -> Nanos {
        (**self).now_ns()
    }
}
