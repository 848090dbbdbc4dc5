use super::*;
use crate::config::ServerConfig;
use crate::server::ServerSetup;
use crate::shared::{CommandSnapshot, TbWriter, triple_buffer};
use std::sync::Arc;

/// Setpoint period of the board, s.
const PERIOD: f64 = 0.0025;
/// Velocity limit of every axis, counts/s: with a step margin of 1, at most 10 counts a
/// period.
const VELOCITY: f64 = 4000.0;

/// A board whose loop is Enabled and holds `target` (the joints' mid-range).
fn board() -> (Arc<ServerShared>, TbWriter<LoopStatus>, LoopStatus) {
    board_with(ServerConfig::default())
}

/// [`board`] with server configuration `cfg`.
fn board_with(cfg: ServerConfig) -> (Arc<ServerShared>, TbWriter<LoopStatus>, LoopStatus) {
    let model = RobotModel::paper();
    let mid = (model.lower_limits() + model.upper_limits()) / 2.0;
    let c = mixing::counts_from_joints(&model, &mid).expect("mid-range counts");
    let mut st = LoopStatus {
        running: true,
        soft_min: [-1e12; N_AXES],
        soft_max: [1e12; N_AXES],
        velocity_limit: [VELOCITY; N_AXES],
        ..LoopStatus::default()
    };
    st.status.state = State::Enabled;
    st.status.target[..N_JOINTS].copy_from_slice(&c);
    let (cmd_w, _cmd_r) = triple_buffer(CommandSnapshot::default());
    let (mut st_w, st_r) = triple_buffer(st);
    st_w.publish(&st);
    let shared = ServerShared::new(
        ServerSetup {
            cfg,
            key: vec![0; 32],
            model,
            enabled_mask: 0x7F,
            require_homing: false,
            comm_timeout: std::time::Duration::from_millis(100),
            setpoint_period_s: PERIOD,
            step_margin: 1.0,
        },
        cmd_w,
        st_r,
    );
    (shared, st_w, st)
}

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

/// A key holder reconnecting as an observer thousands of times (measured: 947 log lines a
/// second): the first event of each kind per peer and second is logged in full, the rest
/// are counted into one summary line per second; a new second logs the first again.
#[test]
fn a_key_holders_events_are_rate_limited_and_summarised() {
    let (b, _st_w, _st) = board();
    let ip: std::net::IpAddr = [127, 0, 0, 1].into();
    for _ in 0..2940 {
        b.event(ip, "authenticated as Observer", format_args!("reconnect"));
    }
    // A change of a safety limit in the same second is a kind of its own: logged.
    b.event(ip, "SetParam SoftMax", format_args!("axis 0"));
    let c = &b.counters;
    assert_eq!(
        c.events_logged.load(std::sync::atomic::Ordering::Relaxed),
        2
    );
    assert_eq!(
        c.events_summarised
            .load(std::sync::atomic::Ordering::Relaxed),
        2939
    );
    b.flush_logs();
    b.event(ip, "authenticated as Observer", format_args!("reconnect"));
    assert_eq!(
        c.events_logged.load(std::sync::atomic::Ordering::Relaxed),
        3
    );
}

/// Four keyless addresses each holding a handshake that sent its Hello fill the pool
/// (measured: 19 of 20 legitimate handshakes refused Busy). One handshake per address is
/// admitted; the configured host's address always finds room (the oldest handshake of
/// another address is evicted); any other new address is still refused while the pool is
/// full of handshakes in progress.
#[test]
fn half_open_handshakes_cannot_lock_the_configured_host_out() {
    let cfg = ServerConfig {
        host_address: Some("10.0.0.2".into()),
        ..ServerConfig::default()
    };
    let (b, _st_w, _st) = board_with(cfg);
    let attackers: Vec<std::net::IpAddr> = (1..=4).map(|i| [192, 168, 0, i].into()).collect();
    let mut evicted = Vec::new();
    for (id, ip) in attackers.iter().enumerate() {
        let (hello, evict) = b.admit(id as u64, *ip).expect("room for four");
        hello.store(true, std::sync::atomic::Ordering::Relaxed);
        evicted.push(evict);
    }
    // A second handshake from an attacker's address finds no idle one of its own to
    // replace: refused.
    assert!(
        b.admit(10, attackers[0]).is_none(),
        "one pending handshake per address"
    );
    // Another address: refused while every pending handshake is past its Hello.
    assert!(b.admit(11, [172, 16, 0, 9].into()).is_none());
    // The host: admitted, the oldest attacker evicted.
    assert!(
        b.admit(12, [10, 0, 0, 2].into()).is_some(),
        "the host gets in"
    );
    assert_eq!(b.pending.lock().expect("pool").len(), 4);
    assert!(
        !b.pending
            .lock()
            .expect("pool")
            .iter()
            .any(|e| e.ip == attackers[0]),
        "the oldest attacker made room"
    );
}
