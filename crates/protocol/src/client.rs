//! Blocking TCP client for the board daemon (feature `std`), reused by the host and the
//! Python bindings.
//!
//! ```no_run
//! use protocol::client::{Client, ClientOptions};
//! let key = b"a pre-shared key of 16+ bytes";
//! let mut c = Client::connect("127.0.0.1:1125", key, ClientOptions::default())?;
//! c.arm()?;
//! c.send_counts([1000, 0, 0, 0, 0, 0, 0, 0])?;
//! let status = c.recv_status()?;
//! println!("{:?} at {:?}", status.state, status.position);
//! c.disarm()?;
//! # Ok::<(), protocol::client::ClientError>(())
//! ```
//!
//! Requests that change state (`arm`, `disarm`, `reset_fault`, `home`, parameters)
//! wait for the board's Ack/Nack. Setpoints and heartbeats are fire-and-forget; a
//! rejected setpoint produces a Nack that is returned by [`Client::take_nacks`].
//! The daemon disables the drives when neither arrives within its communication
//! timeout (default 50 ms hold, then disable after the grace period), so a commander
//! must send one of them at least every ~20 ms.

use crate::{
    Auth, DecodeError, EncodeError, Frame, HEADER_LEN, Heartbeat, Hello, Home, MAX_FRAME, Message,
    MsgType, Nack, NackCode, PROTOCOL_VERSION, ParamId, ParamRef, ParamValue, RejectReason, Role,
    Setpoints, Status, Units, Version, auth, decode_frame, encode_frame, frame_len_from_header,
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
    /// The board sent bytes that are not a valid frame.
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
    /// The board refused the key, or its own proof was wrong.
    AuthFailed,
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
            } => write!(
                f,
                "board rejected the session: {reason:?} (board protocol {}.{}, ours {}.{})",
                board_version.major,
                board_version.minor,
                PROTOCOL_VERSION.major,
                PROTOCOL_VERSION.minor
            ),
            ClientError::AuthFailed => write!(f, "authentication failed"),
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

/// An authenticated session with the board.
pub struct Client {
    stream: TcpStream,
    seq: u32,
    rx: Vec<u8>,
    role: Role,
    latest: Option<Status>,
    nacks: Vec<Nack>,
    timeout: Duration,
    setpoint_seq: u32,
    welcome: crate::Welcome,
}

fn random_nonce() -> [u8; 16] {
    let mut n = [0u8; 16];
    if std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut n))
        .is_err()
    {
        // Fall back to time-derived bytes: the nonce only protects the board's proof.
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        n.copy_from_slice(&t.to_le_bytes());
    }
    n
}

impl Client {
    /// Connects, performs the version handshake and authenticates with `key`.
    pub fn connect<A: ToSocketAddrs>(
        addr: A,
        key: &[u8],
        opts: ClientOptions,
    ) -> Result<Client, ClientError> {
        let stream = TcpStream::connect(addr)?;
        stream.set_nodelay(true)?;
        Self::handshake(stream, key, opts, PROTOCOL_VERSION)
    }

    /// Like [`Client::connect`] on an existing stream, announcing `version` (tests use
    /// this to check the rejection of incompatible peers).
    pub fn handshake(
        stream: TcpStream,
        key: &[u8],
        opts: ClientOptions,
        version: Version,
    ) -> Result<Client, ClientError> {
        let mut c = Client {
            stream,
            seq: 0,
            rx: Vec::with_capacity(4 * MAX_FRAME),
            role: Role::Observer,
            latest: None,
            nacks: Vec::new(),
            timeout: opts.timeout,
            setpoint_seq: 0,
            welcome: crate::Welcome {
                version,
                challenge: [0; 32],
                n_axes: 0,
                enabled_mask: 0,
            },
        };
        let nonce = random_nonce();
        c.send(&Message::Hello(Hello {
            version,
            role: opts.role,
            status_rate_hz: opts.status_rate_hz,
            client_nonce: nonce,
        }))?;
        let welcome = match c.recv_frame(opts.timeout)?.message {
            Message::Welcome(w) => w,
            Message::Reject(r) => {
                return Err(ClientError::Rejected {
                    reason: r.reason,
                    board_version: r.version,
                });
            }
            other => return Err(ClientError::Unexpected(other.msg_type())),
        };
        c.welcome = welcome;
        let mac = auth::host_mac(key, &welcome.challenge, &nonce, opts.role);
        c.send(&Message::Auth(Auth { mac }))?;
        loop {
            match c.recv_frame(opts.timeout)?.message {
                Message::AuthResult(r) => {
                    if !r.ok
                        || !auth::verify_board_mac(
                            key,
                            &welcome.challenge,
                            &nonce,
                            r.granted,
                            &r.board_mac,
                        )
                    {
                        return Err(ClientError::AuthFailed);
                    }
                    c.role = r.granted;
                    return Ok(c);
                }
                Message::Status(_) => continue,
                other => return Err(ClientError::Unexpected(other.msg_type())),
            }
        }
    }

    /// The granted role.
    pub fn role(&self) -> Role {
        self.role
    }

    /// The board's handshake answer (axes, enabled mask, version).
    pub fn welcome(&self) -> &crate::Welcome {
        &self.welcome
    }

    /// Sends a message; returns its frame sequence number.
    pub fn send(&mut self, msg: &Message) -> Result<u32, ClientError> {
        let mut buf = [0u8; MAX_FRAME];
        self.seq = self.seq.wrapping_add(1);
        let n = encode_frame(self.seq, msg, &mut buf).map_err(ClientError::Encode)?;
        self.stream.write_all(&buf[..n])?;
        Ok(self.seq)
    }

    /// Writes raw bytes to the socket (diagnostics and robustness tests: lets a caller
    /// send deliberately malformed frames).
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<(), ClientError> {
        self.stream.write_all(bytes)?;
        Ok(())
    }

    /// Receives the next frame of any type (updating the latest status and Nack list).
    pub fn recv_frame(&mut self, timeout: Duration) -> Result<Frame, ClientError> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.rx.len() >= HEADER_LEN {
                let total = frame_len_from_header(&self.rx).map_err(ClientError::Decode)?;
                if self.rx.len() >= total {
                    let (frame, used) = decode_frame(&self.rx).map_err(ClientError::Decode)?;
                    self.rx.drain(..used);
                    match frame.message {
                        Message::Status(s) => self.latest = Some(s),
                        Message::Nack(n) => self.nacks.push(n),
                        _ => {}
                    }
                    return Ok(frame);
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(ClientError::Timeout);
            }
            self.stream.set_read_timeout(Some(deadline - now))?;
            let mut tmp = [0u8; 2048];
            let n = self.stream.read(&mut tmp)?;
            if n == 0 {
                return Err(ClientError::Closed);
            }
            self.rx.extend_from_slice(&tmp[..n]);
        }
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
        self.send(&Message::Setpoints(sp))?;
        Ok(self.setpoint_seq)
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
