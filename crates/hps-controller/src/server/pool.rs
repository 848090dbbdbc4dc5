//! Admission of connections: per-address bookkeeping and authentication back-off, the
//! handshake pool (with eviction of idle connections), and the path of one accepted
//! socket through the pool into a session.

use super::ServerShared;
use super::handshake::{handshake, reject, send_plain};
use super::session::run_session;
use protocol::RejectReason;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tokio::sync::{Notify, watch};

/// Per-address bookkeeping: failed authentications (back-off), unauthenticated
/// connections, and the rate limiter of log lines.
#[derive(Debug, Default)]
pub(super) struct Peer {
    pub(super) failures: u32,
    pub(super) backoff_until: Option<Instant>,
    pub(super) last_seen: Option<Instant>,
    pub(super) pending: usize,
    /// Kinds logged in full during the current second, and the count suppressed.
    pub(super) logged: Vec<(&'static str, u32)>,
}

/// Most addresses tracked at once; beyond, the stalest is forgotten.
const MAX_PEERS: usize = 1024;

pub(super) struct PendingEntry {
    pub(super) id: u64,
    pub(super) ip: IpAddr,
    pub(super) hello_seen: Arc<AtomicBool>,
    pub(super) evict: Arc<Notify>,
}

impl ServerShared {
    pub(super) fn peer<T>(&self, ip: IpAddr, f: impl FnOnce(&mut Peer) -> T) -> T {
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

    pub(super) fn auth_failed(&self, ip: IpAddr) -> Duration {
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

    pub(super) fn in_backoff(&self, ip: IpAddr) -> bool {
        self.peer(ip, |p| p.backoff_until.is_some_and(|t| Instant::now() < t))
    }

    /// Admits a connection into the handshake pool, evicting the oldest idle one when
    /// full; `None` when it cannot be admitted.
    pub(super) fn admit(&self, id: u64, ip: IpAddr) -> Option<(Arc<AtomicBool>, Arc<Notify>)> {
        let mut pool = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        let from_peer = pool.iter().filter(|e| e.ip == ip).count();
        let reserved = self.host_address == Some(ip);
        if reserved
            && from_peer < self.cfg.max_pending_per_peer
            && pool.len() >= self.cfg.max_pending
        {
            // The configured host always gets in: the oldest handshake of another
            // address makes room, idle or not.
            let idx = pool
                .iter()
                .position(|e| !e.hello_seen.load(Ordering::Relaxed) && e.ip != ip)
                .or_else(|| pool.iter().position(|e| e.ip != ip))?;
            let e = pool.remove(idx);
            e.evict.notify_one();
        } else if from_peer >= self.cfg.max_pending_per_peer {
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

    pub(super) fn leave_pool(&self, id: u64, ip: IpAddr) {
        let mut pool = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        pool.retain(|e| e.id != id);
        drop(pool);
        self.peer(ip, |p| p.pending = p.pending.saturating_sub(1));
    }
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
pub(super) async fn connection(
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
