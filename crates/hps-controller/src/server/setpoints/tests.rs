use super::*;
use crate::server::tests::board;

/// `target` with axis 0 moved by `d` counts.
fn setpoint(target: &[i64; N_AXES], d: i64, seq: u32) -> Setpoints {
    let mut values = target.map(|v| v as f64);
    values[0] += d as f64;
    Setpoints {
        seq,
        host_time_ns: 0,
        units: Units::Counts,
        axis_mask: 0x7F,
        values,
    }
}

/// Offers `sp` as the session does: checked against the loop's latest status, recorded
/// when accepted.
fn offer(b: &ServerShared, sp: &Setpoints) -> Result<(), NackCode> {
    let full = b.check_setpoint(sp, &b.status())?;
    b.accept_setpoint(sp, full);
    Ok(())
}

/// After a late cycle the host sends its catch-up setpoints back to back, one period of
/// motion each; the second arrives before the loop took the first (its status still
/// reads Enabled, holding the arm position). It is one step from the first, not two
/// from the hold target, and is accepted; a jump is still refused.
#[test]
fn back_to_back_setpoints_at_arming_are_judged_from_the_last_accepted_one() {
    let (b, _st_w, st) = board();
    let hold = st.status.target;
    assert_eq!(offer(&b, &setpoint(&hold, 8, 1)), Ok(()));
    assert_eq!(offer(&b, &setpoint(&hold, 16, 2)), Ok(()));
    assert_eq!(offer(&b, &setpoint(&hold, 24, 3)), Ok(()));
    assert_eq!(
        offer(&b, &setpoint(&hold, 24 + 30, 4)),
        Err(NackCode::StepLimit),
        "three periods of motion at once"
    );
}

/// When the loop re-seeds its targets (arm, disarm, fault reset, homing, a new lease),
/// the reference is its new target again, not the setpoint accepted before.
#[test]
fn a_reset_reference_starts_again_from_the_loop_target() {
    let (b, mut st_w, mut st) = board();
    let hold = st.status.target;
    assert_eq!(offer(&b, &setpoint(&hold, 8, 1)), Ok(()));
    // Re-armed 1000 counts further on: the loop holds there.
    st.status.target[0] += 1000;
    st_w.publish(&st);
    let moved = st.status.target;
    assert_eq!(
        offer(&b, &setpoint(&moved, 8, 2)),
        Err(NackCode::StepLimit),
        "judged from the stale setpoint"
    );
    b.reset_step_reference();
    assert_eq!(offer(&b, &setpoint(&moved, 8, 3)), Ok(()));
    assert_eq!(offer(&b, &setpoint(&moved, 16, 4)), Ok(()));
}

/// The loop held its targets at their stopping point after the commander went silent:
/// the next setpoint is one step from the held target, not from the last setpoint
/// accepted before the silence (which let the target jump by the distance the hold saved
/// plus a step).
#[test]
fn after_a_hold_the_step_is_measured_from_the_held_target() {
    let (b, mut st_w, mut st) = board();
    let start = st.status.target;
    // The first setpoint may be up to 40 periods of motion away (400 counts).
    assert_eq!(offer(&b, &setpoint(&start, 300, 1)), Ok(()));
    // The host went silent for more than 40 periods; the loop stopped at 100 and holds.
    std::thread::sleep(std::time::Duration::from_millis(110));
    st.status.target[0] = start[0] + 100;
    st.holding = true;
    st_w.publish(&st);
    // 350 from the last accepted setpoint, 550 from the held target: refused.
    assert_eq!(
        offer(&b, &setpoint(&start, 650, 2)),
        Err(NackCode::StepLimit),
        "judged from the held target"
    );
    // 350 from the held target: accepted.
    assert_eq!(offer(&b, &setpoint(&start, 450, 3)), Ok(()));
}

/// Two masked setpoints before the loop's next cycle (axis 0, then axis 1): the loop is
/// handed the merged target of both, on every enabled axis, the one whose joint limits
/// the server checked; not the second alone.
#[test]
fn masked_setpoints_merge_into_the_one_target_the_loop_takes() {
    let (b, _st_w, st) = board();
    let start = st.status.target;
    let mut first = setpoint(&start, 8, 1);
    first.axis_mask = 0b01;
    let mut second = setpoint(&start, 0, 2);
    second.axis_mask = 0b10;
    second.values[1] += 8.0;
    assert_eq!(offer(&b, &first), Ok(()));
    assert_eq!(offer(&b, &second), Ok(()));
    let snap = b.commands().snap;
    assert_eq!(snap.target_mask, 0x7F);
    assert_eq!(
        snap.targets[0],
        start[0] + 8,
        "the first setpoint's axis is kept"
    );
    assert_eq!(snap.targets[1], start[1] + 8);
    assert_eq!(&snap.targets[2..N_JOINTS], &start[2..N_JOINTS]);
}
