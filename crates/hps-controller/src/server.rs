//! The network server (tokio, on threads other than the control loop).
//!
//! Per connection: `Hello` (version check; incompatible peers get `Reject` with the
//! reason) -> `Welcome` with a random challenge -> `Auth` (HMAC-SHA256 of the
//! pre-shared key, see [`protocol::auth`]) -> `AuthResult` with the granted role and the
//! board's own proof. Anything but `Auth` before that is refused (`Nack
//! NotAuthenticated`) and logged; a wrong tag closes the connection. One session at a
//! time holds the command lease; the others are observers, whose commands are refused
//! (`Nack NotLeaseHolder`) and logged. When the commander's link drops, the lease is
//! released at once and the loop holds, then disables after its grace period.
//!
//! The loop is reached only through wait-free triple buffers; the mutexes here are
//! shared between network tasks only.

use crate::N_AXES;
use crate::config::ServerConfig;
use crate::shared::{Action, ActionResult, CommandSnapshot, LoopStatus, TbReader, TbWriter};
use kinematics::{JointVector, RobotModel, mixing};
use protocol::{
    Ack, AuthResult, DecodeError, HEADER_LEN, MAX_FRAME, Message, MsgType, Nack, NackCode,
    PROTOCOL_VERSION, ParamValue, Reject, RejectReason, Role, Setpoints, State, Units, Welcome,
    auth, decode_frame, encode_frame, frame_len_from_header,
};
use std::io::Read;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio::net::tcp::OwnedReadHalf;
use tokio::sync::{mpsc, watch};

/// Counters of security-relevant events (also logged to stderr).
#[derive(Debug, Default)]
pub struct ServerCounters {
    /// Sessions accepted.
    pub sessions: AtomicU64,
    /// Failed authentications.
    pub auth_failures: AtomicU32,
    /// Commands refused because the session was not authenticated.
    pub unauthenticated_commands: AtomicU32,
    /// Commands refused because the session did not hold the lease.
    pub observer_commands: AtomicU32,
    /// Malformed frames received.
    pub malformed_frames: AtomicU32,
}

/// State shared by the sessions.
pub struct ServerShared {
    cfg: ServerConfig,
    key: Vec<u8>,
    model: RobotModel,
    commands: Mutex<(TbWriter<CommandSnapshot>, CommandSnapshot)>,
    status: Mutex<TbReader<LoopStatus>>,
    lease: Mutex<Option<u64>>,
    clients: AtomicUsize,
    enabled_mask: u8,
    require_homing: bool,
    next_id: AtomicU64,
    /// Event counters.
    pub counters: ServerCounters,
}

impl ServerShared {
    /// Shared state over the loop's buffers. `enabled_mask` and `require_homing` are
    /// the control configuration's (for the Welcome and setpoint checks).
    pub fn new(
        cfg: ServerConfig,
        key: Vec<u8>,
        model: RobotModel,
        enabled_mask: u8,
        require_homing: bool,
        commands: TbWriter<CommandSnapshot>,
        status: TbReader<LoopStatus>,
    ) -> Arc<Self> {
        Arc::new(ServerShared {
            cfg,
            key,
            model,
            commands: Mutex::new((commands, CommandSnapshot::default())),
            status: Mutex::new(status),
            lease: Mutex::new(None),
            clients: AtomicUsize::new(0),
            enabled_mask,
            require_homing,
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

    fn update(&self, f: impl FnOnce(&mut CommandSnapshot)) -> CommandSnapshot {
        let mut g = match self.commands.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        let (w, snap) = &mut *g;
        f(snap);
        w.publish(snap);
        *snap
    }

    fn take_lease(&self, id: u64) -> bool {
        let mut l = self.lease.lock().unwrap_or_else(|p| p.into_inner());
        if l.is_none() {
            *l = Some(id);
            drop(l);
            self.update(|s| {
                s.lease_active = true;
                s.alive = s.alive.wrapping_add(1);
            });
            true
        } else {
            false
        }
    }

    fn release_lease(&self, id: u64) {
        let mut l = self.lease.lock().unwrap_or_else(|p| p.into_inner());
        if *l == Some(id) {
            *l = None;
            drop(l);
            self.update(|s| s.lease_active = false);
        }
    }
}

fn log(msg: std::fmt::Arguments<'_>) {
    eprintln!("hps-controller: {msg}");
}

fn random_bytes<const N: usize>() -> [u8; N] {
    let mut b = [0u8; N];
    if std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut b))
        .is_err()
    {
        // Never reached on Linux; still unpredictable enough to differ per session.
        let t = crate::clock::MonotonicClock::read().to_le_bytes();
        for (i, v) in b.iter_mut().enumerate() {
            *v = t[i % 8] ^ (i as u8).wrapping_mul(151);
        }
    }
    b
}

type Out = mpsc::Sender<Vec<u8>>;

struct Session {
    shared: Arc<ServerShared>,
    peer: SocketAddr,
    out: Out,
    /// Frame sequence numbers of this session's outgoing frames (shared with the
    /// status ticker so they increase monotonically).
    seq: Arc<AtomicU32>,
    commander: bool,
}

impl Session {
    async fn send(&mut self, msg: &Message) -> bool {
        let mut buf = [0u8; MAX_FRAME];
        let seq = self.seq.fetch_add(1, Ordering::Relaxed).wrapping_add(1);
        match encode_frame(seq, msg, &mut buf) {
            Ok(n) => self.out.send(buf[..n].to_vec()).await.is_ok(),
            Err(e) => {
                log(format_args!("cannot encode {:?}: {e}", msg.msg_type()));
                true
            }
        }
    }

    async fn nack(&mut self, seq: u32, request: MsgType, code: NackCode) -> bool {
        self.send(&Message::Nack(Nack {
            request_seq: seq,
            request,
            code,
        }))
        .await
    }

    /// Posts an action and waits (up to 250 ms) for the loop to process it.
    async fn action(&self, action: Action) -> (ActionResult, f64) {
        let snap = self.shared.update(|s| {
            s.action_seq = s.action_seq.wrapping_add(1);
            s.action = action;
            s.alive = s.alive.wrapping_add(1);
        });
        for _ in 0..250 {
            let st = self.shared.status();
            if st.action_ack == snap.action_seq {
                return (st.action_result, st.param_value);
            }
            if !st.running {
                break;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        (ActionResult::Refused(NackCode::Timeout), 0.0)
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
                let m = mixing::counts_from_joints(&self.shared.model, &q)
                    .map_err(|_| NackCode::OutOfRange)?;
                counts[..m.len()].copy_from_slice(&m);
                counts[N_AXES - 1] = sp.values[N_AXES - 1].round() as i64;
            }
        }
        Ok(counts)
    }

    /// Handles one command of an authenticated session; returns false to close.
    async fn command(&mut self, seq: u32, msg: Message) -> bool {
        let t = msg.msg_type();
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
        if is_command && !self.commander {
            self.shared
                .counters
                .observer_commands
                .fetch_add(1, Ordering::Relaxed);
            log(format_args!(
                "{}: {t:?} refused: session does not hold the command lease",
                self.peer
            ));
            return self.nack(seq, t, NackCode::NotLeaseHolder).await;
        }
        let action = match msg {
            Message::Heartbeat(_) => {
                self.shared.update(|s| s.alive = s.alive.wrapping_add(1));
                return true;
            }
            Message::Setpoints(sp) => {
                let st = self.shared.status();
                if !matches!(st.status.state, State::Enabled | State::Active) {
                    return self.nack(seq, t, NackCode::InvalidState).await;
                }
                let counts = match self.convert(&sp) {
                    Ok(c) => c,
                    Err(code) => return self.nack(seq, t, code).await,
                };
                for i in 0..N_AXES {
                    if sp.axis_mask & (1 << i) == 0 {
                        continue;
                    }
                    if !((st.soft_min[i])..=(st.soft_max[i])).contains(&(counts[i] as f64)) {
                        return self.nack(seq, t, NackCode::OutOfRange).await;
                    }
                    let used = self.shared.enabled_mask & (1 << i) != 0;
                    if self.shared.require_homing && used && st.status.homed_mask & (1 << i) == 0 {
                        return self.nack(seq, t, NackCode::NotHomed).await;
                    }
                }
                self.shared.update(|s| {
                    s.targets = counts;
                    s.target_mask = sp.axis_mask;
                    s.host_setpoint_seq = sp.seq;
                    s.setpoint_seq = s.setpoint_seq.wrapping_add(1);
                    s.alive = s.alive.wrapping_add(1);
                });
                return true;
            }
            Message::Arm => Action::Arm,
            Message::Disarm => Action::Disarm,
            Message::ResetFault => Action::ResetFault,
            Message::Home(h) => Action::Home(h.axis_mask),
            Message::GetParam(p) => Action::GetParam(p),
            Message::SetParam(p) => Action::SetParam(p.param, p.value),
            Message::Hello(_) | Message::Auth(_) => {
                return self.nack(seq, t, NackCode::InvalidState).await;
            }
            _ => return self.nack(seq, t, NackCode::Unsupported).await,
        };
        let (result, value) = self.action(action).await;
        match (result, msg) {
            (ActionResult::Ok, Message::GetParam(p)) => {
                self.send(&Message::ParamValue(ParamValue { param: p, value }))
                    .await
            }
            (ActionResult::Ok, Message::SetParam(p)) => {
                self.send(&Message::ParamValue(ParamValue {
                    param: p.param,
                    value,
                }))
                .await
            }
            (ActionResult::Ok, _) => {
                self.send(&Message::Ack(Ack {
                    request_seq: seq,
                    request: t,
                }))
                .await
            }
            (ActionResult::Refused(code), _) => self.nack(seq, t, code).await,
        }
    }
}

/// Reads one frame. `Ok(Err(e))` is a frame that failed semantic checks (its
/// boundaries are intact, the session may go on); `Err(())` ends the session.
async fn read_frame(
    rd: &mut OwnedReadHalf,
    buf: &mut [u8; MAX_FRAME],
) -> Result<Result<(u32, Message), (u32, DecodeError)>, ()> {
    rd.read_exact(&mut buf[..HEADER_LEN])
        .await
        .map_err(|_| ())?;
    let total = match frame_len_from_header(&buf[..HEADER_LEN]) {
        Ok(n) => n,
        Err(e) => return Ok(Err((0, e))),
    };
    rd.read_exact(&mut buf[HEADER_LEN..total])
        .await
        .map_err(|_| ())?;
    let seq = u32::from_le_bytes([buf[4], buf[5], buf[6], buf[7]]);
    Ok(match decode_frame(&buf[..total]) {
        Ok((f, _)) => Ok((f.seq, f.message)),
        Err(e) => Err((seq, e)),
    })
}

/// Framing errors desynchronise the stream; the session must end after them.
fn fatal(e: &DecodeError) -> bool {
    matches!(
        e,
        DecodeError::BadMagic
            | DecodeError::BadCrc { .. }
            | DecodeError::Oversized(_)
            | DecodeError::UnsupportedWireVersion(_)
    )
}

async fn session(
    shared: Arc<ServerShared>,
    stream: tokio::net::TcpStream,
    peer: SocketAddr,
    mut shutdown: watch::Receiver<bool>,
) {
    let _ = stream.set_nodelay(true);
    let (mut rd, mut wr) = stream.into_split();
    let (tx, mut rx) = mpsc::channel::<Vec<u8>>(64);
    let writer = tokio::spawn(async move {
        while let Some(b) = rx.recv().await {
            if wr.write_all(&b).await.is_err() {
                break;
            }
        }
        let _ = wr.shutdown().await;
    });
    let id = shared.next_id.fetch_add(1, Ordering::Relaxed);
    let mut s = Session {
        shared: shared.clone(),
        peer,
        out: tx.clone(),
        seq: Arc::new(AtomicU32::new(0)),
        commander: false,
    };
    let mut buf = [0u8; MAX_FRAME];
    let hs = Duration::from_millis(shared.cfg.handshake_timeout_ms);

    let result = tokio::time::timeout(hs, async {
        // Hello.
        let hello = match read_frame(&mut rd, &mut buf).await {
            Ok(Ok((_, Message::Hello(h)))) => h,
            Ok(_) => {
                s.send(&Message::Reject(Reject {
                    reason: RejectReason::ExpectedHello,
                    version: PROTOCOL_VERSION,
                }))
                .await;
                return None;
            }
            Err(()) => return None,
        };
        if hello.version.major != PROTOCOL_VERSION.major {
            log(format_args!(
                "{peer}: rejected protocol {}.{}",
                hello.version.major, hello.version.minor
            ));
            s.send(&Message::Reject(Reject {
                reason: RejectReason::VersionMismatch,
                version: PROTOCOL_VERSION,
            }))
            .await;
            return None;
        }
        if shared.clients.load(Ordering::SeqCst) > shared.cfg.max_clients {
            s.send(&Message::Reject(Reject {
                reason: RejectReason::TooManyClients,
                version: PROTOCOL_VERSION,
            }))
            .await;
            return None;
        }
        let challenge: [u8; 32] = random_bytes();
        let enabled_mask = shared.enabled_mask;
        s.send(&Message::Welcome(Welcome {
            version: PROTOCOL_VERSION,
            challenge,
            n_axes: N_AXES as u8,
            enabled_mask,
        }))
        .await;
        // Auth; anything else before it is refused and logged.
        loop {
            match read_frame(&mut rd, &mut buf).await {
                Ok(Ok((_, Message::Auth(a)))) => {
                    if !auth::verify_host_mac(
                        &shared.key,
                        &challenge,
                        &hello.client_nonce,
                        hello.role,
                        &a.mac,
                    ) {
                        shared
                            .counters
                            .auth_failures
                            .fetch_add(1, Ordering::Relaxed);
                        log(format_args!("{peer}: authentication failed"));
                        s.send(&Message::AuthResult(AuthResult {
                            ok: false,
                            granted: Role::Observer,
                            board_mac: [0; 32],
                        }))
                        .await;
                        return None;
                    }
                    let granted = if hello.role == Role::Commander && shared.take_lease(id) {
                        Role::Commander
                    } else {
                        Role::Observer
                    };
                    let board_mac =
                        auth::board_mac(&shared.key, &challenge, &hello.client_nonce, granted);
                    s.send(&Message::AuthResult(AuthResult {
                        ok: true,
                        granted,
                        board_mac,
                    }))
                    .await;
                    return Some((hello, granted));
                }
                Ok(Ok((seq, m))) => {
                    shared
                        .counters
                        .unauthenticated_commands
                        .fetch_add(1, Ordering::Relaxed);
                    log(format_args!(
                        "{peer}: unauthenticated {:?} refused",
                        m.msg_type()
                    ));
                    s.nack(seq, m.msg_type(), NackCode::NotAuthenticated).await;
                }
                Ok(Err((seq, e))) => {
                    shared
                        .counters
                        .malformed_frames
                        .fetch_add(1, Ordering::Relaxed);
                    s.nack(seq, MsgType::Nack, NackCode::Malformed).await;
                    if fatal(&e) {
                        return None;
                    }
                }
                Err(()) => return None,
            }
        }
    })
    .await;

    let Ok(Some((hello, granted))) = result else {
        drop(s);
        drop(tx);
        let _ = writer.await;
        return;
    };
    s.commander = granted == Role::Commander;
    log(format_args!("{peer}: authenticated as {granted:?}"));

    // Status stream.
    let rate = hello.status_rate_hz.min(shared.cfg.max_status_rate_hz);
    let ticker = if rate > 0 {
        let sh = shared.clone();
        let tx2 = tx.clone();
        let seq_ctr = s.seq.clone();
        Some(tokio::spawn(async move {
            let mut iv = tokio::time::interval(Duration::from_nanos(1_000_000_000 / rate as u64));
            iv.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            loop {
                iv.tick().await;
                let st = sh.status().status;
                let mut b = [0u8; MAX_FRAME];
                let seq = seq_ctr.fetch_add(1, Ordering::Relaxed).wrapping_add(1);
                if let Ok(n) = encode_frame(seq, &Message::Status(st), &mut b) {
                    match tx2.try_send(b[..n].to_vec()) {
                        Ok(()) | Err(mpsc::error::TrySendError::Full(_)) => {}
                        Err(mpsc::error::TrySendError::Closed(_)) => break,
                    }
                }
            }
        }))
    } else {
        None
    };

    loop {
        let frame = tokio::select! {
            f = read_frame(&mut rd, &mut buf) => f,
            _ = shutdown.changed() => break,
        };
        match frame {
            Ok(Ok((seq, msg))) => {
                if !s.command(seq, msg).await {
                    break;
                }
            }
            Ok(Err((seq, e))) => {
                shared
                    .counters
                    .malformed_frames
                    .fetch_add(1, Ordering::Relaxed);
                log(format_args!("{peer}: malformed frame: {e}"));
                s.nack(seq, MsgType::Nack, NackCode::Malformed).await;
                if fatal(&e) {
                    break;
                }
            }
            Err(()) => break, // EOF or socket error: clean end of session
        }
    }
    if s.commander {
        shared.release_lease(id);
        log(format_args!("{peer}: commander left; lease released"));
    }
    if let Some(t) = ticker {
        t.abort();
    }
    drop(s);
    drop(tx);
    let _ = writer.await;
}

/// Accepts connections until `shutdown` turns true.
pub async fn serve(
    shared: Arc<ServerShared>,
    listener: TcpListener,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut tasks = tokio::task::JoinSet::new();
    loop {
        tokio::select! {
            r = listener.accept() => match r {
                Ok((stream, peer)) => {
                    shared.counters.sessions.fetch_add(1, Ordering::Relaxed);
                    let sh = shared.clone();
                    let sd = shutdown.clone();
                    sh.clients.fetch_add(1, Ordering::SeqCst);
                    tasks.spawn(async move {
                        session(sh.clone(), stream, peer, sd).await;
                        sh.clients.fetch_sub(1, Ordering::SeqCst);
                    });
                }
                Err(e) => {
                    log(format_args!("accept: {e}"));
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
            },
            _ = shutdown.changed() => break,
            Some(_) = tasks.join_next(), if !tasks.is_empty() => {}
        }
    }
    tasks.shutdown().await;
}
