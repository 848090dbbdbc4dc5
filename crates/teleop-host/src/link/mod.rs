//! The link to the board daemon.
//!
//! A dedicated thread owns the protocol client (`protocol::client::Client`: version
//! handshake, per-session keys, every frame authenticated, the command lease) so the
//! 400 Hz loop never waits on the network. The hand-off neither blocks nor allocates on
//! the loop's side:
//!
//! - the latest board status, the connection state and the acknowledged sequence sit in
//!   a triple buffer ([`LinkSnapshot`]): the link thread publishes, the loop reads the
//!   newest without a lock;
//! - commands go loop -> link through a bounded wait-free ring ([`COMMAND_CAPACITY`]); a
//!   full ring drops the command and counts it ([`LinkState::dropped_commands`]); a dropped
//!   arm, disarm or fault reset comes back as [`LinkEvent::Refused`] so nothing is lost
//!   silently;
//! - events and latency samples come link -> loop through bounded rings of their own,
//!   drained into the caller's [`LinkState`] (whose buffers keep their capacity).
//!
//! The thread sends a heartbeat whenever no setpoint went out for `heartbeat` (the board
//! disables its drives after its communication timeout), and reconnects with exponential
//! backoff after a failure; after a reconnect the board is disarmed (it dropped the
//! lease), so the loop must arm again and re-seed.
//!
//! Latency: the time from the link thread sending a setpoint until the board's Ack of it
//! (the board acks every accepted setpoint at once), or the first status reporting it
//! accepted (`last_setpoint_seq`) if that comes first. A refused setpoint is a
//! [`LinkEvent::SetpointRefused`] naming the host sequence.

pub mod histogram;

pub use histogram::LatencyHistogram;

use protocol::client::{Client, ClientError, ClientOptions};
use protocol::{N_AXES, Role, Status, Units};
use rtrb::{Consumer, Producer, PushError, RingBuffer};
use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use triple_buffer::{Input, Output, triple_buffer};

/// Settings of the link.
#[derive(Clone, Debug)]
pub struct LinkOptions {
    /// `host:port` of the board daemon.
    pub address: String,
    /// Pre-shared key.
    pub key: Vec<u8>,
    /// Heartbeat period when no setpoints flow.
    pub heartbeat: Duration,
    /// Timeout of requests (arm, disarm...) and of the handshake.
    pub timeout: Duration,
    /// First reconnect delay.
    pub reconnect_initial: Duration,
    /// Largest reconnect delay.
    pub reconnect_max: Duration,
    /// Status rate asked of the board (Hz).
    pub status_rate_hz: u16,
}

/// A command for the board.
#[derive(Clone, Debug, PartialEq)]
pub enum LinkCommand {
    /// Enable the drives (they hold the measured position).
    Arm,
    /// Disable the drives.
    Disarm,
    /// Clear a latched fault.
    ResetFault,
    /// Motor-count setpoints for the 8 axes, with the host's sequence number.
    Setpoints {
        /// Host-side sequence (echoed in [`LinkState::acked_seq`] once the board has it).
        seq: u64,
        /// Counts per axis.
        counts: [i64; N_AXES],
    },
}

impl std::fmt::Display for LinkCommand {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LinkCommand::Arm => f.write_str("arm"),
            LinkCommand::Disarm => f.write_str("disarm"),
            LinkCommand::ResetFault => f.write_str("fault reset"),
            LinkCommand::Setpoints { seq, .. } => write!(f, "setpoints {seq}"),
        }
    }
}

/// What happened on the link.
#[derive(Clone, Debug, PartialEq)]
pub enum LinkEvent {
    /// Connected and authenticated (with the granted role).
    Connected(Role),
    /// The connection failed or dropped.
    Disconnected(String),
    /// The board accepted a request.
    Done(LinkCommand),
    /// The board refused a request (or the link could not send it: not connected, its
    /// queue full).
    Refused(LinkCommand, String),
    /// The board refused setpoints (a step or joint limit, not armed...).
    SetpointRefused {
        /// The host sequence of the refused setpoints (0 if the link no longer knew it).
        seq: u64,
        /// The board's reason.
        reason: String,
    },
}

/// What the link thread publishes for the loop (copied through the triple buffer).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LinkSnapshot {
    /// Whether a session is established.
    pub connected: bool,
    /// The latest board status.
    pub status: Option<Status>,
    /// When `status` arrived.
    pub status_at: Option<Instant>,
    /// Latest host setpoint sequence the board has acknowledged.
    pub acked_seq: u64,
}

/// What the loop reads each cycle: the snapshot and what arrived since the last poll.
#[derive(Clone, Debug, Default)]
pub struct LinkState {
    /// Whether a session is established.
    pub connected: bool,
    /// The latest board status.
    pub status: Option<Status>,
    /// When `status` arrived.
    pub status_at: Option<Instant>,
    /// Latest host setpoint sequence the board has acknowledged.
    pub acked_seq: u64,
    /// Latency samples (s) of the setpoints acknowledged since the last poll.
    pub latencies: Vec<f64>,
    /// Events since the last poll.
    pub events: Vec<LinkEvent>,
    /// Commands dropped because the link's queue was full, over the session.
    pub dropped_commands: u64,
}

/// Capacity of the loop -> link command ring (at 400 Hz the link drains it every
/// 0.5 ms; 64 commands is 160 ms of setpoints).
pub const COMMAND_CAPACITY: usize = 64;
/// Capacity of the link -> loop event ring.
pub const EVENT_CAPACITY: usize = 64;
/// Capacity of the link -> loop latency ring.
pub const LATENCY_CAPACITY: usize = 256;

/// Handle of the link thread (owned by the loop).
pub struct Link {
    commands: Producer<LinkCommand>,
    events: Consumer<LinkEvent>,
    latencies: Consumer<f64>,
    snapshot: Output<LinkSnapshot>,
    stop: Arc<AtomicBool>,
    dropped: u64,
    /// A control command the full ring refused, reported at the next poll.
    refused_local: Option<LinkCommand>,
    thread: Option<JoinHandle<()>>,
}

/// The link thread's ends of the hand-off.
struct Ends {
    commands: Consumer<LinkCommand>,
    events: Producer<LinkEvent>,
    latencies: Producer<f64>,
    snapshot: Input<LinkSnapshot>,
    stop: Arc<AtomicBool>,
    published: LinkSnapshot,
}

impl Ends {
    fn event(&mut self, e: LinkEvent) {
        // A full event ring (a loop that stopped polling) drops the newest event.
        let _ = self.events.push(e);
    }

    fn publish(&mut self, f: impl FnOnce(&mut LinkSnapshot)) {
        f(&mut self.published);
        self.snapshot.write(self.published);
    }

    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Acquire)
    }
}

impl Link {
    /// Starts the link thread; it connects at once and keeps reconnecting.
    pub fn start(opts: LinkOptions) -> Link {
        let (mut link, ends) = hand_off();
        link.thread = std::thread::Builder::new()
            .name("ctbot-link".into())
            .spawn(move || run(opts, ends))
            .ok();
        link
    }

    /// Queues a command; never blocks. A full queue drops it and counts the drop (a
    /// dropped control command is reported back as [`LinkEvent::Refused`] at the next
    /// poll).
    pub fn send(&mut self, cmd: LinkCommand) {
        if let Err(PushError::Full(cmd)) = self.commands.push(cmd) {
            self.dropped += 1;
            if !matches!(cmd, LinkCommand::Setpoints { .. }) {
                self.refused_local = Some(cmd);
            }
        }
    }

    /// Fills `out` with the latest snapshot and what arrived since the last poll. Reuses
    /// `out`'s buffers: after they have grown to the rings' capacities it never allocates.
    pub fn poll_into(&mut self, out: &mut LinkState) {
        let s = *self.snapshot.read();
        out.connected = s.connected;
        out.status = s.status;
        out.status_at = s.status_at;
        out.acked_seq = s.acked_seq;
        out.dropped_commands = self.dropped;
        out.events.clear();
        out.latencies.clear();
        while let Ok(e) = self.events.pop() {
            out.events.push(e);
        }
        if let Some(cmd) = self.refused_local.take() {
            out.events
                .push(LinkEvent::Refused(cmd, "link command queue full".into()));
        }
        while let Ok(l) = self.latencies.pop() {
            out.latencies.push(l);
        }
    }

    /// A fresh [`LinkState`] with buffers sized for [`Link::poll_into`].
    pub fn state_buffer() -> LinkState {
        LinkState {
            latencies: Vec::with_capacity(LATENCY_CAPACITY),
            events: Vec::with_capacity(EVENT_CAPACITY + 1),
            ..LinkState::default()
        }
    }

    /// A new [`LinkState`] from [`Link::poll_into`] (allocates: for occasional reads).
    pub fn poll(&mut self) -> LinkState {
        let mut s = LinkState::default();
        self.poll_into(&mut s);
        s
    }

    /// Stops the thread (disarming the board first if connected) and joins it.
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The two ends of the hand-off, no thread yet.
fn hand_off() -> (Link, Ends) {
    let (commands, rx) = RingBuffer::new(COMMAND_CAPACITY);
    let (ev_tx, events) = RingBuffer::new(EVENT_CAPACITY);
    let (lat_tx, latencies) = RingBuffer::new(LATENCY_CAPACITY);
    let (input, snapshot) = triple_buffer(&LinkSnapshot::default());
    let stop = Arc::new(AtomicBool::new(false));
    let ends = Ends {
        commands: rx,
        events: ev_tx,
        latencies: lat_tx,
        snapshot: input,
        stop: stop.clone(),
        published: LinkSnapshot::default(),
    };
    let link = Link {
        commands,
        events,
        latencies,
        snapshot,
        stop,
        dropped: 0,
        refused_local: None,
        thread: None,
    };
    (link, ends)
}

fn run(opts: LinkOptions, mut ends: Ends) {
    let mut backoff = opts.reconnect_initial;
    loop {
        if ends.stopped() {
            return;
        }
        let copts = ClientOptions {
            role: Role::Commander,
            status_rate_hz: opts.status_rate_hz,
            timeout: opts.timeout,
        };
        match Client::connect(opts.address.as_str(), &opts.key, copts) {
            Ok(client) => {
                backoff = opts.reconnect_initial;
                let role = client.role();
                ends.publish(|s| s.connected = true);
                ends.event(LinkEvent::Connected(role));
                let reason = session(client, &opts, &mut ends);
                ends.publish(|s| s.connected = false);
                ends.event(LinkEvent::Disconnected(reason.clone()));
                if reason == STOPPED {
                    return;
                }
            }
            Err(e) => ends.event(LinkEvent::Disconnected(format!(
                "connect to {}: {e}",
                opts.address
            ))),
        }
        // Wait out the backoff, still answering a stop request and refusing commands.
        let until = Instant::now() + backoff;
        while Instant::now() < until {
            if ends.stopped() {
                return;
            }
            while let Ok(cmd) = ends.commands.pop() {
                if !matches!(cmd, LinkCommand::Setpoints { .. }) {
                    ends.event(LinkEvent::Refused(cmd, "not connected".into()));
                }
            }
            std::thread::park_timeout(
                until
                    .saturating_duration_since(Instant::now())
                    .min(Duration::from_millis(5)),
            );
        }
        backoff = (backoff * 2).min(opts.reconnect_max);
    }
}

const STOPPED: &str = "link stopped";

/// A setpoint in flight: host sequence, board setpoint sequence, frame counter, send time.
#[derive(Clone, Copy)]
struct InFlight {
    host: u64,
    board: u32,
    frame: u64,
    at: Instant,
}

/// Most setpoints kept in flight (10 s at 400 Hz); older ones are forgotten.
const MAX_IN_FLIGHT: usize = 4096;

fn session(mut c: Client, opts: &LinkOptions, ends: &mut Ends) -> String {
    let mut last_sent = Instant::now();
    let mut inflight: VecDeque<InFlight> = VecDeque::with_capacity(MAX_IN_FLIGHT);
    loop {
        if ends.stopped() {
            let _ = c.disarm();
            c.close();
            return STOPPED.into();
        }
        // Commands first.
        while let Ok(cmd) = ends.commands.pop() {
            let r = match &cmd {
                LinkCommand::Arm => c.arm(),
                LinkCommand::Disarm => c.disarm(),
                LinkCommand::ResetFault => c.reset_fault(),
                LinkCommand::Setpoints { seq, counts } => {
                    match c.send_setpoints(Units::Counts, 0x7F, counts.map(|v| v as f64)) {
                        Ok(board) => {
                            if inflight.len() == MAX_IN_FLIGHT {
                                inflight.pop_front();
                            }
                            last_sent = Instant::now();
                            inflight.push_back(InFlight {
                                host: *seq,
                                board,
                                frame: c.last_setpoint_frame(),
                                at: last_sent,
                            });
                            continue;
                        }
                        Err(e) => Err(e),
                    }
                }
            };
            match r {
                Ok(()) => ends.event(LinkEvent::Done(cmd)),
                Err(ClientError::Nack(code)) => {
                    ends.event(LinkEvent::Refused(cmd, format!("{code:?}")))
                }
                Err(e) => return e.to_string(),
            }
        }
        if last_sent.elapsed() >= opts.heartbeat {
            if let Err(e) = c.heartbeat() {
                return e.to_string();
            }
            last_sent = Instant::now();
        }
        match c.recv_frame(Duration::from_micros(500)) {
            Ok(_) | Err(ClientError::Timeout) => {}
            Err(e) => return e.to_string(),
        }
        for n in c.take_nacks() {
            let seq = inflight
                .iter()
                .position(|f| f.frame == n.request_seq)
                .and_then(|i| inflight.remove(i))
                .map_or(0, |f| f.host);
            ends.event(LinkEvent::SetpointRefused {
                seq,
                reason: format!("setpoint refused: {:?}", n.code),
            });
        }
        let now = Instant::now();
        let status = c.latest_status().copied();
        let acked_frame = c.setpoint_acked();
        let mut acked = None;
        while let Some(f) = inflight.front().copied() {
            let by_ack = acked_frame.is_some_and(|a| a >= f.frame);
            let by_status =
                status.is_some_and(|st| st.last_setpoint_seq.wrapping_sub(f.board) < u32::MAX / 2);
            if !(by_ack || by_status) {
                break;
            }
            let _ = ends.latencies.push(now.duration_since(f.at).as_secs_f64());
            acked = Some(f.host);
            inflight.pop_front();
        }
        let fresh = status.is_some_and(|st| {
            ends.published.status.map(|o| o.board_time_ns) != Some(st.board_time_ns)
        });
        if fresh || acked.is_some() {
            ends.publish(|s| {
                if fresh {
                    s.status = status;
                    s.status_at = Some(now);
                }
                if let Some(a) = acked {
                    s.acked_seq = a;
                }
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setpoint(seq: u64) -> LinkCommand {
        LinkCommand::Setpoints {
            seq,
            counts: [seq as i64; N_AXES],
        }
    }

    #[test]
    fn a_full_command_queue_drops_and_counts_and_reports_control_commands() {
        let (mut link, mut ends) = hand_off();
        for k in 0..COMMAND_CAPACITY as u64 {
            link.send(setpoint(k));
        }
        link.send(setpoint(999));
        link.send(LinkCommand::Disarm);
        let mut st = Link::state_buffer();
        link.poll_into(&mut st);
        assert_eq!(st.dropped_commands, 2);
        assert_eq!(
            st.events,
            vec![LinkEvent::Refused(
                LinkCommand::Disarm,
                "link command queue full".into()
            )],
            "a dropped disarm is not lost silently"
        );
        // The link end sees the first COMMAND_CAPACITY in order, not the dropped ones.
        let mut got = Vec::new();
        while let Ok(c) = ends.commands.pop() {
            got.push(c);
        }
        assert_eq!(got.len(), COMMAND_CAPACITY);
        assert_eq!(got[0], setpoint(0));
        assert_eq!(
            got[COMMAND_CAPACITY - 1],
            setpoint(COMMAND_CAPACITY as u64 - 1)
        );
        // Room again: sent, not dropped.
        link.send(LinkCommand::Arm);
        link.poll_into(&mut st);
        assert_eq!(st.dropped_commands, 2);
        assert!(st.events.is_empty());
        assert_eq!(ends.commands.pop(), Ok(LinkCommand::Arm));
    }

    #[test]
    fn the_loop_reads_the_newest_snapshot_and_every_event_without_growing() {
        let (mut link, mut ends) = hand_off();
        let mut st = Link::state_buffer();
        let (cap_e, cap_l) = (st.events.capacity(), st.latencies.capacity());
        for k in 0..1000u64 {
            ends.publish(|s| {
                s.connected = true;
                s.acked_seq = k;
            });
            ends.event(LinkEvent::SetpointRefused {
                seq: k,
                reason: "StepLimit".into(),
            });
            let _ = ends.latencies.push(1e-3);
            if k % 3 == 0 {
                link.poll_into(&mut st);
                assert!(st.connected);
                assert_eq!(st.acked_seq, k, "the newest snapshot, not an older one");
            }
        }
        ends.publish(|s| s.acked_seq = 1000);
        ends.event(LinkEvent::Disconnected("gone".into()));
        let _ = ends.latencies.push(1e-3);
        link.poll_into(&mut st);
        assert_eq!(st.acked_seq, 1000);
        assert_eq!(st.events, vec![LinkEvent::Disconnected("gone".into())]);
        assert_eq!(st.latencies, vec![1e-3]);
        assert_eq!(
            st.events.capacity(),
            cap_e,
            "no allocation on the loop side"
        );
        assert_eq!(st.latencies.capacity(), cap_l);
        // A loop that stops polling loses the newest events, never blocks the link.
        for k in 0..2 * EVENT_CAPACITY as u64 {
            ends.event(LinkEvent::SetpointRefused {
                seq: k,
                reason: "x".into(),
            });
        }
        link.poll_into(&mut st);
        assert_eq!(st.events.len(), EVENT_CAPACITY);
        assert_eq!(
            st.events[0],
            LinkEvent::SetpointRefused {
                seq: 0,
                reason: "x".into()
            }
        );
    }
}
