//! Unit tests of the server's shared state, on a board whose loop is a triple buffer the
//! test writes: admission to the handshake pool, the rate limit of session events. The
//! setpoint checks' tests (`setpoints/tests.rs`) use the same board.

use super::*;
use crate::config::ServerConfig;
use crate::shared::{CommandSnapshot, TbWriter, triple_buffer};
use kinematics::{N_JOINTS, RobotModel, mixing};
use protocol::State;
use std::sync::Arc;

/// Setpoint period of the board, s.
const PERIOD: f64 = 0.0025;
/// Velocity limit of every axis, counts/s: with a step margin of 1, at most 10 counts a
/// period.
const VELOCITY: f64 = 4000.0;

/// A board whose loop is Enabled and holds `target` (the joints' mid-range).
pub(in crate::server) fn board() -> (Arc<ServerShared>, TbWriter<LoopStatus>, LoopStatus) {
    board_with(ServerConfig::default())
}

/// [`board`] with server configuration `cfg`.
pub(in crate::server) fn board_with(
    cfg: ServerConfig,
) -> (Arc<ServerShared>, TbWriter<LoopStatus>, LoopStatus) {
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
