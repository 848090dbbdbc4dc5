//! Blocking TCP client for the board daemon (feature `std`), reused by the host and the
//! Python bindings.
//!
//! ```no_run
//! use protocol::client::{Client, ClientOptions};
//! let key = protocol::auth::load_key_file("/etc/ctbot/psk.hex".as_ref())?;
//! let mut c = Client::connect("127.0.0.1:1125", &key, ClientOptions::default())?;
//! c.arm()?;
//! c.send_counts([1000, 0, 0, 0, 0, 0, 0, 0])?;
//! let status = c.recv_status()?;
//! println!("{:?} at {:?}", status.state, status.position);
//! c.disarm()?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! Requests that change state (`arm`, `disarm`, `reset_fault`, `home`, parameters)
//! wait for the board's Ack/Nack. Setpoints and heartbeats are fire-and-forget (the call
//! does not wait); the board answers an accepted setpoint with an Ack at once
//! ([`Client::setpoint_acked`]) and a rejected one with a Nack, returned by
//! [`Client::take_nacks`].
//! The daemon disables the drives when neither arrives within its communication
//! timeout (default 50 ms hold, then disable after the grace period), so a commander
//! must send one of them at least every ~20 ms. Setpoints must also be close to the
//! previous one (the board's per-setpoint step limit): move in small steps.
//!
//! Every frame after the handshake is sealed (see [`crate::session`]); a frame from the
//! board that does not verify ends the session with [`ClientError::Decode`].

use crate::random::{self, RandomError};
use crate::session::{HandshakeError, HostHandshake, NONCE_LEN, Session};
use crate::{
    DecodeError, EncodeError, Frame, HEADER_LEN, Heartbeat, Hello, Home, MAX_FRAME, Message,
    MsgType, Nack, NackCode, PROTOCOL_VERSION, ParamId, ParamRef, ParamValue, RejectReason, Role,
    Setpoints, Status, Units, Version, Welcome, auth, parse_header,
};
use std::io::{self, Read, Write};
use std::net::{Shutdown, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};
use std::vec::Vec;

/// Client failure.
#[derive(Debug)]
pub enum ClientError {
    /// Socket error.
    Io(io::Error),
    /// The board sent bytes that are not a valid frame of this session.
    Decode(DecodeError),
    /// A message could not be encoded (NaN or out-of-range field).
    Encode(EncodeError),
    /// The board refused the handshake.
    Rejected {
        /// Why.
        reason: RejectReason,
        /// The board's protocol version.
        board_version: Version,
    },
    /// The board speaks an older wire format (protocol 1.x): update its daemon.
    OldBoard {
        /// The wire version byte the board sent.
        wire_version: u8,
    },
    /// The key is shorter than [`auth::MIN_KEY_LEN`] bytes.
    KeyTooShort(usize),
    /// The board refused the key, or its own proof was wrong.
    AuthFailed,
    /// The operating system's random source failed (no nonce, no session).
    Random(RandomError),
    /// The board refused a request.
    Nack(NackCode),
    /// Nothing arrived in time.
    Timeout,
    /// The board closed the connection.
    Closed,
    /// The board sent something unexpected at this point of the session.
    Unexpected(MsgType),
}

impl core::fmt::Display for ClientError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ClientError::Io(e) => write!(f, "socket error: {e}"),
            ClientError::Decode(e) => write!(f, "bad frame from board: {e}"),
            ClientError::Encode(e) => write!(f, "cannot encode: {e}"),
            ClientError::Rejected {
                reason,
                board_version,
            } => crate::session::fmt_rejected(f, *reason, *board_version),
            ClientError::OldBoard { wire_version } => write!(
                f,
                "the board speaks wire format {wire_version} (protocol 1.x); this client needs protocol {}.{}: update the board daemon",
                PROTOCOL_VERSION.major, PROTOCOL_VERSION.minor
            ),
            ClientError::KeyTooShort(n) => write!(
                f,
                "pre-shared key of {n} bytes is too short (at least {} bytes)",
                auth::MIN_KEY_LEN
            ),
            ClientError::AuthFailed => write!(
                f,
                "authentication failed (wrong pre-shared key, or a handshake message was altered)"
            ),
            ClientError::Random(e) => write!(f, "{e}"),
            ClientError::Nack(c) => write!(f, "board refused the request: {c:?}"),
            ClientError::Timeout => write!(f, "timed out waiting for the board"),
            ClientError::Closed => write!(f, "connection closed by the board"),
            ClientError::Unexpected(t) => write!(f, "unexpected {t:?} from board"),
        }
    }
}

impl std::error::Error for ClientError {}

impl From<io::Error> for ClientError {
    fn from(e: io::Error) -> Self {
        match e.kind() {
            io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut => ClientError::Timeout,
            io::ErrorKind::UnexpectedEof
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::BrokenPipe => ClientError::Closed,
            _ => ClientError::Io(e),
        }
    }
}

impl From<HandshakeError> for ClientError {
    fn from(e: HandshakeError) -> Self {
        match e {
            HandshakeError::Decode(DecodeError::UnsupportedWireVersion(v)) if v < 2 => {
                ClientError::OldBoard { wire_version: v }
            }
            HandshakeError::Decode(d) => ClientError::Decode(d),
            HandshakeError::Unexpected(t) => ClientError::Unexpected(t),
            HandshakeError::Rejected {
                reason,
                board_version,
            } => ClientError::Rejected {
                reason,
                board_version,
            },
            HandshakeError::VersionMismatch { peer } => ClientError::Rejected {
                reason: RejectReason::VersionMismatch,
                board_version: peer,
            },
            HandshakeError::AuthFailed => ClientError::AuthFailed,
            HandshakeError::Encode(e) => ClientError::Encode(e),
        }
    }
}

/// Connection options.
#[derive(Clone, Copy, Debug)]
pub struct ClientOptions {
    /// Role to ask for. A commander request while another client holds the lease is
    /// granted as Observer (see [`Client::role`]).
    pub role: Role,
    /// Status stream rate, Hz (0: none).
    pub status_rate_hz: u16,
    /// Timeout for the handshake and each request.
    pub timeout: Duration,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            role: Role::Commander,
            status_rate_hz: 250,
            timeout: Duration::from_secs(2),
        }
    }
}

/// No delay, TCP keepalive and a user timeout on a socket (both ends of the link use
/// it): a dead peer (pulled cable) is noticed within a few seconds instead of TCP's
/// minutes of retransmissions.
pub fn configure_socket(s: &socket2::SockRef<'_>) -> io::Result<()> {
    s.set_tcp_nodelay(true)?;
    s.set_tcp_keepalive(
        &socket2::TcpKeepalive::new()
            .with_time(Duration::from_secs(1))
            .with_interval(Duration::from_secs(1))
            .with_retries(3),
    )?;
    s.set_tcp_user_timeout(Some(Duration::from_secs(3)))
}

/// An authenticated session with the board.
pub struct Client {
    stream: TcpStream,
    session: Session,
    rx: Vec<u8>,
    role: Role,
    latest: Option<Status>,
    nacks: Vec<Nack>,
    timeout: Duration,
    setpoint_seq: u32,
    setpoint_frame: u64,
    setpoint_acked: Option<u64>,
    welcome: Welcome,
}

/// Reads one whole frame (any wire version's header is validated by `parse_header`)
/// into `rx`; returns its length.
fn read_frame(
    stream: &mut TcpStream,
    rx: &mut Vec<u8>,
    deadline: Instant,
) -> Result<usize, ClientError> {
    loop {
        if rx.len() >= HEADER_LEN {
            let h = parse_header(rx).map_err(|e| match e {
                DecodeError::UnsupportedWireVersion(v) if v < 2 => {
                    ClientError::OldBoard { wire_version: v }
                }
                e => ClientError::Decode(e),
            })?;
            if rx.len() >= h.frame_len {
                return Ok(h.frame_len);
            }
        } else if rx.len() >= 3 && rx[..2] == crate::MAGIC && rx[2] < 2 {
            // A 1.x board's short frame: its header alone says enough.
            return Err(ClientError::OldBoard {
                wire_version: rx[2],
            });
        }
        let now = Instant::now();
        if now >= deadline {
            return Err(ClientError::Timeout);
        }
        stream.set_read_timeout(Some(deadline - now))?;
        let mut tmp = [0u8; 2048];
        let n = match stream.read(&mut tmp) {
            Ok(0) => {
                // A 1.x board answers with a short legacy frame, then closes.
                if rx.len() >= 3 && rx[..2] == crate::MAGIC && rx[2] < 2 {
                    return Err(ClientError::OldBoard {
                        wire_version: rx[2],
                    });
                }
                return Err(ClientError::Closed);
            }
            Ok(n) => n,
            Err(e) => return Err(e.into()),
        };
        rx.extend_from_slice(&tmp[..n]);
    }
}

impl Client {
    /// Connects, performs the version handshake and authenticates with `key`.
    pub fn connect<A: ToSocketAddrs>(
        addr: A,
        key: &[u8],
        opts: ClientOptions,
    ) -> Result<Client, ClientError> {
        if key.len() < auth::MIN_KEY_LEN {
            return Err(ClientError::KeyTooShort(key.len()));
        }
        let stream = TcpStream::connect(addr)?;
        configure_socket(&socket2::SockRef::from(&stream))?;
        Self::handshake(stream, key, opts, PROTOCOL_VERSION)
    }

    /// Like [`Client::connect`] on an existing stream, announcing `version` (tests use
    /// this to check the rejection of incompatible peers).
    pub fn handshake(
        mut stream: TcpStream,
        key: &[u8],
        opts: ClientOptions,
        version: Version,
    ) -> Result<Client, ClientError> {
        let deadline = Instant::now() + opts.timeout;
        let client_nonce: [u8; NONCE_LEN] = random::bytes().map_err(ClientError::Random)?;
        let mut out = [0u8; MAX_FRAME];
        let (hs, n) = HostHandshake::start(
            Hello {
                version,
                role: opts.role,
                status_rate_hz: opts.status_rate_hz,
                client_nonce,
            },
            &mut out,
        )
        .map_err(ClientError::Encode)?;
        stream.write_all(&out[..n])?;
        let mut rx = Vec::with_capacity(4 * MAX_FRAME);
        let len = read_frame(&mut stream, &mut rx, deadline)?;
        let (hs, n) = hs.on_welcome(key, &rx[..len], &mut out)?;
        rx.drain(..len);
        stream.write_all(&out[..n])?;
        let welcome = *hs.welcome();
        let len = read_frame(&mut stream, &mut rx, deadline)?;
        let (session, role) = hs.on_result(&rx[..len])?;
        rx.drain(..len);
        Ok(Client {
            stream,
            session,
            rx,
            role,
            latest: None,
            nacks: Vec::new(),
            timeout: opts.timeout,
            setpoint_seq: 0,
            setpoint_frame: 0,
            setpoint_acked: None,
            welcome,
        })
    }

    /// The granted role.
    pub fn role(&self) -> Role {
        self.role
    }

    /// The board's handshake answer (axes, enabled mask, version).
    pub fn welcome(&self) -> &Welcome {
        &self.welcome
    }

    /// Seals and sends a message; returns its frame counter.
    pub fn send(&mut self, msg: &Message) -> Result<u64, ClientError> {
        let mut buf = [0u8; MAX_FRAME];
        let (n, counter) = self
            .session
            .tx
            .seal(msg, &mut buf)
            .map_err(ClientError::Encode)?;
        self.stream.write_all(&buf[..n])?;
        Ok(counter)
    }

    /// Writes raw bytes to the socket (diagnostics and robustness tests: lets a caller
    /// send deliberately malformed or forged frames).
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<(), ClientError> {
        self.stream.write_all(bytes)?;
        Ok(())
    }

    /// Seals a frame of arbitrary content with this session's next counter and sends it
    /// (robustness tests: what a peer holding the key could send; see
    /// [`crate::session::Sealer::seal_bytes`]).
    pub fn send_sealed_raw(&mut self, frame: &mut [u8]) -> Result<u64, ClientError> {
        let c = self
            .session
            .tx
            .seal_bytes(frame)
            .map_err(ClientError::Encode)?;
        self.stream.write_all(frame)?;
        Ok(c)
    }

    /// Uses up this session's next counter without sending anything (robustness tests:
    /// what a relay that drops one frame of the stream leaves behind).
    pub fn skip_counter(&mut self) -> Result<(), ClientError> {
        let mut buf = [0u8; MAX_FRAME];
        self.session
            .tx
            .seal(&Message::Heartbeat(Heartbeat { host_time_ns: 0 }), &mut buf)
            .map_err(ClientError::Encode)?;
        Ok(())
    }

    /// Seals `msg` without sending it and without using up a counter of this session
    /// (tests: a captured frame to replay or tamper with).
    pub fn seal_copy(&self, msg: &Message) -> Result<Vec<u8>, ClientError> {
        let mut buf = [0u8; MAX_FRAME];
        let mut tx = self.session.tx.clone();
        let (n, _) = tx.seal(msg, &mut buf).map_err(ClientError::Encode)?;
        Ok(buf[..n].to_vec())
    }

    /// Receives the next frame of any type (updating the latest status and Nack list).
    pub fn recv_frame(&mut self, timeout: Duration) -> Result<Frame, ClientError> {
        let len = read_frame(&mut self.stream, &mut self.rx, Instant::now() + timeout)?;
        let (frame, used) = self
            .session
            .rx
            .open(&self.rx[..len])
            .map_err(ClientError::Decode)?;
        self.rx.drain(..used);
        match frame.message {
            Message::Status(s) => self.latest = Some(s),
            Message::Nack(n) => self.nacks.push(n),
            Message::Ack(a) if a.request == MsgType::Setpoints => {
                self.setpoint_acked = Some(
                    self.setpoint_acked
                        .map_or(a.request_seq, |o| o.max(a.request_seq)),
                );
            }
            _ => {}
        }
        Ok(frame)
    }

    fn request(&mut self, msg: &Message) -> Result<Message, ClientError> {
        let seq = self.send(msg)?;
        let deadline = Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(ClientError::Timeout);
            }
            let f = self.recv_frame(left)?;
            match f.message {
                Message::Ack(a) if a.request_seq == seq => return Ok(f.message),
                // Parameter replies follow their request directly.
                Message::ParamValue(_) => return Ok(f.message),
                Message::Nack(n) if n.request_seq == seq => {
                    self.nacks.retain(|x| x.request_seq != seq);
                    return Err(ClientError::Nack(n.code));
                }
                _ => continue,
            }
        }
    }

    /// Disabled -> Enabled: powers the drives and holds the measured position.
    pub fn arm(&mut self) -> Result<(), ClientError> {
        self.request(&Message::Arm).map(|_| ())
    }

    /// Any state but Fault -> Disabled.
    pub fn disarm(&mut self) -> Result<(), ClientError> {
        self.request(&Message::Disarm).map(|_| ())
    }

    /// Fault -> Disabled (refused while the fault condition persists).
    pub fn reset_fault(&mut self) -> Result<(), ClientError> {
        self.request(&Message::ResetFault).map(|_| ())
    }

    /// Enabled -> Homing on the axes in `axis_mask`; poll the status for completion
    /// (`homed_mask`, state back to Enabled, or Fault with `HomingTimeout`).
    pub fn home(&mut self, axis_mask: u8) -> Result<(), ClientError> {
        self.request(&Message::Home(Home { axis_mask })).map(|_| ())
    }

    /// Sends setpoints (fire-and-forget); returns the setpoint sequence number used.
    pub fn send_setpoints(
        &mut self,
        units: Units,
        axis_mask: u8,
        values: [f64; crate::N_AXES],
    ) -> Result<u32, ClientError> {
        self.setpoint_seq = self.setpoint_seq.wrapping_add(1);
        let sp = Setpoints {
            seq: self.setpoint_seq,
            host_time_ns: host_time_ns(),
            units,
            axis_mask,
            values,
        };
        self.setpoint_frame = self.send(&Message::Setpoints(sp))?;
        Ok(self.setpoint_seq)
    }

    /// Frame counter of the last setpoints sent (0 before the first): what the board's
    /// [`Ack`](crate::Ack) of them names in `request_seq`.
    pub fn last_setpoint_frame(&self) -> u64 {
        self.setpoint_frame
    }

    /// The highest setpoint frame counter the board has acknowledged with an Ack (the
    /// board acks every accepted setpoint at once); `None` before the first.
    pub fn setpoint_acked(&self) -> Option<u64> {
        self.setpoint_acked
    }

    /// Sends motor-count setpoints for all 8 axes.
    pub fn send_counts(&mut self, counts: [i64; crate::N_AXES]) -> Result<u32, ClientError> {
        self.send_setpoints(Units::Counts, 0xFF, counts.map(|c| c as f64))
    }

    /// Sends a heartbeat (keeps the communication watchdog alive without moving).
    pub fn heartbeat(&mut self) -> Result<(), ClientError> {
        self.send(&Message::Heartbeat(Heartbeat {
            host_time_ns: host_time_ns(),
        }))
        .map(|_| ())
    }

    /// Reads a parameter.
    pub fn get_param(&mut self, axis: u8, id: ParamId) -> Result<f64, ClientError> {
        match self.request(&Message::GetParam(ParamRef { axis, id }))? {
            Message::ParamValue(p) => Ok(p.value),
            other => Err(ClientError::Unexpected(other.msg_type())),
        }
    }

    /// Writes a parameter; returns the value now in effect.
    pub fn set_param(&mut self, axis: u8, id: ParamId, value: f64) -> Result<f64, ClientError> {
        match self.request(&Message::SetParam(ParamValue {
            param: ParamRef { axis, id },
            value,
        }))? {
            Message::ParamValue(p) => Ok(p.value),
            other => Err(ClientError::Unexpected(other.msg_type())),
        }
    }

    /// Waits for the next status frame.
    pub fn recv_status(&mut self) -> Result<Status, ClientError> {
        let deadline = Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(ClientError::Timeout);
            }
            if let Message::Status(s) = self.recv_frame(left)?.message {
                return Ok(s);
            }
        }
    }

    /// Reads status frames until one satisfies `pred` and returns it, or `Ok(None)` once
    /// `within` has passed. A commander sends heartbeats meanwhile, so its communication
    /// watchdog stays fed while it waits.
    pub fn wait_status(
        &mut self,
        within: Duration,
        mut pred: impl FnMut(&Status) -> bool,
    ) -> Result<Option<Status>, ClientError> {
        let deadline = Instant::now() + within;
        while Instant::now() < deadline {
            if self.role() == Role::Commander {
                self.heartbeat()?;
            }
            let s = self.recv_status()?;
            if pred(&s) {
                return Ok(Some(s));
            }
        }
        Ok(None)
    }

    /// The most recent status received so far, if any.
    pub fn latest_status(&self) -> Option<&Status> {
        self.latest.as_ref()
    }

    /// Nacks received for fire-and-forget messages (setpoints) since the last call.
    pub fn take_nacks(&mut self) -> Vec<Nack> {
        core::mem::take(&mut self.nacks)
    }

    /// Closes the connection (the board then holds and disables after its grace period).
    pub fn close(self) {
        let _ = self.stream.shutdown(Shutdown::Both);
    }
}

fn host_time_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}
