//! An OpenIGTLink server on its own thread, exchanging with its owner only through
//! bounded, non-blocking queues.
//!
//! The owner (a real-time loop) calls [`Server::send`] and [`Server::try_recv`], which
//! never wait: a full queue drops the message and counts it ([`Stats`]). The thread owns
//! the listener and every client socket (non-blocking): it accepts up to
//! [`ServerOptions::max_clients`] clients, encodes each outgoing message once into the
//! write buffer of every client it goes to, writes what the sockets take, reads and
//! decodes what arrives, and answers a malformed message with a STATUS error itself (so
//! the owner only ever sees well-formed messages). A client whose unsent bytes exceed
//! [`ServerOptions::max_pending_bytes`], or that took none of them for
//! [`ServerOptions::stall`], does not read: it is dropped, never waited for.

use crate::codec::{self, Body, DecodeError, DeviceName, Message, StatusCode, Timestamp};
use nonblock::{Conn, Queued};
use std::io::{self, Write};
use std::net::{SocketAddr, TcpListener, ToSocketAddrs};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::time::Duration;

/// A client's number (in connection order, from 1).
pub type ClientId = u64;

/// Settings of a [`Server`].
#[derive(Clone, Debug)]
pub struct ServerOptions {
    /// Clients served at once; a further one gets a STATUS `Busy` and is closed.
    pub max_clients: usize,
    /// Unsent bytes after which a client is dropped (it does not read).
    pub max_pending_bytes: usize,
    /// How long a client may have unsent bytes without taking any before it is dropped.
    pub stall: Duration,
    /// Capacity of each of the two queues (messages).
    pub queue: usize,
    /// How long the thread waits for an outgoing message before it looks at the sockets.
    pub poll: Duration,
}

impl Default for ServerOptions {
    fn default() -> Self {
        Self {
            max_clients: 4,
            max_pending_bytes: 256 * 1024,
            stall: Duration::from_secs(2),
            queue: 512,
            poll: Duration::from_micros(500),
        }
    }
}

/// What the server thread reports to its owner.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// A client connected.
    Connected(ClientId, SocketAddr),
    /// A well-formed message from a client (malformed ones are answered by the server
    /// thread and counted in [`Stats::malformed`]).
    Message(ClientId, Message),
    /// A client left or was dropped, and why.
    Dropped(ClientId, String),
}

/// Where an outgoing message goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target {
    /// Every connected client.
    All,
    /// One client.
    Client(ClientId),
}

/// Counters of a server.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Stats {
    /// Clients connected now.
    pub clients: u64,
    /// Clients dropped because they did not read.
    pub stuck_clients: u64,
    /// Outgoing messages the owner could not queue (queue full).
    pub dropped_outgoing: u64,
    /// Incoming messages the owner did not take in time (queue full).
    pub dropped_incoming: u64,
    /// Messages written to clients' buffers.
    pub sent: u64,
    /// Malformed messages received (each answered with a STATUS error).
    pub malformed: u64,
}

#[derive(Default)]
struct Shared {
    clients: AtomicU64,
    stuck: AtomicU64,
    dropped_out: AtomicU64,
    dropped_in: AtomicU64,
    sent: AtomicU64,
    malformed: AtomicU64,
}

/// A running server; dropping it stops the thread and closes every socket.
pub struct Server {
    addr: SocketAddr,
    events: Receiver<Event>,
    out: SyncSender<(Target, Message)>,
    shared: Arc<Shared>,
    _thread: nonblock::Thread,
}

impl Server {
    /// Binds `addr` and starts the thread.
    pub fn start(addr: impl ToSocketAddrs, opts: ServerOptions) -> io::Result<Self> {
        let (listener, addr) = nonblock::listen(addr)?;
        let (ev_tx, events) = sync_channel(opts.queue);
        let (out, out_rx) = sync_channel(opts.queue);
        let shared = Arc::new(Shared::default());
        let sh = shared.clone();
        let thread = nonblock::Thread::spawn("igtl-server", move |stop| {
            let poll = opts.poll;
            let mut w = Worker {
                listener,
                opts,
                events: ev_tx,
                shared: sh,
                clients: Vec::new(),
                next_id: 1,
                scratch: Vec::new(),
                rtmp: vec![0u8; 64 * 1024],
            };
            nonblock::serve(&mut w, &out_rx, poll, stop);
        })?;
        Ok(Self {
            addr,
            events,
            out,
            shared,
            _thread: thread,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The next event, if any (never waits).
    pub fn try_recv(&self) -> Option<Event> {
        self.events.try_recv().ok()
    }

    /// Queues `m` for `to` (never waits); `false` when the queue is full (counted).
    pub fn send(&self, to: Target, m: Message) -> bool {
        match self.out.try_send((to, m)) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.shared.dropped_out.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// The counters.
    pub fn stats(&self) -> Stats {
        let s = &self.shared;
        Stats {
            clients: s.clients.load(Ordering::Relaxed),
            stuck_clients: s.stuck.load(Ordering::Relaxed),
            dropped_outgoing: s.dropped_out.load(Ordering::Relaxed),
            dropped_incoming: s.dropped_in.load(Ordering::Relaxed),
            sent: s.sent.load(Ordering::Relaxed),
            malformed: s.malformed.load(Ordering::Relaxed),
        }
    }
}

struct Client {
    id: ClientId,
    conn: Conn,
}

struct Worker {
    listener: TcpListener,
    opts: ServerOptions,
    events: SyncSender<Event>,
    shared: Arc<Shared>,
    clients: Vec<Client>,
    next_id: ClientId,
    scratch: Vec<u8>,
    rtmp: Vec<u8>,
}

/// A STATUS error answering a malformed message.
pub fn error_status(e: &DecodeError) -> Message {
    Message {
        device: DeviceName::new("ERROR"),
        timestamp: Timestamp::default(),
        body: Body::status(e.status_code(), "MALFORMED", e.to_string()),
    }
}

impl Worker {
    fn event(&self, e: Event) {
        if self.events.try_send(e).is_err() {
            self.shared.dropped_in.fetch_add(1, Ordering::Relaxed);
        }
    }
}

impl nonblock::Rounds for Worker {
    type Item = (Target, Message);

    fn accept(&mut self) {
        loop {
            match self.listener.accept() {
                Ok((mut s, peer)) => {
                    if self.clients.len() >= self.opts.max_clients {
                        let m = Message {
                            device: DeviceName::new("SERVER"),
                            timestamp: Timestamp::default(),
                            body: Body::status(StatusCode::Busy, "BUSY", "too many clients"),
                        };
                        let mut b = Vec::new();
                        codec::encode(&m, &mut b);
                        let _ = s.set_nonblocking(true).and_then(|_| s.write(&b));
                        continue;
                    }
                    let Ok(conn) = Conn::new(s) else {
                        continue;
                    };
                    let id = self.next_id;
                    self.next_id += 1;
                    self.clients.push(Client { id, conn });
                    self.shared
                        .clients
                        .store(self.clients.len() as u64, Ordering::Relaxed);
                    self.event(Event::Connected(id, peer));
                }
                Err(_) => return,
            }
        }
    }

    fn item(&mut self, m: (Target, Message)) {
        self.queue(m);
    }

    fn io(&mut self) {
        self.write();
        self.read();
        self.reap();
    }
}

impl Worker {
    fn push(&mut self, idx: usize) {
        match self.clients[idx]
            .conn
            .queue(&self.scratch, self.opts.max_pending_bytes)
        {
            Queued::Yes => {
                self.shared.sent.fetch_add(1, Ordering::Relaxed);
            }
            Queued::Stuck => {
                self.shared.stuck.fetch_add(1, Ordering::Relaxed);
            }
            Queued::Gone => {}
        }
    }

    fn queue(&mut self, (to, m): (Target, Message)) {
        self.scratch.clear();
        codec::encode(&m, &mut self.scratch);
        for i in 0..self.clients.len() {
            if to == Target::All || to == Target::Client(self.clients[i].id) {
                self.push(i);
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
        for i in 0..self.clients.len() {
            self.clients[i].conn.fill(&mut self.rtmp);
            self.parse(i);
        }
    }

    fn parse(&mut self, i: usize) {
        let mut pos = 0;
        let id = self.clients[i].id;
        loop {
            let r = codec::decode(&self.clients[i].conn.rbuf[pos..]);
            match r {
                Ok(None) => break,
                Ok(Some((m, used))) => {
                    pos += used;
                    self.event(Event::Message(id, m));
                }
                Err((e, used)) => {
                    self.scratch.clear();
                    codec::encode(&error_status(&e), &mut self.scratch);
                    self.push(i);
                    // Counted, not queued: a client flooding malformed messages must not
                    // crowd the well-formed messages of the others out of the queue.
                    self.shared.malformed.fetch_add(1, Ordering::Relaxed);
                    if used == 0 {
                        let c = &mut self.clients[i].conn;
                        // The STATUS goes out before closing: the stream cannot be
                        // resynchronised.
                        c.finish(&[]);
                        c.close(format!("dropped: {e}"));
                        pos = c.rbuf.len();
                        break;
                    }
                    pos += used;
                }
            }
        }
        self.clients[i].conn.rbuf.drain(..pos);
    }

    fn reap(&mut self) {
        let mut gone = Vec::new();
        let mut k = 0;
        while k < self.clients.len() {
            if let Some(why) = self.clients[k].conn.take_gone() {
                let c = self.clients.swap_remove(k);
                c.conn.shutdown();
                gone.push((c.id, why));
            } else {
                k += 1;
            }
        }
        self.shared
            .clients
            .store(self.clients.len() as u64, Ordering::Relaxed);
        for (id, why) in gone {
            self.event(Event::Dropped(id, why));
        }
    }
}
