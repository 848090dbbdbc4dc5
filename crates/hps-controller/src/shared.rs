//! Lock-free exchange between the real-time loop and the network threads.
//!
//! A [`triple_buffer`] passes the latest copy of a fixed-size snapshot from one writer to
//! one reader; neither side ever waits (wait-free: one atomic swap per publish / read).
//! The loop reads [`CommandSnapshot`]s and publishes [`LoopStatus`]; the network side
//! serialises its own writers/readers behind its own mutexes, which the loop never
//! touches.

use crate::N_AXES;
use protocol::{NackCode, ParamRef};
use std::cell::UnsafeCell;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};

const DIRTY: u8 = 0b100;

struct Shared<T> {
    bufs: [UnsafeCell<T>; 3],
    /// Index of the middle buffer | DIRTY when it holds a value the reader has not taken.
    middle: AtomicU8,
}

// SAFETY: each buffer is accessed by at most one side at a time: the writer owns `back`,
// the reader owns `front`, and ownership of `middle` changes hands only through the
// atomic swap (AcqRel), which also orders the data accesses.
unsafe impl<T: Send> Sync for Shared<T> {}

/// Writing end of a triple buffer.
pub struct TbWriter<T> {
    shared: Arc<Shared<T>>,
    back: u8,
}

/// Reading end of a triple buffer.
pub struct TbReader<T> {
    shared: Arc<Shared<T>>,
    front: u8,
}

/// A triple buffer holding `init` on both ends.
pub fn triple_buffer<T: Copy + Send>(init: T) -> (TbWriter<T>, TbReader<T>) {
    let shared = Arc::new(Shared {
        bufs: [
            UnsafeCell::new(init),
            UnsafeCell::new(init),
            UnsafeCell::new(init),
        ],
        middle: AtomicU8::new(1),
    });
    (
        TbWriter {
            shared: shared.clone(),
            back: 2,
        },
        TbReader { shared, front: 0 },
    )
}

impl<T: Copy + Send> TbWriter<T> {
    /// Publishes a new value (never waits).
    pub fn publish(&mut self, value: &T) {
        // SAFETY: `back` is owned exclusively by this writer (see the Sync impl).
        unsafe { *self.shared.bufs[self.back as usize].get() = *value };
        let prev = self.shared.middle.swap(self.back | DIRTY, Ordering::AcqRel);
        self.back = prev & 0b11;
    }
}

impl<T: Copy + Send> TbReader<T> {
    /// The latest published value (never waits).
    pub fn read(&mut self) -> &T {
        if self.shared.middle.load(Ordering::Relaxed) & DIRTY != 0 {
            let prev = self.shared.middle.swap(self.front, Ordering::AcqRel);
            self.front = prev & 0b11;
        }
        // SAFETY: `front` is owned exclusively by this reader.
        unsafe { &*self.shared.bufs[self.front as usize].get() }
    }
}

/// A request that changes state, posted by the commander's session.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Action {
    /// Nothing.
    None,
    /// Disabled -> Enabled.
    Arm,
    /// -> Disabled.
    Disarm,
    /// Fault -> Disabled.
    ResetFault,
    /// -> Homing on the masked axes.
    Home(u8),
    /// Read a parameter.
    GetParam(ParamRef),
    /// Write a parameter.
    SetParam(ParamRef, f64),
}

/// Everything the network side tells the loop, as one fixed-size value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CommandSnapshot {
    /// A commander holds the lease.
    pub lease_active: bool,
    /// Incremented on every valid command or heartbeat of the commander.
    pub alive: u32,
    /// Incremented with every new set of targets.
    pub setpoint_seq: u32,
    /// The host's setpoint sequence number of `targets`.
    pub host_setpoint_seq: u32,
    /// Targets, counts.
    pub targets: [i64; N_AXES],
    /// Axes of `targets` that are commanded.
    pub target_mask: u8,
    /// Incremented with every new action.
    pub action_seq: u32,
    /// The latest action.
    pub action: Action,
}

impl Default for CommandSnapshot {
    fn default() -> Self {
        CommandSnapshot {
            lease_active: false,
            alive: 0,
            setpoint_seq: 0,
            host_setpoint_seq: 0,
            targets: [0; N_AXES],
            target_mask: 0,
            action_seq: 0,
            action: Action::None,
        }
    }
}

/// Outcome of an action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionResult {
    /// Done.
    Ok,
    /// Refused.
    Refused(NackCode),
}

/// What the loop publishes every cycle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopStatus {
    /// The wire status.
    pub status: protocol::Status,
    /// `action_seq` of the last action processed.
    pub action_ack: u32,
    /// Its outcome.
    pub action_result: ActionResult,
    /// Parameter value after a GetParam/SetParam.
    pub param_value: f64,
    /// Parameter value before the last SetParam (for the change log).
    pub param_old: f64,
    /// Soft limits in force, counts (the server checks setpoints against them).
    pub soft_min: [f64; N_AXES],
    /// Upper soft limits, counts.
    pub soft_max: [f64; N_AXES],
    /// Velocity limits in force, counts/s (the server's step limit derives from them).
    pub velocity_limit: [f64; N_AXES],
    /// The loop is running (false after shutdown).
    pub running: bool,
    /// The loop holds its targets at their stopping points (the commander went silent or
    /// lost its lease): the next setpoint's step is measured from these targets.
    pub holding: bool,
}

impl Default for LoopStatus {
    fn default() -> Self {
        LoopStatus {
            status: protocol::Status::default(),
            action_ack: 0,
            action_result: ActionResult::Ok,
            param_value: 0.0,
            param_old: 0.0,
            holding: false,
            velocity_limit: [0.0; N_AXES],
            soft_min: [0.0; N_AXES],
            soft_max: [0.0; N_AXES],
            running: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reader_sees_latest_value_across_threads() {
        let (mut w, mut r) = triple_buffer([0u64; 16]);
        let t = std::thread::spawn(move || {
            for k in 1..=20_000u64 {
                w.publish(&[k; 16]);
            }
        });
        let mut last = 0;
        loop {
            let v = *r.read();
            assert!(v.iter().all(|&x| x == v[0]), "torn read {v:?}");
            assert!(v[0] >= last, "went backwards");
            last = v[0];
            if last == 20_000 {
                break;
            }
        }
        t.join().expect("writer");
    }
}
