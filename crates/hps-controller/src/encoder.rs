//! Extension of the FPGA's 32-bit counters to 64-bit positions, and detection of the
//! watchdog's counter reset.
//!
//! Each cycle adds the wrapping difference of the raw counter to the position, so the
//! 32-bit wrap is invisible. When all motor counters read exactly zero at once while
//! at least one of them was farther from zero than it can move in one cycle, the FPGA
//! watchdog (or the e-stop) has zeroed them: the step to zero is discarded and the
//! positions are preserved (the caller reports it and may mark the axes un-homed).

use crate::N_AXES;

/// What the tracker saw this cycle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EncoderEvent {
    /// Normal counting.
    None,
    /// All counters were zeroed by the FPGA; positions preserved.
    CounterReset,
    /// An axis moved more than its jump limit in one cycle.
    Jump {
        /// Axis.
        axis: usize,
        /// Change of the counter, counts.
        delta: i64,
    },
}

/// Counter extension state.
#[derive(Clone, Copy, Debug, Default)]
pub struct EncoderTracker {
    last_raw: [i32; N_AXES],
    position: [i64; N_AXES],
    initialized: bool,
}

impl EncoderTracker {
    /// Positions, counts.
    pub fn position(&self) -> &[i64; N_AXES] {
        &self.position
    }

    /// Shifts axis `i` by `delta` counts (homing re-references an axis).
    pub fn shift(&mut self, i: usize, delta: i64) {
        self.position[i] += delta;
    }

    /// Processes one raw sample. `jump_limit[i]` is the largest plausible change since
    /// the previous sample (scaled by the caller for late cycles); `reset_limit[i]` the
    /// largest plausible change in one nominal cycle. Only axes in `mask` are checked
    /// for jumps.
    pub fn update(
        &mut self,
        raw: &[i32; N_AXES],
        jump_limit: &[i64; N_AXES],
        reset_limit: &[i64; N_AXES],
        mask: u8,
        expect_reset: bool,
    ) -> EncoderEvent {
        if !self.initialized {
            self.last_raw = *raw;
            self.position = raw.map(|r| r as i64);
            self.initialized = true;
            return EncoderEvent::None;
        }
        let all_zero = raw.iter().all(|&r| r == 0);
        // All counters at exactly zero while one of them could not have got there in one
        // cycle is the FPGA's reset, not motion (axes that all arrive at zero together,
        // e.g. a synchronous return to zero, are motion). When the caller knows a reset
        // is likely (e-stop input active, or no heartbeat for the watchdog period), any
        // step of all non-zero counters to zero is taken as the reset.
        let was_far = (0..N_AXES).any(|i| (self.last_raw[i] as i64).abs() > reset_limit[i]);
        let was_nonzero = self.last_raw.iter().any(|&r| r != 0);
        if all_zero && (was_far || expect_reset && was_nonzero) {
            self.last_raw = *raw;
            return EncoderEvent::CounterReset;
        }
        let mut event = EncoderEvent::None;
        for i in 0..N_AXES {
            let delta = raw[i].wrapping_sub(self.last_raw[i]) as i64;
            self.position[i] += delta;
            if mask & (1 << i) != 0 && delta.abs() > jump_limit[i] && event == EncoderEvent::None {
                event = EncoderEvent::Jump { axis: i, delta };
            }
        }
        self.last_raw = *raw;
        event
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIM: [i64; N_AXES] = [2000; N_AXES];

    #[test]
    fn wraps_32_bit_counters_into_64_bit_positions() {
        let mut t = EncoderTracker::default();
        let mut raw = [i32::MAX - 500; N_AXES];
        t.update(&raw, &LIM, &LIM, 0xFF, false);
        for _ in 0..3 {
            raw = raw.map(|r| r.wrapping_add(1000));
            assert_eq!(t.update(&raw, &LIM, &LIM, 0xFF, false), EncoderEvent::None);
        }
        assert_eq!(t.position()[0], i32::MAX as i64 - 500 + 3000);
    }

    #[test]
    fn counter_reset_preserves_positions() {
        let mut t = EncoderTracker::default();
        t.update(&[0; N_AXES], &LIM, &LIM, 0xFF, false);
        let mut raw = [0i32; N_AXES];
        for k in 1..=100 {
            raw = [k * 100, -k * 50, 0, 0, 0, 0, 0, 0];
            t.update(&raw, &LIM, &LIM, 0xFF, false);
        }
        let before = *t.position();
        assert_eq!(
            t.update(&[0; N_AXES], &LIM, &LIM, 0xFF, false),
            EncoderEvent::CounterReset
        );
        assert_eq!(*t.position(), before);
        // Counting resumes from zero on top of the preserved positions.
        t.update(&[10, 0, 0, 0, 0, 0, 0, 0], &LIM, &LIM, 0xFF, false);
        assert_eq!(t.position()[0], before[0] + 10);
        let _ = raw;
    }

    #[test]
    fn expected_reset_near_zero_preserves_positions() {
        let mut t = EncoderTracker::default();
        t.update(&[0; N_AXES], &LIM, &LIM, 0xFF, false);
        t.update(&[300, -200, 0, 0, 0, 0, 0, 0], &LIM, &LIM, 0xFF, false);
        // Without a hint this is indistinguishable from motion...
        let mut u = t;
        assert_eq!(
            u.update(&[0; N_AXES], &LIM, &LIM, 0xFF, false),
            EncoderEvent::None
        );
        // ...with the e-stop active (the FPGA zeroes the counters) it is the reset.
        assert_eq!(
            t.update(&[0; N_AXES], &LIM, &LIM, 0xFF, true),
            EncoderEvent::CounterReset
        );
        assert_eq!(t.position()[..2], [300, -200]);
        // Held at zero while the e-stop stays pressed: no further events, no drift.
        assert_eq!(
            t.update(&[0; N_AXES], &LIM, &LIM, 0xFF, true),
            EncoderEvent::None
        );
        assert_eq!(t.position()[..2], [300, -200]);
    }

    #[test]
    fn axes_arriving_at_zero_together_are_not_a_reset() {
        let mut t = EncoderTracker::default();
        t.update(&[20_000; N_AXES], &LIM, &LIM, 0xFF, false);
        for c in (0..=20_000).rev().step_by(250) {
            assert_eq!(
                t.update(&[c; N_AXES], &LIM, &LIM, 0xFF, false),
                EncoderEvent::None
            );
        }
        assert_eq!(*t.position(), [0; N_AXES], "all arrived at zero by motion");
    }

    #[test]
    fn small_motion_through_zero_is_not_a_reset_but_a_big_step_is_a_jump() {
        let mut t = EncoderTracker::default();
        t.update(&[0; N_AXES], &LIM, &LIM, 0xFF, false);
        t.update(&[5, 0, 0, 0, 0, 0, 0, 0], &LIM, &LIM, 0xFF, false);
        assert_eq!(
            t.update(&[0; N_AXES], &LIM, &LIM, 0xFF, false),
            EncoderEvent::None
        );
        assert_eq!(t.position()[0], 0);
        let ev = t.update(&[0, 0, 9000, 0, 0, 0, 0, 0], &LIM, &LIM, 0xFF, false);
        assert_eq!(
            ev,
            EncoderEvent::Jump {
                axis: 2,
                delta: 9000
            }
        );
        // Axes outside the mask are not checked.
        assert_eq!(
            t.update(&[0, 0, 9000, 0, 0, 0, 0, 50_000], &LIM, &LIM, 0x7F, false),
            EncoderEvent::None
        );
    }
}
