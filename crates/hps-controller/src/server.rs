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
//! shared between network tasks only.

use crate::N_AXES;
use crate::config::ServerConfig;
use crate::shared::{Action, ActionResult, CommandSnapshot, LoopStatus, TbReader, TbWriter};
use kinematics::{JointVector, N_JOINTS, RobotModel, mixing};
use protocol::session::{BoardAwaitAuth, BoardRefusal, NONCE_LEN, Opener, Sealer};
use protocol::{
    Ack, DecodeError, FaultCode, HEADER_LEN, MAX_FRAME, Message, MsgType, Nack, NackCode,
    PROTOCOL_VERSION, ParamValue, Reject, RejectReason, Role, Setpoints, State, Units,
    encode_plain, parse_header,
};
use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::sync::{Notify, mpsc, watch};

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
}

/// The board's joint-space limits, from its kinematic model and configuration.
#[derive(Clone, Copy, Debug)]
pub struct SetpointLimits {
    /// Lower joint limits (m / rad), widened by the rounding tolerance.
    pub lower: [f64; N_JOINTS],
    /// Upper joint limits, widened by the rounding tolerance.
    pub upper: [f64; N_JOINTS],
    /// Setpoint period the step limit assumes, s.
    pub setpoint_period_s: f64,
    /// Factor on velocity limit x period for the largest step.
    pub step_margin: f64,
}

impl SetpointLimits {
    /// Limits of `model`, with a tolerance of one count per motor (the rounding of a
    /// joint target to counts can move it that far beyond the limit).
    pub fn new(model: &RobotModel, setpoint_period_s: f64, step_margin: f64) -> Self {
        let lo = model.lower_limits();
        let hi = model.upper_limits();
        let m = model.mixing();
        let mut lower = [0.0; N_JOINTS];
        let mut upper = [0.0; N_JOINTS];
        for j in 0..N_JOINTS {
            let tol: f64 = (0..N_JOINTS)
                .map(|i| m[(j, i)].abs() * model.params().drives[i].rad_per_count())
                .sum();
            lower[j] = lo[j] - tol;
            upper[j] = hi[j] + tol;
        }
        SetpointLimits {
            lower,
            upper,
            setpoint_period_s,
            step_margin,
        }
    }
}

/// The step limit grows with the time since the last accepted setpoint up to this many
/// setpoint periods (a host that stalled for a few cycles catches up; a target far away
/// is still refused).
const MAX_CATCH_UP: f64 = 40.0;

/// Per-address bookkeeping: failed authentications (back-off), unauthenticated
/// connections, and the rate limiter of log lines.
#[derive(Debug, Default)]
struct Peer {
    failures: u32,
    backoff_until: Option<Instant>,
    last_seen: Option<Instant>,
    pending: usize,
    /// Kinds logged in full during the current second, and the count suppressed.
    logged: Vec<(&'static str, u32)>,
}

/// Most addresses tracked at once; beyond, the stalest is forgotten.
const MAX_PEERS: usize = 1024;

struct PendingEntry {
    id: u64,
    ip: IpAddr,
    hello_seen: Arc<AtomicBool>,
    evict: Arc<Notify>,
}

struct Lease {
    id: u64,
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
    next_id: AtomicU64,
    /// Event counters.
    pub counters: ServerCounters,
}

struct Commands {
    writer: TbWriter<CommandSnapshot>,
    snap: CommandSnapshot,
    /// The commander's last accepted targets (reference of the step limit while the
    /// loop is Active; otherwise the loop's own target is the reference).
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

    fn take_lease(&self, id: u64) -> bool {
        let mut l = self.lease.lock().unwrap_or_else(|p| p.into_inner());
        if l.is_none() {
            *l = Some(Lease { id });
            drop(l);
            let mut g = self.commands();
            let c = &mut *g;
            c.last_target = None;
            c.last_accept = None;
            c.snap.lease_active = true;
            c.snap.alive = c.snap.alive.wrapping_add(1);
            c.writer.publish(&c.snap);
            true
        } else {
            false
        }
    }

    fn release_lease(&self, id: u64) -> bool {
        let mut l = self.lease.lock().unwrap_or_else(|p| p.into_inner());
        if l.as_ref().map(|l| l.id) == Some(id) {
            *l = None;
            drop(l);
            let mut g = self.commands();
            let c = &mut *g;
            c.last_target = None;
            c.last_accept = None;
            c.snap.lease_active = false;
            c.writer.publish(&c.snap);
            true
        } else {
            false
        }
    }

    fn peer<T>(&self, ip: IpAddr, f: impl FnOnce(&mut Peer) -> T) -> T {
        let mut peers = self.peers.lock().unwrap_or_else(|p| p.into_inner());
        if !peers.contains_key(&ip) && peers.len() >= MAX_PEERS {
            // Forget the stalest address without pending connections.
            if let Some(old) = peers
                .iter()
                .filter(|(_, p)| p.pending == 0)
                .min_by_key(|(_, p)| p.last_seen)
                .map(|(k, _)| *k)
            {
                peers.remove(&old);
            }
        }
        let p = peers.entry(ip).or_default();
        p.last_seen = Some(Instant::now());
        f(p)
    }

    /// Logs an event of `kind` for `ip`: the first of each kind per second in full, the
    /// rest counted and summarised by [`ServerShared::flush_logs`].
    fn event(&self, ip: IpAddr, kind: &'static str, detail: std::fmt::Arguments<'_>) {
        let first = self.peer(ip, |p| {
            match p.logged.iter_mut().find(|(k, _)| *k == kind) {
                Some((_, n)) => {
                    *n += 1;
                    false
                }
                None => {
                    p.logged.push((kind, 0));
                    true
                }
            }
        });
        if first {
            log(format_args!("{ip}: {kind}: {detail}"));
        }
    }

    /// Prints one summary line per peer and kind with suppressed events, then opens a
    /// new one-second window.
    fn flush_logs(&self) {
        let mut lines = Vec::new();
        {
            let mut peers = self.peers.lock().unwrap_or_else(|p| p.into_inner());
            for (ip, p) in peers.iter_mut() {
                for (kind, n) in p.logged.drain(..) {
                    if n > 0 {
                        lines.push(format!("{ip}: {kind}: {n} more in the last second"));
                    }
                }
            }
        }
        for l in lines {
            log(format_args!("{l}"));
        }
    }

    fn auth_failed(&self, ip: IpAddr) -> Duration {
        let base = self.cfg.auth_backoff_base_ms;
        let max = self.cfg.auth_backoff_max_ms;
        self.peer(ip, |p| {
            p.failures = p.failures.saturating_add(1);
            let ms = base
                .saturating_mul(1u64 << (p.failures - 1).min(20))
                .min(max);
            p.backoff_until = Some(Instant::now() + Duration::from_millis(ms));
            Duration::from_millis(ms)
        })
    }

    fn in_backoff(&self, ip: IpAddr) -> bool {
        self.peer(ip, |p| p.backoff_until.is_some_and(|t| Instant::now() < t))
    }

    /// Admits a connection into the handshake pool, evicting the oldest idle one when
    /// full; `None` when it cannot be admitted.
    fn admit(&self, id: u64, ip: IpAddr) -> Option<(Arc<AtomicBool>, Arc<Notify>)> {
        let mut pool = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        let from_peer = pool.iter().filter(|e| e.ip == ip).count();
        if from_peer >= self.cfg.max_pending_per_peer {
            // The peer's own oldest idle connection makes room, or nothing does.
            let idx = pool
                .iter()
                .position(|e| e.ip == ip && !e.hello_seen.load(Ordering::Relaxed))?;
            let e = pool.remove(idx);
            e.evict.notify_one();
        } else if pool.len() >= self.cfg.max_pending {
            let idx = pool
                .iter()
                .position(|e| !e.hello_seen.load(Ordering::Relaxed))?;
            let e = pool.remove(idx);
            e.evict.notify_one();
        }
        let hello_seen = Arc::new(AtomicBool::new(false));
        let evict = Arc::new(Notify::new());
        pool.push(PendingEntry {
            id,
            ip,
            hello_seen: hello_seen.clone(),
            evict: evict.clone(),
        });
        drop(pool);
        self.peer(ip, |p| p.pending += 1);
        Some((hello_seen, evict))
    }

    fn leave_pool(&self, id: u64, ip: IpAddr) {
        let mut pool = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        pool.retain(|e| e.id != id);
        drop(pool);
        self.peer(ip, |p| p.pending = p.pending.saturating_sub(1));
    }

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
    fn check_setpoint(&self, sp: &Setpoints, st: &LoopStatus) -> Result<[i64; N_AXES], NackCode> {
        if !matches!(st.status.state, State::Enabled | State::Active) {
            return Err(NackCode::InvalidState);
        }
        let counts = self.convert(sp)?;
        let (reference, since) = {
            let c = self.commands();
            let r = match c.last_target {
                Some(t) if st.status.state == State::Active => t,
                _ => st.status.target,
            };
            (r, c.last_accept.map(|t| t.elapsed().as_secs_f64()))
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
        let joints = |c: &[i64; N_AXES]| {
            let mut m: kinematics::CountVector = [0; N_JOINTS];
            m.copy_from_slice(&c[..N_JOINTS]);
            mixing::joints_from_counts(&self.model, &m)
        };
        let (q, q_ref) = (joints(&full), joints(&reference));
        let l = &self.limits;
        let beyond = |j: usize, v: f64| (l.lower[j] - v).max(v - l.upper[j]).max(0.0);
        for j in 0..N_JOINTS {
            let v = beyond(j, q[j]);
            if v > 0.0 && v > beyond(j, q_ref[j]) {
                return Err(NackCode::JointLimit);
            }
        }
        Ok(full)
    }
}

fn log(msg: std::fmt::Arguments<'_>) {
    eprintln!("hps-controller: {msg}");
}

/// A writer task owns the socket's write half and the session's sealer, so frames are
/// sealed in the order they are written (the counter never goes backwards on the wire).
/// The channel is bounded: memory per connection is fixed.
const OUT_QUEUE: usize = 16;

async fn writer_task(mut wr: OwnedWriteHalf, mut sealer: Sealer, mut rx: mpsc::Receiver<Message>) {
    let mut buf = [0u8; MAX_FRAME];
    while let Some(msg) = rx.recv().await {
        let n = match sealer.seal(&msg, &mut buf) {
            Ok((n, _)) => n,
            Err(e) => {
                log(format_args!("cannot seal {:?}: {e}", msg.msg_type()));
                continue;
            }
        };
        if wr.write_all(&buf[..n]).await.is_err() {
            break;
        }
    }
    let _ = wr.shutdown().await;
}

/// Reads exactly one frame's bytes into `buf`; returns its length, or `None` when the
/// stream ended. Header errors return the error (the stream cannot be resynchronised).
async fn read_frame(
    rd: &mut OwnedReadHalf,
    buf: &mut [u8; MAX_FRAME],
) -> Option<Result<usize, DecodeError>> {
    rd.read_exact(&mut buf[..HEADER_LEN]).await.ok()?;
    let h = match parse_header(&buf[..HEADER_LEN]) {
        Ok(h) => h,
        Err(e) => return Some(Err(e)),
    };
    rd.read_exact(&mut buf[HEADER_LEN..h.frame_len])
        .await
        .ok()?;
    Some(Ok(h.frame_len))
}

async fn send_plain(wr: &mut OwnedWriteHalf, msg: &Message) {
    let mut b = [0u8; MAX_FRAME];
    if let Ok(n) = encode_plain(msg, &mut b) {
        let _ = wr.write_all(&b[..n]).await;
    }
}

fn reject(reason: RejectReason) -> Message {
    Message::Reject(Reject {
        reason,
        version: PROTOCOL_VERSION,
    })
}

/// Result of a completed handshake.
struct Established {
    rd: OwnedReadHalf,
    wr: OwnedWriteHalf,
    sealer: Sealer,
    opener: Opener,
    granted: Role,
    status_rate_hz: u16,
    id: u64,
}

/// The handshake of one connection, bounded by the caller's deadline.
async fn handshake(
    shared: &ServerShared,
    stream: tokio::net::TcpStream,
    peer: SocketAddr,
    id: u64,
    hello_seen: &AtomicBool,
) -> Option<Established> {
    let ip = peer.ip();
    let (mut rd, mut wr) = stream.into_split();
    let mut buf = [0u8; MAX_FRAME];
    let mut out = [0u8; MAX_FRAME];
    // The first frame: a Hello (or an old peer's frame, answered in its own format).
    rd.read_exact(&mut buf[..HEADER_LEN]).await.ok()?;
    let len = match parse_header(&buf[..HEADER_LEN]) {
        Ok(h) => {
            rd.read_exact(&mut buf[HEADER_LEN..h.frame_len])
                .await
                .ok()?;
            h.frame_len
        }
        Err(DecodeError::UnsupportedWireVersion(1)) => {
            if let Some(n) = protocol::legacy_frame_len(&buf[..HEADER_LEN]) {
                if n > HEADER_LEN {
                    rd.read_exact(&mut buf[HEADER_LEN..n]).await.ok()?;
                }
                n
            } else {
                HEADER_LEN
            }
        }
        Err(e) => {
            shared.event(ip, "bad first frame", format_args!("{e}"));
            send_plain(&mut wr, &reject(RejectReason::ExpectedHello)).await;
            return None;
        }
    };
    hello_seen.store(true, Ordering::Relaxed);
    let challenge: [u8; NONCE_LEN] = match protocol::random::bytes() {
        Ok(c) => c,
        Err(e) => {
            // Fail closed: no challenge, no session.
            log(format_args!("{e}; refusing the session"));
            return None;
        }
    };
    let (hs, n) = match BoardAwaitAuth::on_hello(
        &shared.key,
        &buf[..len],
        challenge,
        N_AXES as u8,
        shared.enabled_mask,
        &mut out,
    ) {
        Ok(x) => x,
        Err(BoardRefusal::Legacy) => {
            shared.event(
                ip,
                "old protocol",
                format_args!(
                    "peer speaks wire format 1 (protocol 1.x); refused with VersionMismatch"
                ),
            );
            let _ = wr
                .write_all(&protocol::encode_legacy_reject(PROTOCOL_VERSION))
                .await;
            return None;
        }
        Err(BoardRefusal::Reject(r)) => {
            shared.event(ip, "handshake refused", format_args!("{}", r.reason));
            send_plain(&mut wr, &Message::Reject(r)).await;
            return None;
        }
        Err(BoardRefusal::Close(e)) => {
            shared.event(ip, "bad first frame", format_args!("{e}"));
            return None;
        }
    };
    let hello = *hs.hello();
    wr.write_all(&out[..n]).await.ok()?;
    let len = match read_frame(&mut rd, &mut buf).await? {
        Ok(n) => n,
        Err(e) => {
            shared.event(ip, "bad handshake frame", format_args!("{e}"));
            return None;
        }
    };
    let verified = match hs.on_auth(&buf[..len]) {
        Ok(v) => v,
        Err(e @ protocol::session::HandshakeError::AuthFailed) => {
            shared
                .counters
                .auth_failures
                .fetch_add(1, Ordering::Relaxed);
            let wait = shared.auth_failed(ip);
            shared.event(
                ip,
                "authentication failed",
                format_args!("{e}; back-off {} ms", wait.as_millis()),
            );
            if let Ok(n) = protocol::session::encode_auth_failure(&mut out) {
                let _ = wr.write_all(&out[..n]).await;
            }
            return None;
        }
        Err(e) => {
            shared.event(ip, "bad handshake frame", format_args!("{e}"));
            return None;
        }
    };
    shared.peer(ip, |p| {
        p.failures = 0;
        p.backoff_until = None;
    });
    if shared.sessions.load(Ordering::SeqCst) >= shared.cfg.max_clients {
        shared.event(ip, "too many sessions", format_args!("refused"));
        send_plain(&mut wr, &reject(RejectReason::TooManyClients)).await;
        return None;
    }
    let granted = if hello.role == Role::Commander && shared.take_lease(id) {
        Role::Commander
    } else {
        Role::Observer
    };
    let (session, n) = verified.finish(granted, &mut out).ok()?;
    if wr.write_all(&out[..n]).await.is_err() {
        if granted == Role::Commander {
            shared.release_lease(id);
        }
        return None;
    }
    Some(Established {
        rd,
        wr,
        sealer: session.tx,
        opener: session.rx,
        granted,
        status_rate_hz: hello.status_rate_hz,
        id,
    })
}

struct Session<'a> {
    shared: &'a ServerShared,
    peer: SocketAddr,
    out: mpsc::Sender<Message>,
    commander: bool,
    id: u64,
}

impl Session<'_> {
    async fn send(&self, msg: Message) -> bool {
        self.out.send(msg).await.is_ok()
    }

    async fn nack(&self, seq: u64, request: MsgType, code: NackCode) -> bool {
        self.send(Message::Nack(Nack {
            request_seq: seq,
            request,
            code,
        }))
        .await
    }

    /// Posts an action and waits (up to 250 ms) for the loop to process it.
    async fn action(&self, action: Action) -> (ActionResult, f64, f64) {
        let snap = self.shared.update(|s| {
            s.action_seq = s.action_seq.wrapping_add(1);
            s.action = action;
            s.alive = s.alive.wrapping_add(1);
        });
        for _ in 0..250 {
            let st = self.shared.status();
            if st.action_ack == snap.action_seq {
                return (st.action_result, st.param_value, st.param_old);
            }
            if !st.running {
                break;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        (ActionResult::Refused(NackCode::Timeout), 0.0, 0.0)
    }

    /// Handles one message of an authenticated session; returns false to close.
    async fn command(&mut self, seq: u64, msg: Message) -> bool {
        let t = msg.msg_type();
        let ip = self.peer.ip();
        let is_command = matches!(
            msg,
            Message::Arm
                | Message::Disarm
                | Message::ResetFault
                | Message::Home(_)
                | Message::Setpoints(_)
                | Message::Heartbeat(_)
                | Message::SetParam(_)
                | Message::GetParam(_)
        );
        if !is_command {
            return self.nack(seq, t, NackCode::Unsupported).await;
        }
        if !self.commander {
            self.shared
                .counters
                .observer_commands
                .fetch_add(1, Ordering::Relaxed);
            self.shared.event(
                ip,
                "command refused (no lease)",
                format_args!("{t:?} from {}", self.peer),
            );
            return self.nack(seq, t, NackCode::NotLeaseHolder).await;
        }
        let action = match msg {
            Message::Heartbeat(_) => {
                self.shared.update(|s| s.alive = s.alive.wrapping_add(1));
                return true;
            }
            Message::Setpoints(sp) => {
                let st = self.shared.status();
                // Even a refused setpoint proves the commander alive.
                self.shared.update(|s| s.alive = s.alive.wrapping_add(1));
                let full = match self.shared.check_setpoint(&sp, &st) {
                    Ok(f) => f,
                    Err(code) => {
                        self.shared
                            .counters
                            .refused_setpoints
                            .fetch_add(1, Ordering::Relaxed);
                        self.shared.event(
                            ip,
                            "setpoint refused",
                            format_args!("{code:?} (setpoint {})", sp.seq),
                        );
                        return self.nack(seq, t, code).await;
                    }
                };
                let mut g = self.shared.commands();
                let c = &mut *g;
                c.last_target = Some(full);
                c.last_accept = Some(Instant::now());
                c.snap.targets = full;
                c.snap.target_mask = sp.axis_mask;
                c.snap.host_setpoint_seq = sp.seq;
                c.snap.setpoint_seq = c.snap.setpoint_seq.wrapping_add(1);
                c.snap.alive = c.snap.alive.wrapping_add(1);
                c.writer.publish(&c.snap);
                return true;
            }
            Message::Arm => Action::Arm,
            Message::Disarm => Action::Disarm,
            Message::ResetFault => Action::ResetFault,
            Message::Home(h) => Action::Home(h.axis_mask),
            Message::GetParam(p) => Action::GetParam(p),
            Message::SetParam(p) => Action::SetParam(p.param, p.value),
            _ => return self.nack(seq, t, NackCode::Unsupported).await,
        };
        let (result, value, old) = self.action(action).await;
        match (result, msg) {
            (ActionResult::Ok, Message::GetParam(p)) => {
                self.send(Message::ParamValue(ParamValue { param: p, value }))
                    .await
            }
            (ActionResult::Ok, Message::SetParam(p)) => {
                log(format_args!(
                    "{}: SetParam axis {} {:?}: {old} -> {value}",
                    self.peer, p.param.axis, p.param.id
                ));
                self.send(Message::ParamValue(ParamValue {
                    param: p.param,
                    value,
                }))
                .await
            }
            (ActionResult::Ok, _) => {
                self.send(Message::Ack(Ack {
                    request_seq: seq,
                    request: t,
                }))
                .await
            }
            (ActionResult::Refused(code), Message::SetParam(p)) => {
                self.shared.event(
                    ip,
                    "SetParam refused",
                    format_args!(
                        "axis {} {:?} = {}: {code:?}",
                        p.param.axis, p.param.id, p.value
                    ),
                );
                self.nack(seq, t, code).await
            }
            (ActionResult::Refused(code), _) => self.nack(seq, t, code).await,
        }
    }
}

/// Why a session ended.
enum End {
    Closed,
    BadFrame(DecodeError),
    Silent(Duration),
    CommTimeout,
    Shutdown,
}

async fn run_session(
    shared: Arc<ServerShared>,
    est: Established,
    peer: SocketAddr,
    mut shutdown: watch::Receiver<bool>,
) {
    let Established {
        mut rd,
        wr,
        sealer,
        mut opener,
        granted,
        status_rate_hz,
        id,
    } = est;
    let ip = peer.ip();
    let (tx, rx) = mpsc::channel::<Message>(OUT_QUEUE);
    let writer = tokio::spawn(writer_task(wr, sealer, rx));
    let mut s = Session {
        shared: &shared,
        peer,
        out: tx.clone(),
        commander: granted == Role::Commander,
        id,
    };
    log(format_args!("{peer}: authenticated as {granted:?}"));

    // Status stream; a full queue drops a status (the counter skips, which is allowed).
    let rate = status_rate_hz.min(shared.cfg.max_status_rate_hz);
    let ticker = (rate > 0).then(|| {
        let sh = shared.clone();
        let tx2 = tx.clone();
        tokio::spawn(async move {
            let mut iv = tokio::time::interval(Duration::from_nanos(1_000_000_000 / rate as u64));
            iv.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            loop {
                iv.tick().await;
                let st = sh.status().status;
                match tx2.try_send(Message::Status(st)) {
                    Ok(()) | Err(mpsc::error::TrySendError::Full(_)) => {}
                    Err(mpsc::error::TrySendError::Closed(_)) => break,
                }
            }
        })
    });

    let silence = shared.comm_timeout.mul_f64(shared.cfg.lease_silence_factor);
    let mut last_valid = Instant::now();
    // A CommTimeout fault counts against this commander only if it latched during its
    // lease (a new commander takes over a faulted robot to reset it).
    let mut comm_fault_clear = shared.status().status.fault != FaultCode::CommTimeout;
    let mut watch_tick = tokio::time::interval(Duration::from_millis(20));
    watch_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut buf = [0u8; MAX_FRAME];
    let end = loop {
        let frame = tokio::select! {
            f = read_frame(&mut rd, &mut buf) => f,
            _ = shutdown.changed() => break End::Shutdown,
            _ = watch_tick.tick(), if s.commander => {
                let st = shared.status().status;
                if st.fault != FaultCode::CommTimeout {
                    comm_fault_clear = true;
                } else if comm_fault_clear {
                    break End::CommTimeout;
                }
                let quiet = last_valid.elapsed();
                if quiet >= silence {
                    break End::Silent(quiet);
                }
                continue;
            }
        };
        let len = match frame {
            None => break End::Closed,
            Some(Err(e)) => break End::BadFrame(e),
            Some(Ok(n)) => n,
        };
        match opener.open(&buf[..len]) {
            Ok((f, _)) => {
                last_valid = Instant::now();
                if !s.command(f.counter, f.message).await {
                    break End::Closed;
                }
            }
            Err(e) => break End::BadFrame(e),
        }
    };
    if let Some(t) = ticker {
        t.abort();
    }
    match end {
        End::BadFrame(e) => {
            shared.counters.bad_frames.fetch_add(1, Ordering::Relaxed);
            shared.event(
                ip,
                "session ended by an invalid frame",
                format_args!("{e} ({peer})"),
            );
        }
        End::Silent(d) => {
            shared
                .counters
                .leases_revoked
                .fetch_add(1, Ordering::Relaxed);
            log(format_args!(
                "{peer}: commander silent for {} ms; lease released",
                d.as_millis()
            ));
        }
        End::CommTimeout => {
            shared
                .counters
                .leases_revoked
                .fetch_add(1, Ordering::Relaxed);
            log(format_args!(
                "{peer}: communication timeout latched; lease released"
            ));
        }
        End::Shutdown => {
            // The loop has stopped (Fault Shutdown, PWM zero): the last word.
            let mut st = shared.status().status;
            st.fault = FaultCode::Shutdown;
            st.state = State::Fault;
            let _ =
                tokio::time::timeout(Duration::from_millis(100), s.send(Message::Status(st))).await;
        }
        End::Closed => {}
    }
    if s.commander && shared.release_lease(s.id) {
        log(format_args!("{peer}: commander left; lease released"));
    }
    drop(s);
    drop(tx);
    let _ = tokio::time::timeout(Duration::from_millis(200), writer).await;
}

/// Refuses a connection at the door: counted, logged (rate-limited), answered with a
/// Reject so a legitimate client can say why.
async fn refuse(
    shared: &ServerShared,
    stream: tokio::net::TcpStream,
    peer: SocketAddr,
    why: &'static str,
    reason: RejectReason,
) {
    shared
        .counters
        .refused_connections
        .fetch_add(1, Ordering::Relaxed);
    shared.event(peer.ip(), why, format_args!("connection {peer} refused"));
    let (_, mut wr) = stream.into_split();
    send_plain(&mut wr, &reject(reason)).await;
}

/// One accepted socket: handshake pool, then session.
async fn connection(
    shared: Arc<ServerShared>,
    stream: tokio::net::TcpStream,
    peer: SocketAddr,
    shutdown: watch::Receiver<bool>,
) {
    let ip = peer.ip();
    let id = shared.next_id.fetch_add(1, Ordering::Relaxed);
    if shared.in_backoff(ip) {
        return refuse(
            &shared,
            stream,
            peer,
            "authentication back-off",
            RejectReason::Backoff,
        )
        .await;
    }
    let Some((hello_seen, evict)) = shared.admit(id, ip) else {
        return refuse(
            &shared,
            stream,
            peer,
            "handshake pool full",
            RejectReason::Busy,
        )
        .await;
    };
    let deadline = Duration::from_millis(shared.cfg.handshake_timeout_ms);
    let est = tokio::select! {
        r = tokio::time::timeout(deadline, handshake(&shared, stream, peer, id, &hello_seen)) => match r {
            Ok(e) => e,
            Err(_) => {
                shared.event(ip, "handshake deadline", format_args!("{} ms ({peer})", deadline.as_millis()));
                None
            }
        },
        _ = evict.notified() => {
            shared.event(ip, "idle connection evicted", format_args!("{peer}"));
            None
        }
    };
    shared.leave_pool(id, ip);
    let Some(est) = est else {
        shared
            .counters
            .handshake_failures
            .fetch_add(1, Ordering::Relaxed);
        return;
    };
    shared.counters.sessions.fetch_add(1, Ordering::Relaxed);
    shared.sessions.fetch_add(1, Ordering::SeqCst);
    run_session(shared.clone(), est, peer, shutdown).await;
    shared.sessions.fetch_sub(1, Ordering::SeqCst);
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
                        connection(sh.clone(), stream, peer, sd).await;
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
