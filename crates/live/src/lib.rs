//! A minimal Foxglove WebSocket server (protocol v1, subprotocol `foxglove.sdk.v1` or
//! the older `foxglove.websocket.v1`) on its own thread: it advertises a fixed list of
//! JSON channels with their JSON Schemas, takes the clients' `subscribe` and
//! `unsubscribe`, and sends each published message to the clients subscribed to its
//! channel as binary `messageData` (opcode 1, subscription id u32 LE, log time u64 LE ns,
//! the JSON payload).
//!
//! The owner calls [`LiveServer::publish`], which never waits: a full queue drops the
//! message and counts it. A client that has had unsent bytes for
//! [`LiveOptions::stall`] without taking any, or whose unsent bytes exceed
//! [`LiveOptions::max_pending_bytes`], does not read: it is dropped, never waited for.
//! The first and the last message of each [`LiveOptions::latched`] channel are kept and
//! sent to a client when it subscribes (static geometry and session information that are
//! published once).
//! Only `std` and `serde_json` (for the clients' requests).

pub mod ws;

use nonblock::{Conn, Queued};
use serde_json::{Value, json};
use std::io::{self, Write};
use std::net::{SocketAddr, TcpListener, ToSocketAddrs};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::time::Duration;

/// The subprotocols the server speaks, preferred first.
pub const PROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];

/// Largest opening handshake (bytes).
const MAX_HANDSHAKE: usize = 16 * 1024;

/// One advertised channel (JSON messages with a JSON Schema).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Channel {
    /// Topic.
    pub topic: String,
    /// Schema name.
    pub schema_name: String,
    /// The JSON Schema (text).
    pub schema: String,
}

/// Settings of a [`LiveServer`].
#[derive(Clone, Debug)]
pub struct LiveOptions {
    /// Name in `serverInfo`.
    pub name: String,
    /// Clients served at once; a further one is refused (HTTP 503).
    pub max_clients: usize,
    /// Unsent bytes after which a client is dropped (it does not read).
    pub max_pending_bytes: usize,
    /// How long a client may have unsent bytes without taking any before it is dropped.
    pub stall: Duration,
    /// Channels (indices) whose first and last messages a new subscriber gets at once.
    pub latched: Vec<usize>,
    /// Capacity of the publish queue (messages).
    pub queue: usize,
    /// How long the thread waits for a message before it looks at the sockets.
    pub poll: Duration,
}

impl Default for LiveOptions {
    fn default() -> Self {
        Self {
            name: "ctbot".into(),
            max_clients: 8,
            max_pending_bytes: 256 << 20,
            stall: Duration::from_secs(2),
            latched: Vec::new(),
            queue: 8192,
            poll: Duration::from_millis(1),
        }
    }
}

/// Counters of a server.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LiveStats {
    /// Clients with an open WebSocket now.
    pub clients: u64,
    /// Clients dropped because they did not read.
    pub stuck_clients: u64,
    /// Messages the owner could not queue (queue full).
    pub dropped: u64,
    /// Messages sent to subscribed clients.
    pub sent: u64,
}

#[derive(Default)]
struct Shared {
    clients: AtomicU64,
    stuck: AtomicU64,
    dropped: AtomicU64,
    sent: AtomicU64,
}

/// A running server; dropping it stops the thread and closes every socket.
pub struct LiveServer {
    addr: SocketAddr,
    tx: SyncSender<(usize, u64, Vec<u8>)>,
    channels: usize,
    shared: Arc<Shared>,
    _thread: nonblock::Thread,
}

impl LiveServer {
    /// Binds `addr` and starts the thread, advertising `channels` (ids from 1, in order).
    pub fn start(
        addr: impl ToSocketAddrs,
        channels: Vec<Channel>,
        opts: LiveOptions,
    ) -> io::Result<Self> {
        let (listener, addr) = nonblock::listen(addr)?;
        let (tx, rx) = sync_channel(opts.queue);
        let shared = Arc::new(Shared::default());
        let sh = shared.clone();
        let n = channels.len();
        let thread = nonblock::Thread::spawn("foxglove-live", move |stop| {
            let latched = opts.latched.iter().map(|&i| (i, None, None)).collect();
            Worker {
                listener,
                advertise: advertise(&channels),
                server_info: json!({
                    "op": "serverInfo",
                    "name": opts.name,
                    "capabilities": [],
                    "supportedEncodings": [],
                    "metadata": {},
                })
                .to_string(),
                channels: n,
                opts,
                shared: sh,
                clients: Vec::new(),
                scratch: Vec::new(),
                rtmp: vec![0u8; 16 * 1024],
                latched,
            }
            .run(rx, stop)
        })?;
        Ok(Self {
            addr,
            tx,
            channels: n,
            shared,
            _thread: thread,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Queues a JSON message of channel `index` (0-based, as given to [`Self::start`]) at
    /// `log_time_ns` (never waits); `false` when the queue is full or the index unknown.
    pub fn publish(&self, index: usize, log_time_ns: u64, json: &[u8]) -> bool {
        if index >= self.channels
            || self
                .tx
                .try_send((index, log_time_ns, json.to_vec()))
                .is_err()
        {
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        true
    }

    /// The counters.
    pub fn stats(&self) -> LiveStats {
        let s = &self.shared;
        LiveStats {
            clients: s.clients.load(Ordering::Relaxed),
            stuck_clients: s.stuck.load(Ordering::Relaxed),
            dropped: s.dropped.load(Ordering::Relaxed),
            sent: s.sent.load(Ordering::Relaxed),
        }
    }
}

fn advertise(channels: &[Channel]) -> String {
    let list: Vec<Value> = channels
        .iter()
        .enumerate()
        .map(|(i, c)| {
            json!({
                "id": i + 1,
                "topic": c.topic,
                "encoding": "json",
                "schemaName": c.schema_name,
                "schemaEncoding": "jsonschema",
                "schema": c.schema,
            })
        })
        .collect();
    json!({"op": "advertise", "channels": list}).to_string()
}

struct Client {
    conn: Conn,
    open: bool,
    /// (subscription id, channel index)
    subs: Vec<(u32, usize)>,
}

struct Worker {
    listener: TcpListener,
    advertise: String,
    server_info: String,
    channels: usize,
    opts: LiveOptions,
    shared: Arc<Shared>,
    clients: Vec<Client>,
    scratch: Vec<u8>,
    rtmp: Vec<u8>,
    /// First and last message of each latched channel.
    latched: Vec<Latched>,
}

/// A latched channel: its index, its first and its last message (log time, JSON).
type Latched = (usize, Option<(u64, Vec<u8>)>, Option<(u64, Vec<u8>)>);

fn message_data(sub: u32, t: u64, data: &[u8], out: &mut Vec<u8>) {
    let mut payload = Vec::with_capacity(13 + data.len());
    payload.push(1u8);
    payload.extend_from_slice(&sub.to_le_bytes());
    payload.extend_from_slice(&t.to_le_bytes());
    payload.extend_from_slice(data);
    ws::frame(ws::op::BINARY, &payload, out);
}

impl Client {
    fn queue(&mut self, bytes: &[u8], max: usize, stuck: &AtomicU64) -> bool {
        match self.conn.queue(bytes, max) {
            Queued::Yes => true,
            Queued::Stuck => {
                stuck.fetch_add(1, Ordering::Relaxed);
                false
            }
            Queued::Gone => false,
        }
    }

    fn text(&mut self, s: &str, max: usize, stuck: &AtomicU64) {
        let mut b = Vec::new();
        ws::frame(ws::op::TEXT, s.as_bytes(), &mut b);
        self.queue(&b, max, stuck);
    }
}

impl Worker {
    fn run(mut self, rx: Receiver<(usize, u64, Vec<u8>)>, stop: &AtomicBool) {
        let poll = self.opts.poll;
        nonblock::serve(&mut self, &rx, poll, stop);
        // Stopping: what was published still goes out (for up to a second).
        while let Ok(m) = rx.try_recv() {
            self.publish(m);
        }
        let until = std::time::Instant::now() + Duration::from_secs(1);
        while std::time::Instant::now() < until
            && self
                .clients
                .iter()
                .any(|c| c.conn.gone().is_none() && c.conn.pending() > 0)
        {
            self.write();
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

impl nonblock::Rounds for Worker {
    type Item = (usize, u64, Vec<u8>);

    fn accept(&mut self) {
        while let Ok((mut s, _)) = self.listener.accept() {
            if self.clients.len() >= self.opts.max_clients {
                let _ = s.write(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\n\r\n");
                continue;
            }
            if let Ok(conn) = Conn::new(s) {
                self.clients.push(Client {
                    conn,
                    open: false,
                    subs: Vec::new(),
                });
            }
        }
    }

    fn item(&mut self, m: (usize, u64, Vec<u8>)) {
        self.publish(m);
    }

    fn io(&mut self) {
        self.write();
        self.read();
        self.clients.retain(|c| c.conn.gone().is_none());
        let open = self.clients.iter().filter(|c| c.open).count();
        self.shared.clients.store(open as u64, Ordering::Relaxed);
    }
}

impl Worker {
    fn publish(&mut self, (index, t, data): (usize, u64, Vec<u8>)) {
        let max = self.opts.max_pending_bytes;
        if let Some(l) = self.latched.iter_mut().find(|l| l.0 == index) {
            if l.1.is_none() {
                l.1 = Some((t, data.clone()));
            } else {
                l.2 = Some((t, data.clone()));
            }
        }
        for c in &mut self.clients {
            for k in 0..c.subs.len() {
                let (sub, ch) = c.subs[k];
                if ch != index {
                    continue;
                }
                self.scratch.clear();
                message_data(sub, t, &data, &mut self.scratch);
                if c.queue(&self.scratch, max, &self.shared.stuck) {
                    self.shared.sent.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }

    fn write(&mut self) {
        let now = std::time::Instant::now();
        for c in &mut self.clients {
            if c.conn.flush(now, Some(self.opts.stall)) {
                self.shared.stuck.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    fn read(&mut self) {
        let max = self.opts.max_pending_bytes;
        for c in &mut self.clients {
            c.conn.fill(&mut self.rtmp);
            if !c.open {
                let rbuf = &mut c.conn.rbuf;
                let Some(end) = rbuf.windows(4).position(|w| w == b"\r\n\r\n") else {
                    if rbuf.len() > MAX_HANDSHAKE {
                        c.conn.close("handshake too large");
                    }
                    continue;
                };
                let req = String::from_utf8_lossy(&rbuf[..end]).into_owned();
                rbuf.drain(..end + 4);
                match ws::handshake(&req, &PROTOCOLS) {
                    Ok((resp, _)) => {
                        c.queue(resp.as_bytes(), max, &self.shared.stuck);
                        c.open = true;
                        c.text(&self.server_info, max, &self.shared.stuck);
                        c.text(&self.advertise, max, &self.shared.stuck);
                    }
                    Err(resp) => {
                        c.conn.finish(resp.as_bytes());
                        c.conn.close("not a Foxglove WebSocket client");
                    }
                }
            }
            let mut pos = 0;
            while c.conn.gone().is_none() {
                match ws::parse(&c.conn.rbuf[pos..]) {
                    Ok(None) => break,
                    Ok(Some((f, used))) => {
                        pos += used;
                        match f.opcode {
                            ws::op::TEXT => {
                                let before = c.subs.len();
                                request(c, &f.payload, self.channels);
                                // New subscribers of latched channels get what was kept.
                                for k in before..c.subs.len() {
                                    let (sub, ch) = c.subs[k];
                                    for (_, first, last) in
                                        self.latched.iter().filter(|l| l.0 == ch)
                                    {
                                        for (t, data) in first.iter().chain(last.iter()) {
                                            let mut b = Vec::new();
                                            message_data(sub, *t, data, &mut b);
                                            c.queue(&b, max, &self.shared.stuck);
                                        }
                                    }
                                }
                            }
                            ws::op::PING => {
                                let mut b = Vec::new();
                                ws::frame(ws::op::PONG, &f.payload, &mut b);
                                c.queue(&b, max, &self.shared.stuck);
                            }
                            ws::op::CLOSE => {
                                let mut b = Vec::new();
                                ws::frame(ws::op::CLOSE, &[], &mut b);
                                c.conn.finish(&b);
                                c.conn.close("closed by the client");
                            }
                            _ => {}
                        }
                    }
                    Err(why) => c.conn.close(why),
                }
            }
            let n = pos.min(c.conn.rbuf.len());
            c.conn.rbuf.drain(..n);
        }
    }
}

/// A client's text request: `subscribe` and `unsubscribe` (anything else is ignored).
fn request(c: &mut Client, payload: &[u8], channels: usize) {
    let Ok(v) = serde_json::from_slice::<Value>(payload) else {
        return;
    };
    match v["op"].as_str() {
        Some("subscribe") => {
            for s in v["subscriptions"].as_array().into_iter().flatten() {
                if let (Some(id), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64())
                    && ch >= 1
                    && (ch as usize) <= channels
                    && id <= u32::MAX as u64
                {
                    c.subs.retain(|&(i, _)| i != id as u32);
                    c.subs.push((id as u32, ch as usize - 1));
                }
            }
        }
        Some("unsubscribe") => {
            for id in v["subscriptionIds"].as_array().into_iter().flatten() {
                if let Some(id) = id.as_u64() {
                    c.subs.retain(|&(i, _)| i as u64 != id);
                }
            }
        }
        _ => {}
    }
}

#[cfg(test)]
mod tests;
