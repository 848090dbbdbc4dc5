//! The board's own setpoint checks: conversion of joint-unit setpoints to counts, then
//! soft limits, the step limit and the joint limits of the kinematic model.

use super::ServerShared;
use crate::N_AXES;
use crate::joints::JointBox;
use crate::shared::LoopStatus;
use kinematics::{JointVector, N_JOINTS, RobotModel, mixing};
use protocol::{NackCode, Setpoints, State, Units};
use std::time::Instant;

/// The board's joint-space limits, from its kinematic model and configuration.
#[derive(Clone, Copy, Debug)]
pub struct SetpointLimits {
    /// The joint limits, widened by the rounding tolerance.
    pub joints: JointBox,
    /// Setpoint period the step limit assumes, s.
    pub setpoint_period_s: f64,
    /// Factor on velocity limit x period for the largest step.
    pub step_margin: f64,
}

impl SetpointLimits {
    /// Limits of `model`, with a tolerance of one count per motor (the rounding of a
    /// joint target to counts can move it that far beyond the limit).
    pub fn new(model: &RobotModel, setpoint_period_s: f64, step_margin: f64) -> Self {
        let m = model.mixing();
        let joints = JointBox::new(model, |j| {
            (0..N_JOINTS)
                .map(|i| m[(j, i)].abs() * model.params().drives[i].rad_per_count())
                .sum()
        });
        SetpointLimits {
            joints,
            setpoint_period_s,
            step_margin,
        }
    }
}

/// The step limit grows with the time since the last accepted setpoint up to this many
/// setpoint periods (a host that stalled for a few cycles catches up; a target far away
/// is still refused).
const MAX_CATCH_UP: f64 = 40.0;

impl ServerShared {
    fn convert(&self, sp: &Setpoints) -> Result<[i64; N_AXES], NackCode> {
        let mut counts = [0i64; N_AXES];
        match sp.units {
            Units::Counts => {
                for (c, v) in counts.iter_mut().zip(sp.values.iter()) {
                    *c = v.round() as i64;
                }
            }
            Units::Joint => {
                let q = JointVector::from_fn(|i, _| sp.values[i]);
                let m = mixing::counts_from_joints(&self.model, &q)
                    .map_err(|_| NackCode::OutOfRange)?;
                counts[..m.len()].copy_from_slice(&m);
                counts[N_AXES - 1] = sp.values[N_AXES - 1].round() as i64;
            }
        }
        Ok(counts)
    }

    /// Checks a setpoint against every limit the board owns; returns the full target
    /// (unmasked axes keep their reference) or the reason to refuse it.
    pub(super) fn check_setpoint(
        &self,
        sp: &Setpoints,
        st: &LoopStatus,
    ) -> Result<[i64; N_AXES], NackCode> {
        if !matches!(st.status.state, State::Enabled | State::Active) {
            return Err(NackCode::InvalidState);
        }
        let counts = self.convert(sp)?;
        // The reference is the last setpoint accepted since the loop was enabled, even
        // while the loop's status still reads Enabled: the loop takes a setpoint on its
        // next cycle, so a second one that arrives before (a host catching up after a
        // late cycle, or a link sending queued setpoints back to back) is one step from
        // the first, not two from the loop's hold target.
        // While the loop holds (its commander went silent), the reference is the target
        // it holds, its stopping point: a hold never enlarges the next step. A setpoint
        // accepted in the last two periods (the loop has not taken it yet) stays the
        // reference of a burst that resumes the motion.
        let (reference, since) = {
            let c = self.commands();
            let recent = c
                .last_accept
                .is_some_and(|t| t.elapsed().as_secs_f64() < 2.0 * self.limits.setpoint_period_s);
            if st.holding && !recent {
                (st.status.target, None)
            } else {
                (
                    c.last_target.unwrap_or(st.status.target),
                    c.last_accept.map(|t| t.elapsed().as_secs_f64()),
                )
            }
        };
        // A host that stalled may catch up, up to MAX_CATCH_UP periods' worth of motion.
        let period = self.limits.setpoint_period_s;
        let dt = since
            .unwrap_or(f64::INFINITY)
            .clamp(period, MAX_CATCH_UP * period);
        let mut full = reference;
        for i in 0..N_AXES {
            let commanded = sp.axis_mask & (1 << i) != 0 && self.enabled_mask & (1 << i) != 0;
            if !commanded {
                continue;
            }
            let c = counts[i];
            if !(st.soft_min[i]..=st.soft_max[i]).contains(&(c as f64)) {
                return Err(NackCode::OutOfRange);
            }
            let step = (st.velocity_limit[i] * dt * self.limits.step_margin).max(1.0);
            if (c - reference[i]).abs() as f64 > step {
                return Err(NackCode::StepLimit);
            }
            if self.require_homing && st.status.homed_mask & (1 << i) == 0 {
                return Err(NackCode::NotHomed);
            }
            full[i] = c;
        }
        // Joint limits after the mixing inverse. A joint already beyond its limit (the
        // robot powered up there) may only move back towards the range.
        let (beyond, beyond_ref) = (
            self.limits.joints.beyond(&full),
            self.limits.joints.beyond(&reference),
        );
        if (0..N_JOINTS).any(|j| beyond[j] > 0.0 && beyond[j] > beyond_ref[j]) {
            return Err(NackCode::JointLimit);
        }
        Ok(full)
    }

    /// Records an accepted setpoint (`full`, from [`Self::check_setpoint`]): the reference
    /// of the next step and the targets the loop takes on its next cycle. The loop takes
    /// the whole merged target (every enabled axis), the one the joint limits were checked
    /// on: two masked setpoints between two loop cycles cannot leave the loop with a
    /// target nobody checked.
    pub(super) fn accept_setpoint(&self, sp: &Setpoints, full: [i64; N_AXES]) {
        let mut g = self.commands();
        let c = &mut *g;
        c.last_target = Some(full);
        c.last_accept = Some(Instant::now());
        c.snap.targets = full;
        c.snap.target_mask = self.enabled_mask;
        c.snap.host_setpoint_seq = sp.seq;
        c.snap.setpoint_seq = c.snap.setpoint_seq.wrapping_add(1);
        c.snap.alive = c.snap.alive.wrapping_add(1);
        c.writer.publish(&c.snap);
    }

    /// Forgets the step limit's reference: the next setpoint is judged against the
    /// loop's own target (after the loop re-seeded its targets: arm, disarm, fault reset,
    /// homing, a new lease).
    pub(super) fn reset_step_reference(&self) {
        let mut c = self.commands();
        c.last_target = None;
        c.last_accept = None;
    }
}

#[cfg(test)]
mod tests;
