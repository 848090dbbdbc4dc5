//! Client of spacenavd's UNIX-socket protocol (the daemon of the free spacenav project).
//!
//! Wire format, as spacenavd and libspnav speak it (native byte order, which on every
//! platform we run on is little-endian):
//!
//! - Protocol 0: the daemon sends 32-byte packets of 8 x i32. Word 0 is the type:
//!   0 motion (`x y z rx ry rz period`, period = ms since the previous motion event),
//!   1 button press, 2 button release (button number in word 1). The client may send a
//!   4-byte f32 sensitivity.
//! - Protocol 1 is negotiated by sending one i32 `0x7faa5500 | version`; the daemon answers
//!   with one i32 of the same form carrying the version it switched to (capped at what it
//!   supports). An old daemon takes the word as a sensitivity (it is a NaN and ignored) and
//!   never answers: after a timeout the client stays on protocol 0 and resets the
//!   sensitivity to 1.0, as libspnav does.
//! - In protocol 1 the client sends requests and gets responses as 8 x i32 packets:
//!   `type = 0x7faa0000 | code`, request data in words 1..7, the response echoes the type
//!   with the status (0 ok, negative error) in word 7. Codes used here (see [`req`]):
//!   device name 0x2000, device path 0x2001, number of axes 0x2002 (answer in word 1),
//!   number of buttons 0x2003, USB id 0x2004 (vendor, product in words 1, 2), device
//!   type 0x2005. Strings come in chunks of 24 bytes in words 1..6 with word 7 = the
//!   number of bytes still to come, `| 0x10000` on continuation chunks.
//!   Events keep flowing between responses, and protocol 1 adds event type 3 (device
//!   added/removed: op in word 1, 0 = added, 1 = removed) and 4 (configuration changed).
//!
//! Events are sent only when the reading changes: no event means "unchanged", not zero
//! (see [`super::guard`] for what the host does about it).

use super::{InputError, InputEvent, InputReading, InputSource, N_AXES, apply_event};
use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Default socket path of spacenavd.
pub const DEFAULT_SOCKET: &str = host_data::config::DEFAULT_SPACENAV_SOCKET;

/// High bits of every protocol-1 request and response type.
pub const REQ_TAG: u32 = 0x7faa_0000;
/// Code of the protocol-change request (`REQ_TAG | REQ_CHANGE_PROTO | version`).
pub const REQ_CHANGE_PROTO: u32 = 0x5500;
/// Highest protocol version this client asks for.
pub const MAX_PROTOCOL: u8 = 1;
/// Bytes of string payload per response packet (words 1..6).
pub const REQSTR_CHUNK: usize = 24;
/// Marks continuation chunks of a string in word 7.
pub const REQSTR_CONT_BIT: i32 = 0x10000;

/// Request codes of protocol 1 (without [`REQ_TAG`]).
pub mod req {
    /// Set the client name (string request, no response).
    pub const SET_NAME: u32 = 0x1000;
    /// Set client sensitivity (f32 bits in word 1).
    pub const SET_SENS: u32 = 0x1001;
    /// Get client sensitivity.
    pub const GET_SENS: u32 = 0x1002;
    /// Set the event mask.
    pub const SET_EVMASK: u32 = 0x1003;
    /// Get the event mask.
    pub const GET_EVMASK: u32 = 0x1004;
    /// Device name (string response).
    pub const DEV_NAME: u32 = 0x2000;
    /// Device path (string response).
    pub const DEV_PATH: u32 = 0x2001;
    /// Number of axes (word 1).
    pub const DEV_NAXES: u32 = 0x2002;
    /// Number of buttons (word 1).
    pub const DEV_NBUTTONS: u32 = 0x2003;
    /// USB vendor and product id (words 1, 2).
    pub const DEV_USBID: u32 = 0x2004;
    /// Device type enum (word 1).
    pub const DEV_TYPE: u32 = 0x2005;
}

/// Event type words sent by the daemon.
pub mod uev {
    /// Motion: axes in words 1..6, period in word 7.
    pub const MOTION: i32 = 0;
    /// Button press: button in word 1.
    pub const PRESS: i32 = 1;
    /// Button release: button in word 1.
    pub const RELEASE: i32 = 2;
    /// Device added / removed (protocol 1).
    pub const DEV: i32 = 3;
    /// Configuration changed (protocol 1).
    pub const CFG: i32 = 4;
}

/// One 32-byte packet, 8 x i32.
pub type Packet = [i32; 8];

/// Size of a packet in bytes.
pub const PACKET_BYTES: usize = 32;

/// Packet to bytes (native endian).
pub fn encode_packet(p: &Packet) -> [u8; PACKET_BYTES] {
    let mut b = [0u8; PACKET_BYTES];
    for (i, w) in p.iter().enumerate() {
        b[4 * i..4 * i + 4].copy_from_slice(&w.to_ne_bytes());
    }
    b
}

/// Bytes to packet (native endian).
pub fn decode_packet(b: &[u8; PACKET_BYTES]) -> Packet {
    let mut p = [0i32; 8];
    for (i, w) in p.iter_mut().enumerate() {
        *w = i32::from_ne_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]]);
    }
    p
}

/// Whether a packet is a protocol-1 response (its type carries [`REQ_TAG`]).
pub fn is_response(p: &Packet) -> bool {
    (p[0] as u32) & 0xffff_0000 == REQ_TAG
}

/// A decoded daemon event.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DaemonEvent {
    /// Raw axis values and the period (ms).
    Motion {
        /// `x y z rx ry rz` as the daemon sends them.
        axes: [i32; N_AXES],
        /// ms since the previous motion event.
        period_ms: i32,
    },
    /// Button pressed.
    Press(i32),
    /// Button released.
    Release(i32),
    /// Device added (`op` 0) or removed (`op` 1).
    Device {
        /// 0 added, 1 removed.
        op: i32,
    },
    /// Configuration changed.
    Config,
    /// A type this client does not know.
    Unknown(i32),
}

/// Decodes an event packet (not a response).
pub fn decode_event(p: &Packet) -> DaemonEvent {
    match p[0] {
        uev::MOTION => DaemonEvent::Motion {
            axes: [p[1], p[2], p[3], p[4], p[5], p[6]],
            period_ms: p[7],
        },
        uev::PRESS => DaemonEvent::Press(p[1]),
        uev::RELEASE => DaemonEvent::Release(p[1]),
        uev::DEV => DaemonEvent::Device { op: p[1] },
        uev::CFG => DaemonEvent::Config,
        t => DaemonEvent::Unknown(t),
    }
}

/// What the daemon told us about the device (protocol 1 only; all `None` on protocol 0).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DeviceInfo {
    /// Device name, e.g. "3Dconnexion SpaceNavigator".
    pub name: Option<String>,
    /// Number of axes.
    pub axes: Option<i32>,
    /// Number of buttons.
    pub buttons: Option<i32>,
    /// USB vendor and product id.
    pub usb_id: Option<(u16, u16)>,
}

/// How to connect.
#[derive(Clone, Debug, PartialEq)]
pub struct SpacenavOptions {
    /// Socket path ([`DEFAULT_SOCKET`] by default).
    pub path: PathBuf,
    /// Raw value of a full deflection; readings are `raw / full_scale`.
    pub full_scale: f64,
    /// How long to wait for the protocol-change answer and for each response.
    pub timeout: Duration,
    /// Ask for protocol 1 (device info); false stays on protocol 0.
    pub negotiate: bool,
    /// Client name sent to the daemon on protocol 1.
    pub client_name: String,
}

impl Default for SpacenavOptions {
    fn default() -> Self {
        Self {
            path: PathBuf::from(DEFAULT_SOCKET),
            full_scale: 350.0,
            timeout: Duration::from_millis(300),
            negotiate: true,
            client_name: "ctbot".into(),
        }
    }
}

/// A connected spacenavd client; an [`InputSource`].
#[derive(Debug)]
pub struct SpacenavClient {
    stream: UnixStream,
    what: String,
    buf: Vec<u8>,
    queue: VecDeque<Packet>,
    protocol: u8,
    info: DeviceInfo,
    full_scale: f64,
    reading: InputReading,
    gone: bool,
}

impl SpacenavClient {
    /// Connects to the daemon, negotiates protocol 1 if asked (falling back to 0 when the
    /// daemon does not answer) and, on protocol 1, queries the device name, axes, buttons
    /// and USB id. Blocks at most a few `timeout`s; afterwards the socket is non-blocking.
    pub fn connect(opts: &SpacenavOptions) -> Result<Self, InputError> {
        let what = opts.path.display().to_string();
        if !(opts.full_scale.is_finite() && opts.full_scale > 0.0) {
            return Err(InputError::Protocol {
                what,
                detail: format!("full_scale must be > 0, got {}", opts.full_scale),
            });
        }
        let stream = UnixStream::connect(&opts.path).map_err(|source| InputError::Open {
            what: what.clone(),
            source,
        })?;
        let mut c = Self {
            stream,
            what,
            buf: Vec::with_capacity(256),
            queue: VecDeque::new(),
            protocol: 0,
            info: DeviceInfo::default(),
            full_scale: opts.full_scale,
            reading: InputReading::default(),
            gone: false,
        };
        if opts.negotiate {
            c.negotiate(opts.timeout)?;
            if c.protocol >= 1 {
                c.send_string(req::SET_NAME, &opts.client_name)?;
                c.info.name = c.request_string(req::DEV_NAME, opts.timeout)?;
                c.info.axes = c.request(req::DEV_NAXES, opts.timeout)?.map(|p| p[1]);
                c.info.buttons = c.request(req::DEV_NBUTTONS, opts.timeout)?.map(|p| p[1]);
                c.info.usb_id = c
                    .request(req::DEV_USBID, opts.timeout)?
                    .map(|p| (p[1] as u16, p[2] as u16));
            }
        }
        c.stream.set_nonblocking(true).map_err(|e| c.io(e))?;
        Ok(c)
    }

    /// The protocol version in use (0 or 1).
    pub fn protocol(&self) -> u8 {
        self.protocol
    }

    /// Device information (protocol 1).
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    fn io(&self, source: std::io::Error) -> InputError {
        InputError::Io {
            what: self.what.clone(),
            source,
        }
    }

    fn proto_err(&self, detail: impl Into<String>) -> InputError {
        InputError::Protocol {
            what: self.what.clone(),
            detail: detail.into(),
        }
    }

    fn write_all(&mut self, bytes: &[u8]) -> Result<(), InputError> {
        self.stream.write_all(bytes).map_err(|e| self.io(e))
    }

    /// Reads exactly `out.len()` bytes before `deadline`; `Ok(false)` on timeout.
    fn read_exact_until(&mut self, out: &mut [u8], deadline: Instant) -> Result<bool, InputError> {
        let mut got = 0;
        while got < out.len() {
            let now = Instant::now();
            if now >= deadline {
                return Ok(false);
            }
            self.stream
                .set_read_timeout(Some(deadline - now))
                .map_err(|e| self.io(e))?;
            match self.stream.read(&mut out[got..]) {
                Ok(0) => {
                    return Err(self.proto_err("daemon closed the socket during setup"));
                }
                Ok(n) => got += n,
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    if got == 0 {
                        return Ok(false);
                    }
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io(e)),
            }
        }
        Ok(true)
    }

    fn negotiate(&mut self, timeout: Duration) -> Result<(), InputError> {
        let cmd = REQ_TAG | REQ_CHANGE_PROTO | u32::from(MAX_PROTOCOL);
        self.write_all(&(cmd as i32).to_ne_bytes())?;
        let deadline = Instant::now() + timeout;
        loop {
            let mut word = [0u8; 4];
            if !self.read_exact_until(&mut word, deadline)? {
                // Old daemon: it took our word for a sensitivity. Restore 1.0, stay on v0.
                self.write_all(&1.0f32.to_ne_bytes())?;
                self.protocol = 0;
                return Ok(());
            }
            let w = i32::from_ne_bytes(word) as u32;
            if w & 0xffff_ff00 == REQ_TAG | REQ_CHANGE_PROTO {
                self.protocol = (w & 0xff) as u8;
                return Ok(());
            }
            // An event packet that was already on its way: read the rest and keep it.
            let mut rest = [0u8; PACKET_BYTES];
            rest[..4].copy_from_slice(&word);
            if !self.read_exact_until(&mut rest[4..], deadline + timeout)? {
                return Err(self.proto_err("truncated event packet during negotiation"));
            }
            self.queue.push_back(decode_packet(&rest));
        }
    }

    fn send_packet(&mut self, p: &Packet) -> Result<(), InputError> {
        self.write_all(&encode_packet(p))
    }

    fn send_string(&mut self, code: u32, s: &str) -> Result<(), InputError> {
        let bytes = s.as_bytes();
        let mut off = 0usize;
        loop {
            let remaining = bytes.len() - off;
            let mut p: Packet = [(REQ_TAG | code) as i32, 0, 0, 0, 0, 0, 0, 0];
            p[7] = remaining as i32 | if off > 0 { REQSTR_CONT_BIT } else { 0 };
            let n = remaining.min(REQSTR_CHUNK);
            let mut chunk = [0u8; REQSTR_CHUNK];
            chunk[..n].copy_from_slice(&bytes[off..off + n]);
            for i in 0..6 {
                p[1 + i] = i32::from_ne_bytes([
                    chunk[4 * i],
                    chunk[4 * i + 1],
                    chunk[4 * i + 2],
                    chunk[4 * i + 3],
                ]);
            }
            self.send_packet(&p)?;
            off += n;
            if off >= bytes.len() {
                return Ok(());
            }
        }
    }

    /// Reads packets until the response of type `REQ_TAG | code`; events are queued.
    fn read_response(
        &mut self,
        code: u32,
        deadline: Instant,
    ) -> Result<Option<Packet>, InputError> {
        loop {
            let mut b = [0u8; PACKET_BYTES];
            if !self.read_exact_until(&mut b, deadline)? {
                return Ok(None);
            }
            let p = decode_packet(&b);
            if !is_response(&p) {
                self.queue.push_back(p);
            } else if p[0] as u32 == REQ_TAG | code {
                return Ok(Some(p));
            }
            // A stray response to something else is dropped.
        }
    }

    /// Sends a request and waits for its response; `None` when the daemon reports failure
    /// (negative status) or does not answer in time.
    fn request(&mut self, code: u32, timeout: Duration) -> Result<Option<Packet>, InputError> {
        let p: Packet = [(REQ_TAG | code) as i32, 0, 0, 0, 0, 0, 0, 0];
        self.send_packet(&p)?;
        let resp = self.read_response(code, Instant::now() + timeout)?;
        Ok(resp.filter(|r| r[7] >= 0))
    }

    fn request_string(
        &mut self,
        code: u32,
        timeout: Duration,
    ) -> Result<Option<String>, InputError> {
        let Some(first) = self.request(code, timeout)? else {
            return Ok(None);
        };
        let mut asm = StringAssembler::default();
        let mut pkt = first;
        loop {
            match asm.push(&pkt) {
                Ok(Some(s)) => return Ok(Some(s)),
                Ok(None) => {}
                Err(detail) => return Err(self.proto_err(detail)),
            }
            match self.read_response(code, Instant::now() + timeout)? {
                Some(p) => pkt = p,
                None => return Err(self.proto_err("string response stopped before its end")),
            }
        }
    }

    fn scale(&self, raw: [i32; N_AXES]) -> [f64; N_AXES] {
        raw.map(|v| f64::from(v) / self.full_scale)
    }

    fn handle_packet(&mut self, p: &Packet, now: f64, events: &mut Vec<InputEvent>) {
        if is_response(p) {
            return;
        }
        let ev = match decode_event(p) {
            DaemonEvent::Motion { axes, period_ms } => InputEvent::Motion {
                axes: self.scale(axes),
                period_ms: u32::try_from(period_ms).ok(),
            },
            DaemonEvent::Press(n) => match u8::try_from(n) {
                Ok(n) => InputEvent::ButtonPress(n),
                Err(_) => return,
            },
            DaemonEvent::Release(n) => match u8::try_from(n) {
                Ok(n) => InputEvent::ButtonRelease(n),
                Err(_) => return,
            },
            DaemonEvent::Device { op: 1 } => InputEvent::Disconnected {
                reason: "spacenavd reports the device was removed".into(),
            },
            DaemonEvent::Device { op: 0 } => {
                self.reading.connected = true;
                return;
            }
            _ => return,
        };
        apply_event(&mut self.reading, &ev, now);
        events.push(ev);
    }
}

impl InputSource for SpacenavClient {
    fn name(&self) -> &str {
        "spacenav"
    }

    fn poll(&mut self, now: f64, events: &mut Vec<InputEvent>) -> Result<InputReading, InputError> {
        while let Some(p) = self.queue.pop_front() {
            self.handle_packet(&p, now, events);
        }
        if self.gone {
            return Ok(self.reading);
        }
        let mut tmp = [0u8; 1024];
        let mut closed: Option<String> = None;
        loop {
            match self.stream.read(&mut tmp) {
                Ok(0) => {
                    closed =
                        Some("spacenavd closed the socket (daemon stopped or device gone)".into());
                    break;
                }
                Ok(n) => self.buf.extend_from_slice(&tmp[..n]),
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => {
                    closed = Some(format!("spacenavd socket error: {e}"));
                    break;
                }
            }
        }
        let whole = self.buf.len() / PACKET_BYTES * PACKET_BYTES;
        // Take the buffer out to decode in place (no allocation per poll); a partial packet
        // stays for the next poll.
        let mut buf = std::mem::take(&mut self.buf);
        for chunk in buf[..whole].chunks_exact(PACKET_BYTES) {
            let mut b = [0u8; PACKET_BYTES];
            b.copy_from_slice(chunk);
            let p = decode_packet(&b);
            self.handle_packet(&p, now, events);
        }
        buf.drain(..whole);
        self.buf = buf;
        if let Some(reason) = closed {
            self.gone = true;
            let ev = InputEvent::Disconnected { reason };
            apply_event(&mut self.reading, &ev, now);
            events.push(ev);
        }
        Ok(self.reading)
    }
}

/// Reassembles a chunked string response (protocol 1).
#[derive(Debug, Default)]
pub struct StringAssembler {
    buf: Vec<u8>,
    expect: Option<usize>,
}

impl StringAssembler {
    /// Feeds one response packet. `Ok(Some(s))` when the string is complete, `Ok(None)` when
    /// more chunks follow, `Err` on an inconsistent chunk.
    pub fn push(&mut self, p: &Packet) -> Result<Option<String>, String> {
        let w = p[7];
        if w < 0 {
            return Err(format!("daemon reported status {w}"));
        }
        let remaining = (w & 0xffff) as usize;
        let first = w & REQSTR_CONT_BIT == 0;
        if first {
            self.buf.clear();
            self.expect = Some(remaining);
        }
        match self.expect {
            Some(e) if e == remaining => {}
            Some(e) => {
                return Err(format!(
                    "string chunk says {remaining} bytes remain, expected {e}"
                ));
            }
            None => return Err("continuation chunk without a first chunk".into()),
        }
        let mut bytes = [0u8; REQSTR_CHUNK];
        for i in 0..6 {
            bytes[4 * i..4 * i + 4].copy_from_slice(&p[1 + i].to_ne_bytes());
        }
        let n = remaining.min(REQSTR_CHUNK);
        self.buf.extend_from_slice(&bytes[..n]);
        let left = remaining - n;
        if left == 0 {
            self.expect = None;
            let s = String::from_utf8_lossy(&self.buf).into_owned();
            Ok(Some(s.trim_end_matches('\0').to_string()))
        } else {
            self.expect = Some(left);
            Ok(None)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packet_round_trip_and_decode() {
        let p: Packet = [0, 10, -20, 30, -40, 50, -60, 8];
        let b = encode_packet(&p);
        assert_eq!(&b[4..8], &10i32.to_ne_bytes());
        assert_eq!(decode_packet(&b), p);
        assert_eq!(
            decode_event(&p),
            DaemonEvent::Motion {
                axes: [10, -20, 30, -40, 50, -60],
                period_ms: 8
            }
        );
        assert_eq!(
            decode_event(&[1, 1, 0, 0, 0, 0, 0, 0]),
            DaemonEvent::Press(1)
        );
        assert_eq!(
            decode_event(&[2, 0, 0, 0, 0, 0, 0, 0]),
            DaemonEvent::Release(0)
        );
        assert!(is_response(&[
            (REQ_TAG | req::DEV_NAXES) as i32,
            6,
            0,
            0,
            0,
            0,
            0,
            0
        ]));
        assert!(!is_response(&p));
    }

    fn chunk(s: &[u8], rem: i32) -> Packet {
        let mut b = [0u8; 24];
        b[..s.len()].copy_from_slice(s);
        let mut p: Packet = [(REQ_TAG | req::DEV_NAME) as i32, 0, 0, 0, 0, 0, 0, rem];
        for i in 0..6 {
            p[1 + i] = i32::from_ne_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]]);
        }
        p
    }

    #[test]
    fn string_assembler_joins_chunks_and_rejects_gaps() {
        let name = b"3Dconnexion SpaceMouse Wireless";
        let mut a = StringAssembler::default();
        assert_eq!(a.push(&chunk(&name[..24], name.len() as i32)), Ok(None));
        let rest = (name.len() - 24) as i32;
        assert_eq!(
            a.push(&chunk(&name[24..], rest | REQSTR_CONT_BIT)),
            Ok(Some("3Dconnexion SpaceMouse Wireless".to_string()))
        );
        let mut a = StringAssembler::default();
        assert!(a.push(&chunk(b"abc", 3 | REQSTR_CONT_BIT)).is_err());
        let mut a = StringAssembler::default();
        assert_eq!(a.push(&chunk(&name[..24], 40)), Ok(None));
        assert!(a.push(&chunk(b"x", 3 | REQSTR_CONT_BIT)).is_err());
        assert!(a.push(&chunk(b"", -1)).is_err());
    }
}
