//! The network server (tokio, on threads other than the control loop).
//!
//! Connections pass three gates before they can command anything:
//!
//! 1. **Accept**: a total cap on open sockets ([`ServerConfig::max_connections`]); a peer
//!    in authentication back-off gets `Reject Backoff` at once. Every socket gets TCP
//!    keepalive and a user timeout, so a pulled cable is noticed in seconds.
//! 2. **Handshake pool**: unauthenticated connections live in their own small pool
//!    ([`ServerConfig::max_pending`], at most [`ServerConfig::max_pending_per_peer`] per
//!    address) with a short deadline ([`ServerConfig::handshake_timeout_ms`], <= 500 ms).
//!    When the pool is full, the oldest connection that has not even sent a Hello is
//!    evicted, so idle sockets cannot lock the legitimate host out. The handshake
//!    ([`protocol::session`]) derives per-direction session keys; a wrong proof counts a
//!    failure for the peer's address and starts an exponential back-off.
//! 3. **Sessions**: at most [`ServerConfig::max_clients`] authenticated sessions. Every
//!    frame is sealed; one that fails (tag, counter, decoding) ends the session. One
//!    session at a time holds the command lease; the others are observers whose
//!    commands are refused (`Nack NotLeaseHolder`).
//!
//! The commander loses the lease when its link drops, when a frame fails, when the
//! loop latches `CommTimeout` during its lease, or after
//! [`ServerConfig::lease_silence_factor`] times the communication timeout without a
//! valid frame; a new commander can then take over and reset the fault.
//!
//! Setpoints are checked here against the board's own limits before the loop sees
//! them: per-motor soft limits, the joint limits of the kinematic model (after the
//! mixing inverse, so coupled axes cannot combine into a joint beyond its limit) and
//! the per-setpoint step limit; a refused setpoint gets a typed Nack and commands
//! nothing. Logs of repeated refusals are summarised per peer and second.
//!
//! The loop is reached only through wait-free triple buffers; the mutexes here are
//! shared between network tasks only.//!
//! One file per concern: `pool` (admission: socket cap, back-off, handshake pool),
//! `handshake`, `session` (an authenticated session and its commands), `lease`,
//! `setpoints` (the limit checks) and `log_rate` (rate-limited logging).

mod handshake;
mod lease;
mod log_rate;
mod pool;
mod session;
mod setpoints;
#[cfg(test)]
mod tests;

pub use setpoints::SetpointLimits;

use crate::N_AXES;
use crate::config::ServerConfig;
use crate::shared::{CommandSnapshot, LoopStatus, TbReader, TbWriter};
use kinematics::RobotModel;
use lease::Lease;
use pool::{Peer, PendingEntry};
use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tokio::sync::watch;

/// Counters of security-relevant events (also logged to stderr, rate-limited).
#[derive(Debug, Default)]
pub struct ServerCounters {
    /// Sessions established (authenticated).
    pub sessions: AtomicU64,
    /// Failed authentications.
    pub auth_failures: AtomicU32,
    /// Handshakes that failed otherwise (wrong first frame, deadline, eviction).
    pub handshake_failures: AtomicU32,
    /// Connections refused at accept (socket cap, pool full, back-off).
    pub refused_connections: AtomicU32,
    /// Commands refused because the session did not hold the lease.
    pub observer_commands: AtomicU32,
    /// Frames of an established session that failed (tag, counter, decoding).
    pub bad_frames: AtomicU32,
    /// Setpoints refused by the limit checks.
    pub refused_setpoints: AtomicU32,
    /// Leases released because the commander went silent or its link timed out.
    pub leases_revoked: AtomicU32,
    /// Session events logged in full (the first of each kind per peer and second).
    pub events_logged: AtomicU64,
    /// Session events counted into a summary line instead.
    pub events_summarised: AtomicU64,
}

/// State shared by the sessions.
pub struct ServerShared {
    cfg: ServerConfig,
    key: Vec<u8>,
    model: RobotModel,
    limits: SetpointLimits,
    comm_timeout: Duration,
    commands: Mutex<Commands>,
    status: Mutex<TbReader<LoopStatus>>,
    lease: Mutex<Option<Lease>>,
    sockets: AtomicUsize,
    sessions: AtomicUsize,
    pending: Mutex<Vec<PendingEntry>>,
    peers: Mutex<HashMap<IpAddr, Peer>>,
    enabled_mask: u8,
    require_homing: bool,
    /// The configured host's address, whose handshakes always find room.
    host_address: Option<IpAddr>,
    next_id: AtomicU64,
    /// Event counters.
    pub counters: ServerCounters,
}

struct Commands {
    writer: TbWriter<CommandSnapshot>,
    snap: CommandSnapshot,
    /// The commander's last accepted targets since the loop last re-seeded its own
    /// (reference of the step limit; without them the loop's own target is).
    last_target: Option<[i64; N_AXES]>,
    /// When they were accepted.
    last_accept: Option<Instant>,
}

/// Everything [`ServerShared::new`] needs besides the loop's buffers.
pub struct ServerSetup {
    /// Server settings.
    pub cfg: ServerConfig,
    /// The pre-shared key.
    pub key: Vec<u8>,
    /// The board's kinematic model.
    pub model: RobotModel,
    /// Axes in use.
    pub enabled_mask: u8,
    /// Refuse setpoints of un-homed axes.
    pub require_homing: bool,
    /// The configured communication timeout (the lease's silence limit is a multiple).
    pub comm_timeout: Duration,
    /// Setpoint period the step limit assumes, s.
    pub setpoint_period_s: f64,
    /// Factor on velocity limit x period for the largest step.
    pub step_margin: f64,
}

impl ServerShared {
    /// Shared state over the loop's buffers.
    pub fn new(
        setup: ServerSetup,
        commands: TbWriter<CommandSnapshot>,
        status: TbReader<LoopStatus>,
    ) -> Arc<Self> {
        let limits = SetpointLimits::new(&setup.model, setup.setpoint_period_s, setup.step_margin);
        let host_address = setup
            .cfg
            .host_address
            .as_deref()
            .and_then(|a| a.parse().ok());
        Arc::new(ServerShared {
            cfg: setup.cfg,
            key: setup.key,
            model: setup.model,
            limits,
            comm_timeout: setup.comm_timeout,
            commands: Mutex::new(Commands {
                writer: commands,
                snap: CommandSnapshot::default(),
                last_target: None,
                last_accept: None,
            }),
            status: Mutex::new(status),
            lease: Mutex::new(None),
            sockets: AtomicUsize::new(0),
            sessions: AtomicUsize::new(0),
            pending: Mutex::new(Vec::new()),
            peers: Mutex::new(HashMap::new()),
            enabled_mask: setup.enabled_mask,
            require_homing: setup.require_homing,
            host_address,
            next_id: AtomicU64::new(1),
            counters: ServerCounters::default(),
        })
    }

    /// The latest loop status.
    pub fn status(&self) -> LoopStatus {
        match self.status.lock() {
            Ok(mut r) => *r.read(),
            Err(p) => *p.into_inner().read(),
        }
    }

    /// Whether a commander holds the lease.
    pub fn lease_held(&self) -> bool {
        self.lease
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .is_some()
    }

    fn commands(&self) -> std::sync::MutexGuard<'_, Commands> {
        self.commands.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn update(&self, f: impl FnOnce(&mut CommandSnapshot)) -> CommandSnapshot {
        let mut g = self.commands();
        let c = &mut *g;
        f(&mut c.snap);
        c.writer.publish(&c.snap);
        c.snap
    }
}

fn log(msg: std::fmt::Arguments<'_>) {
    eprintln!("hps-controller: {msg}");
}

fn configure(stream: &tokio::net::TcpStream) -> std::io::Result<()> {
    let s = socket2::SockRef::from(stream);
    protocol::client::configure_socket(&s)?;
    // Bounded kernel memory per connection.
    s.set_recv_buffer_size(16 * 1024)
}

/// Accepts connections until `shutdown` turns true.
pub async fn serve(
    shared: Arc<ServerShared>,
    listener: TcpListener,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut tasks = tokio::task::JoinSet::new();
    let mut log_tick = tokio::time::interval(Duration::from_secs(1));
    loop {
        tokio::select! {
            r = listener.accept() => match r {
                Ok((stream, peer)) => {
                    if shared.sockets.load(Ordering::SeqCst) >= shared.cfg.max_connections {
                        shared.counters.refused_connections.fetch_add(1, Ordering::Relaxed);
                        shared.event(peer.ip(), "connection refused (socket cap)", format_args!("{peer}"));
                        drop(stream);
                        continue;
                    }
                    if let Err(e) = configure(&stream) {
                        shared.event(peer.ip(), "socket options", format_args!("{e}"));
                    }
                    shared.sockets.fetch_add(1, Ordering::SeqCst);
                    let sh = shared.clone();
                    let sd = shutdown.clone();
                    tasks.spawn(async move {
                        pool::connection(sh.clone(), stream, peer, sd).await;
                        sh.sockets.fetch_sub(1, Ordering::SeqCst);
                    });
                }
                Err(e) => {
                    log(format_args!("accept: {e}"));
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
            },
            _ = log_tick.tick() => shared.flush_logs(),
            _ = shutdown.changed() => break,
            Some(_) = tasks.join_next(), if !tasks.is_empty() => {}
        }
    }
    // Sessions send their final status; give them a moment, then stop.
    let _ = tokio::time::timeout(Duration::from_millis(300), async {
        while tasks.join_next().await.is_some() {}
    })
    .await;
    tasks.shutdown().await;
    shared.flush_logs();
}
