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
//!
//! The WebSocket layer (RFC 6455: the opening handshake, the frames, ping and close) is the
//! `tungstenite` crate's, without TLS, over each client's bounded [`nonblock::Conn`]; the
//! clients' requests are read with `serde_json`.

use nonblock::Conn;
use serde_json::{Value, json};
use std::io::{self, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::time::Duration;
use tungstenite::handshake::MidHandshake;
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::http::StatusCode;
use tungstenite::http::header::{CONTENT_LENGTH, HeaderValue, SEC_WEBSOCKET_PROTOCOL};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{HandshakeError, Message, ServerHandshake, WebSocket};

/// The subprotocols the server speaks, preferred first.
pub const PROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];

/// Largest message (and frame) a client may send (its requests are small text messages).
pub const MAX_CLIENT_MESSAGE: usize = 1 << 20;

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

/// The handshake callback: negotiates the subprotocol.
type Negotiate = fn(&Request, Response) -> Result<Response, ErrorResponse>;

/// A client's opening handshake in progress.
type Shake = ServerHandshake<Conn, Negotiate>;

/// A client's WebSocket, in its opening handshake or open.
enum Link {
    Handshake(Box<MidHandshake<Shake>>),
    Open(Box<WebSocket<Conn>>),
}

struct Client {
    /// `None` once the handshake failed (the client is then dropped).
    link: Option<Link>,
    /// The same socket, for the answer to a request that is not a WebSocket handshake.
    peer: TcpStream,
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
    /// First and last message of each latched channel.
    latched: Vec<Latched>,
}

/// A latched channel: its index, its first and its last message (log time, JSON).
type Latched = (usize, Option<(u64, Vec<u8>)>, Option<(u64, Vec<u8>)>);

/// A binary `messageData`: opcode 1, subscription id, log time, the JSON payload.
fn message_data(sub: u32, t: u64, data: &[u8]) -> Message {
    let mut payload = Vec::with_capacity(13 + data.len());
    payload.push(1u8);
    payload.extend_from_slice(&sub.to_le_bytes());
    payload.extend_from_slice(&t.to_le_bytes());
    payload.extend_from_slice(data);
    Message::binary(payload)
}

/// The answer to a refused handshake: 400 with `why`.
fn bad_request(why: String) -> ErrorResponse {
    let mut r = ErrorResponse::new(Some(why.clone()));
    *r.status_mut() = StatusCode::BAD_REQUEST;
    r.headers_mut()
        .insert(CONTENT_LENGTH, HeaderValue::from(why.len()));
    r
}

/// Chooses the first of [`PROTOCOLS`] the client offers; refuses the handshake otherwise.
fn negotiate(req: &Request, mut resp: Response) -> Result<Response, ErrorResponse> {
    let offered: Vec<&str> = req
        .headers()
        .get_all(SEC_WEBSOCKET_PROTOCOL)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(',').map(str::trim))
        .collect();
    let Some(&proto) = PROTOCOLS.iter().find(|p| offered.contains(p)) else {
        return Err(bad_request(format!(
            "offer one of the subprotocols {PROTOCOLS:?}"
        )));
    };
    resp.headers_mut()
        .insert(SEC_WEBSOCKET_PROTOCOL, HeaderValue::from_static(proto));
    Ok(resp)
}

/// The WebSocket settings: no write buffer of its own (every frame goes to the client's
/// bounded buffer at once), small client messages only.
fn config() -> WebSocketConfig {
    let mut c = WebSocketConfig::default()
        .read_buffer_size(16 * 1024)
        .write_buffer_size(0)
        .max_message_size(Some(MAX_CLIENT_MESSAGE))
        .max_frame_size(Some(MAX_CLIENT_MESSAGE));
    c.max_write_buffer_size = usize::MAX;
    c
}

impl Client {
    fn conn(&self) -> Option<&Conn> {
        match self.link.as_ref()? {
            Link::Handshake(m) => Some(m.get_ref().get_ref()),
            Link::Open(ws) => Some(ws.get_ref()),
        }
    }

    fn conn_mut(&mut self) -> Option<&mut Conn> {
        match self.link.as_mut()? {
            Link::Handshake(m) => Some(m.get_mut().get_mut()),
            Link::Open(ws) => Some(ws.get_mut()),
        }
    }

    fn gone(&self) -> bool {
        self.conn().is_none_or(|c| c.gone().is_some())
    }

    /// Queues `m` if the WebSocket is open; whether it was queued (a client that does not
    /// read is marked gone by its connection).
    fn send(&mut self, m: Message) -> bool {
        let Some(Link::Open(ws)) = &mut self.link else {
            return false;
        };
        match ws.write(m) {
            Ok(()) => true,
            Err(e) => {
                ws.get_mut().close(format!("write: {e}"));
                false
            }
        }
    }

    /// Goes on with the handshake: once done, greets the client with `hello`.
    fn shake(&mut self, r: Result<WebSocket<Conn>, HandshakeError<Shake>>, hello: &[&str]) {
        match r {
            Ok(ws) => {
                self.link = Some(Link::Open(Box::new(ws)));
                for text in hello {
                    self.send(Message::text(*text));
                }
            }
            Err(HandshakeError::Interrupted(m)) => self.link = Some(Link::Handshake(Box::new(m))),
            Err(HandshakeError::Failure(e)) => {
                // A refused subprotocol was answered (400) by the handshake itself; the
                // answer to a request that is no handshake at all is written here.
                if !matches!(e, tungstenite::Error::Http(_) | tungstenite::Error::Io(_)) {
                    let why = format!("not a WebSocket handshake: {e}");
                    let _ = write!(
                        self.peer,
                        "HTTP/1.1 400 Bad Request\r\nContent-Length: {}\r\n\r\n{why}",
                        why.len()
                    );
                }
                let _ = self.peer.shutdown(std::net::Shutdown::Both);
                self.link = None;
            }
        }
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
            && self.clients.iter().any(|c| {
                c.conn()
                    .is_some_and(|c| c.gone().is_none() && c.pending() > 0)
            })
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
            let Ok(peer) = s.try_clone() else { continue };
            let Ok(conn) = Conn::bounded(s, self.opts.max_pending_bytes) else {
                continue;
            };
            let mut c = Client {
                link: None,
                peer,
                subs: Vec::new(),
            };
            let r =
                tungstenite::accept_hdr_with_config(conn, negotiate as Negotiate, Some(config()));
            c.shake(r, &[&self.server_info, &self.advertise]);
            self.clients.push(c);
        }
    }

    fn item(&mut self, m: (usize, u64, Vec<u8>)) {
        self.publish(m);
    }

    fn io(&mut self) {
        self.write();
        self.read();
        let stuck = &self.shared.stuck;
        self.clients.retain(|c| {
            if !c.gone() {
                return true;
            }
            if c.conn().is_some_and(Conn::not_reading) {
                stuck.fetch_add(1, Ordering::Relaxed);
            }
            false
        });
        let open = self
            .clients
            .iter()
            .filter(|c| matches!(c.link, Some(Link::Open(_))))
            .count();
        self.shared.clients.store(open as u64, Ordering::Relaxed);
    }
}

impl Worker {
    fn publish(&mut self, (index, t, data): (usize, u64, Vec<u8>)) {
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
                if ch == index && c.send(message_data(sub, t, &data)) {
                    self.shared.sent.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }

    fn write(&mut self) {
        let now = std::time::Instant::now();
        for c in &mut self.clients {
            if let Some(conn) = c.conn_mut() {
                conn.flush(now, Some(self.opts.stall));
            }
        }
    }

    fn read(&mut self) {
        let hello = [self.server_info.as_str(), self.advertise.as_str()];
        for c in &mut self.clients {
            if let Some(Link::Handshake(_)) = &c.link {
                let Some(Link::Handshake(m)) = c.link.take() else {
                    unreachable!("matched above")
                };
                c.shake(m.handshake(), &hello);
            }
            while !c.gone() {
                let Some(Link::Open(ws)) = &mut c.link else {
                    break;
                };
                match ws.read() {
                    Ok(Message::Text(text)) => {
                        let before = c.subs.len();
                        request(c, text.as_bytes(), self.channels);
                        // New subscribers of latched channels get what was kept.
                        for k in before..c.subs.len() {
                            let (sub, ch) = c.subs[k];
                            for (_, first, last) in self.latched.iter().filter(|l| l.0 == ch) {
                                for (t, data) in first.iter().chain(last.iter()) {
                                    c.send(message_data(sub, *t, data));
                                }
                            }
                        }
                    }
                    // Pings are answered and a close is confirmed by the library.
                    Ok(_) => {}
                    Err(tungstenite::Error::Io(e)) if e.kind() == io::ErrorKind::WouldBlock => {
                        break;
                    }
                    Err(tungstenite::Error::ConnectionClosed) => {
                        let conn = ws.get_mut();
                        conn.finish(&[]);
                        conn.close("closed by the client");
                    }
                    Err(e) => ws.get_mut().close(format!("read: {e}")),
                }
            }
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
