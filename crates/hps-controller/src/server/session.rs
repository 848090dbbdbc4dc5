//! An authenticated session: the writer task that seals outgoing frames, the commands
//! of the lease holder, the status stream, and how a session ends.

use super::handshake::{Established, read_frame};
use super::{ServerShared, log};
use crate::shared::{Action, ActionResult};
use protocol::session::Sealer;
use protocol::{
    Ack, DecodeError, FaultCode, MAX_FRAME, Message, MsgType, Nack, NackCode, ParamId, ParamValue,
    Role, State,
};
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tokio::io::AsyncWriteExt;
use tokio::net::tcp::OwnedWriteHalf;
use tokio::sync::{mpsc, watch};

/// A writer task owns the socket's write half and the session's sealer, so frames are
/// sealed in the order they are written (the counter never goes backwards on the wire).
/// Replies go through a bounded queue (memory per connection is fixed; a peer that lets
/// it fill is not reading, and its session ends); the status stream through a single
/// slot, latest wins, so statuses never take a reply's place nor pile up.
const OUT_QUEUE: usize = 16;

/// Longest wait for room in the reply queue before the peer counts as not reading.
const REPLY_WAIT: Duration = Duration::from_millis(250);

async fn writer_task(
    mut wr: OwnedWriteHalf,
    mut sealer: Sealer,
    mut rx: mpsc::Receiver<Message>,
    mut status: watch::Receiver<Option<protocol::Status>>,
) {
    let mut buf = [0u8; MAX_FRAME];
    // The stream ends (no ticker: a status rate of 0, or the session ending) without
    // ending the replies.
    let mut streaming = true;
    loop {
        let msg = tokio::select! {
            biased;
            m = rx.recv() => match m {
                Some(m) => m,
                None => break,
            },
            changed = status.changed(), if streaming => {
                if changed.is_err() {
                    streaming = false;
                    continue;
                }
                let latest = *status.borrow_and_update();
                match latest {
                    Some(st) => Message::Status(st),
                    None => continue,
                }
            }
        };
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

struct Session<'a> {
    shared: &'a ServerShared,
    peer: SocketAddr,
    out: mpsc::Sender<Message>,
    commander: bool,
    id: u64,
    /// The reply queue was full: the peer does not read.
    not_reading: AtomicBool,
}

impl Session<'_> {
    /// Queues a reply, waiting at most [`REPLY_WAIT`] for room: a session never blocks
    /// on its peer's socket for longer (its lease watch must keep running). A queue that
    /// stays full means the peer does not read: the reply is dropped and the session ends.
    async fn send(&self, msg: Message) -> bool {
        match self.out.try_send(msg) {
            Ok(()) => true,
            Err(mpsc::error::TrySendError::Full(msg)) => {
                match tokio::time::timeout(REPLY_WAIT, self.out.send(msg)).await {
                    Ok(r) => r.is_ok(),
                    Err(_) => {
                        self.not_reading.store(true, Ordering::Relaxed);
                        false
                    }
                }
            }
            Err(mpsc::error::TrySendError::Closed(_)) => false,
        }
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
                self.shared.accept_setpoint(&sp, full);
                // Acknowledged at once, not at the next status tick: the host measures
                // its setpoint latency from this answer.
                return self
                    .send(Message::Ack(Ack {
                        request_seq: seq,
                        request: t,
                    }))
                    .await;
            }
            Message::Arm => Action::Arm,
            Message::Disarm => Action::Disarm,
            Message::ResetFault => Action::ResetFault,
            Message::Home(h) => Action::Home(h.axis_mask),
            Message::GetParam(p) => Action::GetParam(p),
            Message::SetParam(p) => Action::SetParam(p.param, p.value),
            _ => return self.nack(seq, t, NackCode::Unsupported).await,
        };
        let before = self.shared.status().status.state;
        let (result, value, old) = self.action(action).await;
        // The loop re-seeded its targets: the step limit starts again from them.
        let reseeded = match action {
            Action::Arm => before == State::Disabled,
            Action::ResetFault => before == State::Fault,
            Action::Disarm | Action::Home(_) => true,
            _ => false,
        };
        if result == ActionResult::Ok && reseeded {
            self.shared.reset_step_reference();
        }
        match (result, msg) {
            (ActionResult::Ok, Message::GetParam(p)) => {
                self.send(Message::ParamValue(ParamValue { param: p, value }))
                    .await
            }
            (ActionResult::Ok, Message::SetParam(p)) => {
                self.shared.event(
                    self.peer.ip(),
                    set_param_kind(p.param.id),
                    format_args!(
                        "axis {} {:?}: {old} -> {value} ({})",
                        p.param.axis, p.param.id, self.peer
                    ),
                );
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
    NotReading,
    BadFrame(DecodeError),
    Silent(Duration),
    CommTimeout,
    Shutdown,
}

pub(super) async fn run_session(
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
    let (status_tx, status_rx) = watch::channel(None);
    let mut writer = tokio::spawn(writer_task(wr, sealer, rx, status_rx));
    let mut s = Session {
        shared: &shared,
        peer,
        out: tx.clone(),
        commander: granted == Role::Commander,
        id,
        not_reading: AtomicBool::new(false),
    };
    shared.event(
        ip,
        match granted {
            Role::Commander => "authenticated as Commander",
            Role::Observer => "authenticated as Observer",
        },
        format_args!("{peer}"),
    );

    // Status stream: the latest status replaces one the writer has not sent yet (the
    // counter skips, which is allowed).
    let rate = status_rate_hz.min(shared.cfg.max_status_rate_hz);
    let ticker = (rate > 0).then(|| {
        let sh = shared.clone();
        tokio::spawn(async move {
            let mut iv = tokio::time::interval(Duration::from_nanos(1_000_000_000 / rate as u64));
            iv.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            loop {
                iv.tick().await;
                if status_tx.send(Some(sh.status().status)).is_err() {
                    break;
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
                    break if s.not_reading.load(Ordering::Relaxed) {
                        End::NotReading
                    } else {
                        End::Closed
                    };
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
        End::NotReading => {
            shared.event(
                ip,
                "session ended: the peer does not read",
                format_args!("{OUT_QUEUE} replies unsent ({peer})"),
            );
        }
        End::Closed => {}
    }
    if s.commander && shared.release_lease(s.id) {
        shared.event(ip, "commander left; lease released", format_args!("{peer}"));
    }
    drop(s);
    drop(tx);
    // The writer may be stuck on a peer that does not read: it gets 200 ms to flush,
    // then the socket is dropped.
    if tokio::time::timeout(Duration::from_millis(200), &mut writer)
        .await
        .is_err()
    {
        writer.abort();
    }
}

/// The log kind of a parameter change: one per parameter, so a change of one (a safety
/// limit) is never summarised into the changes of another (a gain) in the same second.
fn set_param_kind(id: ParamId) -> &'static str {
    match id {
        ParamId::Kp => "SetParam Kp",
        ParamId::Ki => "SetParam Ki",
        ParamId::Kd => "SetParam Kd",
        ParamId::DerivativeFilter => "SetParam DerivativeFilter",
        ParamId::Kff => "SetParam Kff",
        ParamId::IntegratorLimit => "SetParam IntegratorLimit",
        ParamId::MaxDuty => "SetParam MaxDuty",
        ParamId::VelocityLimit => "SetParam VelocityLimit",
        ParamId::AccelerationLimit => "SetParam AccelerationLimit",
        ParamId::SoftMin => "SetParam SoftMin",
        ParamId::SoftMax => "SetParam SoftMax",
        ParamId::FollowingErrorLimit => "SetParam FollowingErrorLimit",
        ParamId::CurrentLimit => "SetParam CurrentLimit",
        ParamId::CommTimeout => "SetParam CommTimeout",
        ParamId::CommGrace => "SetParam CommGrace",
    }
}
