//! The link to the board daemon.
//!
//! A dedicated thread owns the protocol client (`protocol::client::Client`: version
//! handshake, per-session keys, every frame authenticated, the command lease) so the
//! 400 Hz loop never waits on the network: the loop hands it commands through a channel
//! and reads the latest board status, the connection state and the link latency from a shared
//! snapshot. The thread sends a heartbeat whenever no setpoint went out for
//! `heartbeat` (the board disables its drives after its communication timeout), and
//! reconnects with exponential backoff after a failure; after a reconnect the board is
//! disarmed (it dropped the lease), so the loop must arm again and re-seed.
//!
//! Latency: the time from handing a setpoint to the link until a board status reports
//! it accepted (`last_setpoint_seq`), i.e. one-way transfer + the board's cycle + the
//! status period.

use protocol::client::{Client, ClientError, ClientOptions};
use protocol::{N_AXES, Role, Status, Units};
use std::collections::VecDeque;
use std::sync::mpsc::{self, Receiver, Sender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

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

/// What happened to a request.
#[derive(Clone, Debug, PartialEq)]
pub enum LinkEvent {
    /// Connected and authenticated (with the granted role).
    Connected(Role),
    /// The connection failed or dropped.
    Disconnected(String),
    /// The board accepted a request.
    Done(LinkCommand),
    /// The board refused a request.
    Refused(LinkCommand, String),
}

/// The snapshot the loop reads.
#[derive(Clone, Debug, Default)]
pub struct LinkState {
    /// Whether a session is established.
    pub connected: bool,
    /// The latest board status.
    pub status: Option<Status>,
    /// When `status` arrived.
    pub status_at: Option<Instant>,
    /// Latest host setpoint sequence the board has reported as accepted.
    pub acked_seq: u64,
    /// Latency samples (s) of the setpoints acknowledged since the last `take_latencies`.
    pub latencies: Vec<f64>,
    /// Events since the last `take_events`.
    pub events: Vec<LinkEvent>,
}

/// Handle of the link thread.
pub struct Link {
    tx: Sender<Option<LinkCommand>>,
    state: Arc<Mutex<LinkState>>,
    thread: Option<JoinHandle<()>>,
}

impl Link {
    /// Starts the link thread; it connects at once and keeps reconnecting.
    pub fn start(opts: LinkOptions) -> Link {
        let (tx, rx) = mpsc::channel();
        let state = Arc::new(Mutex::new(LinkState::default()));
        let st = state.clone();
        let thread = std::thread::Builder::new()
            .name("ctbot-link".into())
            .spawn(move || run(opts, rx, st))
            .ok();
        Link { tx, state, thread }
    }

    /// Queues a command (never blocks).
    pub fn send(&self, cmd: LinkCommand) {
        let _ = self.tx.send(Some(cmd));
    }

    /// A copy of the snapshot, with its latency samples and events taken out.
    pub fn poll(&self) -> LinkState {
        match self.state.lock() {
            Ok(mut s) => {
                let out = s.clone();
                s.latencies.clear();
                s.events.clear();
                out
            }
            Err(_) => LinkState::default(),
        }
    }

    /// Stops the thread (disarming the board first if connected) and joins it.
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        let _ = self.tx.send(None);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.stop();
    }
}

fn push(state: &Arc<Mutex<LinkState>>, f: impl FnOnce(&mut LinkState)) {
    if let Ok(mut s) = state.lock() {
        f(&mut s);
    }
}

fn run(opts: LinkOptions, rx: Receiver<Option<LinkCommand>>, state: Arc<Mutex<LinkState>>) {
    let mut backoff = opts.reconnect_initial;
    loop {
        let copts = ClientOptions {
            role: Role::Commander,
            status_rate_hz: opts.status_rate_hz,
            timeout: opts.timeout,
        };
        match Client::connect(opts.address.as_str(), &opts.key, copts) {
            Ok(client) => {
                backoff = opts.reconnect_initial;
                let role = client.role();
                push(&state, |s| {
                    s.connected = true;
                    s.events.push(LinkEvent::Connected(role));
                });
                let reason = session(client, &opts, &rx, &state);
                push(&state, |s| {
                    s.connected = false;
                    s.events.push(LinkEvent::Disconnected(reason.clone()));
                });
                if reason == STOPPED {
                    return;
                }
            }
            Err(e) => push(&state, |s| {
                s.events.push(LinkEvent::Disconnected(format!(
                    "connect to {}: {e}",
                    opts.address
                )))
            }),
        }
        // Wait out the backoff, still answering a stop request.
        let until = Instant::now() + backoff;
        while Instant::now() < until {
            match rx.recv_timeout(until.saturating_duration_since(Instant::now())) {
                Ok(None) | Err(mpsc::RecvTimeoutError::Disconnected) => return,
                Ok(Some(LinkCommand::Setpoints { .. })) | Err(mpsc::RecvTimeoutError::Timeout) => {}
                Ok(Some(cmd)) => push(&state, |s| {
                    s.events
                        .push(LinkEvent::Refused(cmd, "not connected".into()))
                }),
            }
        }
        backoff = (backoff * 2).min(opts.reconnect_max);
    }
}

const STOPPED: &str = "link stopped";

fn session(
    mut c: Client,
    opts: &LinkOptions,
    rx: &Receiver<Option<LinkCommand>>,
    state: &Arc<Mutex<LinkState>>,
) -> String {
    let mut last_sent = Instant::now();
    // Host sequence, board sequence and send time of setpoints in flight.
    let mut inflight: VecDeque<(u64, u32, Instant)> = VecDeque::new();
    loop {
        // Commands first.
        loop {
            match rx.try_recv() {
                Ok(None) | Err(TryRecvError::Disconnected) => {
                    let _ = c.disarm();
                    c.close();
                    return STOPPED.into();
                }
                Ok(Some(cmd)) => {
                    let r = match &cmd {
                        LinkCommand::Arm => c.arm(),
                        LinkCommand::Disarm => c.disarm(),
                        LinkCommand::ResetFault => c.reset_fault(),
                        LinkCommand::Setpoints { seq, counts } => {
                            match c.send_setpoints(Units::Counts, 0x7F, counts.map(|v| v as f64)) {
                                Ok(board_seq) => {
                                    inflight.push_back((*seq, board_seq, Instant::now()));
                                    if inflight.len() > 4096 {
                                        inflight.pop_front();
                                    }
                                    last_sent = Instant::now();
                                    continue;
                                }
                                Err(e) => Err(e),
                            }
                        }
                    };
                    match r {
                        Ok(()) => push(state, |s| s.events.push(LinkEvent::Done(cmd))),
                        Err(ClientError::Nack(code)) => push(state, |s| {
                            s.events.push(LinkEvent::Refused(cmd, format!("{code:?}")))
                        }),
                        Err(e) => return e.to_string(),
                    }
                }
                Err(TryRecvError::Empty) => break,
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
            push(state, |s| {
                s.events.push(LinkEvent::Refused(
                    LinkCommand::Setpoints {
                        seq: 0,
                        counts: [0; N_AXES],
                    },
                    format!("setpoint refused: {:?}", n.code),
                ))
            });
        }
        if let Some(st) = c.latest_status().copied() {
            let now = Instant::now();
            let mut lat = Vec::new();
            let mut acked = None;
            while let Some(&(host, board, at)) = inflight.front() {
                if st.last_setpoint_seq.wrapping_sub(board) < u32::MAX / 2 {
                    lat.push(now.duration_since(at).as_secs_f64());
                    acked = Some(host);
                    inflight.pop_front();
                } else {
                    break;
                }
            }
            push(state, |s| {
                let fresh = s.status.map(|o| o.board_time_ns) != Some(st.board_time_ns);
                if fresh {
                    s.status = Some(st);
                    s.status_at = Some(now);
                }
                if let Some(a) = acked {
                    s.acked_seq = a;
                }
                s.latencies.extend(lat);
            });
        }
    }
}
