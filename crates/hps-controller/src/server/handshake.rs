//! The handshake of one connection (Hello, Welcome, Auth, AuthResult) up to an
//! established session, and the frame I/O it shares with the session.

use super::{ServerShared, log};
use crate::N_AXES;
use protocol::session::{BoardAwaitAuth, BoardRefusal, NONCE_LEN, Opener, Sealer};
use protocol::{
    DecodeError, HEADER_LEN, MAX_FRAME, Message, PROTOCOL_VERSION, Reject, RejectReason, Role,
    encode_plain, parse_header,
};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};

/// Reads exactly one frame's bytes into `buf`; returns its length, or `None` when the
/// stream ended. Header errors return the error (the stream cannot be resynchronised).
pub(super) async fn read_frame(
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

pub(super) async fn send_plain(wr: &mut OwnedWriteHalf, msg: &Message) {
    let mut b = [0u8; MAX_FRAME];
    if let Ok(n) = encode_plain(msg, &mut b) {
        let _ = wr.write_all(&b[..n]).await;
    }
}

pub(super) fn reject(reason: RejectReason) -> Message {
    Message::Reject(Reject {
        reason,
        version: PROTOCOL_VERSION,
    })
}

/// Result of a completed handshake.
pub(super) struct Established {
    pub(super) rd: OwnedReadHalf,
    pub(super) wr: OwnedWriteHalf,
    pub(super) sealer: Sealer,
    pub(super) opener: Opener,
    pub(super) granted: Role,
    pub(super) status_rate_hz: u16,
    pub(super) id: u64,
}

/// The handshake of one connection, bounded by the caller's deadline.
pub(super) async fn handshake(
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
