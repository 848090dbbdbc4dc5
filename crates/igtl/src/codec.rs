//! The OpenIGTLink wire format: the 58-byte header and the bodies of TRANSFORM, POSITION,
//! POINT, STRING, STATUS, IMAGE ([`crate::image`]) and the `GET_IMAGE` query.
//!
//! All numbers are big-endian. The header is
//!
//! | field | type | |
//! |---|---|---|
//! | version | u16 | 1 (protocol versions 1 and 2) or 2 (version 3: an extended header) |
//! | type | char\[12\] | `TRANSFORM`, `STRING`, ... zero-padded |
//! | device name | char\[20\] | zero-padded |
//! | timestamp | u64 | seconds (high 32 bits) and a fraction of a second (low 32 bits) |
//! | body size | u64 | bytes after the header |
//! | CRC | u64 | CRC-64 ECMA-182 of the body ([`crc64`]) |
//!
//! [`encode`] writes header version 1 (the protocol-2 format every peer reads; a v3
//! extended header is misread by older peers). [`decode`] reads versions 1 and 2: for
//! version 2 the extended header (`u16` its size, `u16` metadata header size, `u32`
//! metadata size, `u32` message id) and the metadata at the end of the body are skipped.
//! Decoding never panics: every malformed input is a [`DecodeError`].

use crate::image::{Image, decode_image, encode_image};

/// OpenIGTLink's CRC-64 (`igtl_util.c`): CRC-64/ECMA-182, MSB first, initial value 0, no
/// reflection, no final XOR, computed by the `crc` crate.
const CRC64: crc::Crc<u64> = crc::Crc::<u64>::new(&crc::CRC_64_ECMA_182);

/// The CRC-64 of a body, as the header carries it.
pub fn crc64(body: &[u8]) -> u64 {
    CRC64.checksum(body)
}

/// Size of the header (bytes).
pub const HEADER_SIZE: usize = 58;
/// Largest body [`decode`] accepts (bytes); a larger one is [`DecodeError::TooLarge`].
pub const MAX_BODY: u64 = 1 << 20;
/// Size of one POINT element (bytes).
pub const POINT_SIZE: usize = 136;
/// STRING encoding of UTF-8 (the IANA MIBenum).
pub const UTF8: u16 = 106;
/// STRING encoding of US-ASCII (the IANA MIBenum).
pub const US_ASCII: u16 = 3;

/// A fixed-size, zero-padded name (device names, point names).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Name<const N: usize>([u8; N]);

/// A device name (char\[20\]).
pub type DeviceName = Name<20>;

impl<const N: usize> Name<N> {
    /// `s` cut to `N` bytes (at a character boundary).
    pub fn new(s: &str) -> Self {
        let mut end = s.len().min(N);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        let mut b = [0u8; N];
        b[..end].copy_from_slice(&s.as_bytes()[..end]);
        Self(b)
    }

    fn from_field(f: &[u8]) -> Self {
        let mut b = [0u8; N];
        b.copy_from_slice(&f[..N]);
        Self(b)
    }

    /// The name up to the first zero byte (invalid UTF-8 is replaced).
    pub fn as_str(&self) -> std::borrow::Cow<'_, str> {
        let end = self.0.iter().position(|&c| c == 0).unwrap_or(N);
        String::from_utf8_lossy(&self.0[..end])
    }

    /// The raw field.
    pub fn bytes(&self) -> &[u8; N] {
        &self.0
    }
}

impl<const N: usize> std::fmt::Debug for Name<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

impl<const N: usize> Default for Name<N> {
    fn default() -> Self {
        Self([0; N])
    }
}

/// An OpenIGTLink timestamp: seconds and a 32-bit fraction of a second.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub struct Timestamp(pub u64);

impl Timestamp {
    /// From nanoseconds since the UNIX epoch.
    pub fn from_nanos(ns: u64) -> Self {
        let s = ns / 1_000_000_000;
        let frac = ((ns % 1_000_000_000) << 32) / 1_000_000_000;
        Self(((s & 0xFFFF_FFFF) << 32) | frac)
    }

    /// Nanoseconds since the UNIX epoch.
    pub fn nanos(self) -> u64 {
        (self.0 >> 32) * 1_000_000_000 + (((self.0 & 0xFFFF_FFFF) * 1_000_000_000) >> 32)
    }
}

/// A STATUS code (the protocol's table).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u16)]
pub enum StatusCode {
    /// 0: invalid.
    Invalid = 0,
    /// 1: OK.
    Ok = 1,
    /// 2: unknown error.
    UnknownError = 2,
    /// 3: panic mode (emergency).
    Panic = 3,
    /// 4: not found.
    NotFound = 4,
    /// 5: access denied.
    AccessDenied = 5,
    /// 6: busy.
    Busy = 6,
    /// 7: time out.
    TimeOut = 7,
    /// 8: overflow (a message too large).
    Overflow = 8,
    /// 9: checksum error.
    Checksum = 9,
    /// 10: configuration error.
    ConfigError = 10,
    /// 11: not enough resource.
    Resource = 11,
    /// 12: unknown instruction.
    UnknownInstruction = 12,
    /// 13: device not ready.
    NotReady = 13,
    /// 14: manual mode.
    ManualMode = 14,
    /// 15: device disabled.
    Disabled = 15,
    /// 16: device not present.
    NotPresent = 16,
    /// 17: unknown version.
    UnknownVersion = 17,
    /// 18: hardware failure.
    HardwareFailure = 18,
    /// 19: exiting (shut down).
    ShutDown = 19,
}

impl StatusCode {
    /// The code of a number (unknown numbers are `Invalid`).
    pub fn from_u16(v: u16) -> Self {
        use StatusCode::*;
        [
            Invalid,
            Ok,
            UnknownError,
            Panic,
            NotFound,
            AccessDenied,
            Busy,
            TimeOut,
            Overflow,
            Checksum,
            ConfigError,
            Resource,
            UnknownInstruction,
            NotReady,
            ManualMode,
            Disabled,
            NotPresent,
            UnknownVersion,
            HardwareFailure,
            ShutDown,
        ]
        .get(v as usize)
        .copied()
        .unwrap_or(Invalid)
    }
}

/// One element of a POINT message.
#[derive(Clone, Debug, PartialEq)]
pub struct Point {
    /// Name (char\[64\]).
    pub name: Name<64>,
    /// Group (char\[32\]).
    pub group: Name<32>,
    /// Colour (RGBA).
    pub rgba: [u8; 4],
    /// Position (mm in Slicer).
    pub xyz: [f32; 3],
    /// Diameter.
    pub diameter: f32,
    /// Owner (char\[20\]).
    pub owner: Name<20>,
}

/// A message body.
#[derive(Clone, Debug, PartialEq)]
pub enum Body {
    /// IMAGE: a scalar `int16` volume and its geometry.
    Image(Image),
    /// GET_IMAGE: a query for the image named by the device name (an empty body).
    GetImage,
    /// TRANSFORM: the upper 3x4 of a homogeneous matrix, `m[row][col]`.
    Transform([[f32; 4]; 3]),
    /// POSITION: a position and a quaternion `(x, y, z, w)`.
    Position {
        /// Position.
        p: [f32; 3],
        /// Orientation quaternion (x, y, z, w).
        q: [f32; 4],
    },
    /// POINT: a list of points.
    Point(Vec<Point>),
    /// STRING: an encoding (MIBenum) and the text.
    String {
        /// MIBenum of the encoding (3 US-ASCII, 106 UTF-8).
        encoding: u16,
        /// The text.
        text: String,
    },
    /// STATUS: a code, a subcode, an error name and a message.
    Status {
        /// The code.
        code: u16,
        /// A device-specific subcode.
        subcode: i64,
        /// Error name (char\[20\]).
        error_name: Name<20>,
        /// Status message.
        message: String,
    },
}

impl Body {
    /// The message type name of the header.
    pub fn type_name(&self) -> &'static str {
        match self {
            Body::Image(_) => "IMAGE",
            Body::GetImage => "GET_IMAGE",
            Body::Transform(_) => "TRANSFORM",
            Body::Position { .. } => "POSITION",
            Body::Point(_) => "POINT",
            Body::String { .. } => "STRING",
            Body::Status { .. } => "STATUS",
        }
    }

    /// A UTF-8 STRING.
    pub fn string(text: impl Into<String>) -> Self {
        Body::String {
            encoding: UTF8,
            text: text.into(),
        }
    }

    /// A STATUS with `code`, error name `name` and `message`.
    pub fn status(code: StatusCode, name: &str, message: impl Into<String>) -> Self {
        Body::Status {
            code: code as u16,
            subcode: 0,
            error_name: Name::new(name),
            message: message.into(),
        }
    }
}

/// A whole message.
#[derive(Clone, Debug, PartialEq)]
pub struct Message {
    /// Device name.
    pub device: DeviceName,
    /// Timestamp.
    pub timestamp: Timestamp,
    /// Body.
    pub body: Body,
}

/// Why bytes are not a message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DecodeError {
    /// The header version is neither 1 nor 2.
    UnknownVersion(u16),
    /// The body is larger than [`MAX_BODY`].
    TooLarge(u64),
    /// The body's CRC does not match the header's.
    Checksum,
    /// A message type this codec does not read (the name).
    UnsupportedType(String),
    /// The body does not have the layout of its type (the type and why).
    BadBody(&'static str, &'static str),
}

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DecodeError::UnknownVersion(v) => write!(f, "unknown header version {v}"),
            DecodeError::TooLarge(n) => {
                write!(f, "body of {n} bytes is larger than the limit {MAX_BODY}")
            }
            DecodeError::Checksum => write!(f, "CRC-64 of the body does not match the header"),
            DecodeError::UnsupportedType(t) => write!(f, "unsupported message type {t:?}"),
            DecodeError::BadBody(t, why) => write!(f, "malformed {t} body: {why}"),
        }
    }
}

impl std::error::Error for DecodeError {}

impl DecodeError {
    /// The STATUS code a peer gets for this error.
    pub fn status_code(&self) -> StatusCode {
        match self {
            DecodeError::UnknownVersion(_) => StatusCode::UnknownVersion,
            DecodeError::TooLarge(_) => StatusCode::Overflow,
            DecodeError::Checksum => StatusCode::Checksum,
            DecodeError::UnsupportedType(_) => StatusCode::UnknownInstruction,
            DecodeError::BadBody(..) => StatusCode::ConfigError,
        }
    }

    /// Whether the stream can go on after this message (its size was known and sane).
    pub fn recoverable(&self) -> bool {
        !matches!(self, DecodeError::TooLarge(_))
    }
}

/// The fields of a header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Header version.
    pub version: u16,
    /// Message type.
    pub type_name: Name<12>,
    /// Device name.
    pub device: DeviceName,
    /// Timestamp.
    pub timestamp: Timestamp,
    /// Body size (bytes).
    pub body_size: u64,
    /// CRC-64 of the body.
    pub crc: u64,
}

fn be16(b: &[u8]) -> u16 {
    u16::from_be_bytes([b[0], b[1]])
}
fn be32(b: &[u8]) -> u32 {
    u32::from_be_bytes([b[0], b[1], b[2], b[3]])
}
fn be64(b: &[u8]) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[..8]);
    u64::from_be_bytes(a)
}
fn f32s<const N: usize>(b: &[u8]) -> [f32; N] {
    let mut out = [0f32; N];
    for (i, v) in out.iter_mut().enumerate() {
        *v = f32::from_bits(be32(&b[4 * i..]));
    }
    out
}

/// Parses a header from the first [`HEADER_SIZE`] bytes of `b`; `None` when `b` is
/// shorter. The version and size are checked by [`decode`].
pub fn parse_header(b: &[u8]) -> Option<Header> {
    if b.len() < HEADER_SIZE {
        return None;
    }
    Some(Header {
        version: be16(b),
        type_name: Name::from_field(&b[2..14]),
        device: Name::from_field(&b[14..34]),
        timestamp: Timestamp(be64(&b[34..])),
        body_size: be64(&b[42..]),
        crc: be64(&b[50..]),
    })
}

/// Decodes one message from the start of `b`.
///
/// `Ok(None)`: `b` holds no whole message yet. `Ok(Some((m, used)))`: a message of `used`
/// bytes. `Err((e, used))`: a malformed message; `used` is its size when the stream can
/// go on after it ([`DecodeError::recoverable`]), 0 otherwise.
#[allow(clippy::type_complexity)]
pub fn decode(b: &[u8]) -> Result<Option<(Message, usize)>, (DecodeError, usize)> {
    let Some(h) = parse_header(b) else {
        return Ok(None);
    };
    if h.body_size > MAX_BODY {
        return Err((DecodeError::TooLarge(h.body_size), 0));
    }
    let total = HEADER_SIZE + h.body_size as usize;
    if b.len() < total {
        return Ok(None);
    }
    let body = &b[HEADER_SIZE..total];
    let fail = |e| Err((e, total));
    if h.version != 1 && h.version != 2 {
        return fail(DecodeError::UnknownVersion(h.version));
    }
    if crc64(body) != h.crc {
        return fail(DecodeError::Checksum);
    }
    let content = if h.version == 2 {
        match content_v2(body) {
            Ok(c) => c,
            Err(e) => return fail(e),
        }
    } else {
        body
    };
    match decode_body(&h.type_name.as_str(), content) {
        Ok(body) => Ok(Some((
            Message {
                device: h.device,
                timestamp: h.timestamp,
                body,
            },
            total,
        ))),
        Err(e) => fail(e),
    }
}

/// The content of a version-2 body: after the extended header, before the metadata.
fn content_v2(body: &[u8]) -> Result<&[u8], DecodeError> {
    let bad = |why| DecodeError::BadBody("extended header", why);
    if body.len() < 12 {
        return Err(bad("shorter than 12 bytes"));
    }
    let ext = be16(body) as usize;
    let meta = be16(&body[2..]) as usize + be32(&body[4..]) as usize;
    if ext < 12 || ext + meta > body.len() {
        return Err(bad("sizes do not fit the body"));
    }
    Ok(&body[ext..body.len() - meta])
}

fn decode_body(type_name: &str, c: &[u8]) -> Result<Body, DecodeError> {
    match type_name {
        "IMAGE" => decode_image(c)
            .map(Body::Image)
            .map_err(|why| DecodeError::BadBody("IMAGE", why)),
        "GET_IMAGE" => Ok(Body::GetImage),
        "TRANSFORM" => {
            if c.len() != 48 {
                return Err(DecodeError::BadBody("TRANSFORM", "not 48 bytes"));
            }
            let v: [f32; 12] = f32s(c);
            if v.iter().any(|x| !x.is_finite()) {
                return Err(DecodeError::BadBody("TRANSFORM", "not finite"));
            }
            let mut m = [[0f32; 4]; 3];
            for (col, chunk) in v.chunks(3).enumerate() {
                for (row, x) in chunk.iter().enumerate() {
                    m[row][col] = *x;
                }
            }
            Ok(Body::Transform(m))
        }
        "POSITION" => {
            let (p, q) = match c.len() {
                12 => (f32s::<3>(c), [0.0, 0.0, 0.0, 1.0]),
                28 => (f32s::<3>(c), f32s::<4>(&c[12..])),
                _ => return Err(DecodeError::BadBody("POSITION", "not 12 or 28 bytes")),
            };
            if p.iter().chain(q.iter()).any(|x| !x.is_finite()) {
                return Err(DecodeError::BadBody("POSITION", "not finite"));
            }
            Ok(Body::Position { p, q })
        }
        "POINT" => {
            if c.is_empty() || !c.len().is_multiple_of(POINT_SIZE) {
                return Err(DecodeError::BadBody(
                    "POINT",
                    "not a positive multiple of 136 bytes",
                ));
            }
            let mut pts = Vec::with_capacity(c.len() / POINT_SIZE);
            for e in c.chunks(POINT_SIZE) {
                let xyz = f32s::<3>(&e[100..]);
                let diameter = f32::from_bits(be32(&e[112..]));
                if !xyz.iter().all(|x| x.is_finite()) || !diameter.is_finite() {
                    return Err(DecodeError::BadBody("POINT", "not finite"));
                }
                pts.push(Point {
                    name: Name::from_field(&e[..64]),
                    group: Name::from_field(&e[64..96]),
                    rgba: [e[96], e[97], e[98], e[99]],
                    xyz,
                    diameter,
                    owner: Name::from_field(&e[116..136]),
                });
            }
            Ok(Body::Point(pts))
        }
        "STRING" => {
            if c.len() < 4 {
                return Err(DecodeError::BadBody("STRING", "shorter than 4 bytes"));
            }
            let encoding = be16(c);
            let n = be16(&c[2..]) as usize;
            if c.len() != 4 + n {
                return Err(DecodeError::BadBody("STRING", "length does not match"));
            }
            let text = std::str::from_utf8(&c[4..])
                .map_err(|_| DecodeError::BadBody("STRING", "not UTF-8"))?
                .to_string();
            Ok(Body::String { encoding, text })
        }
        "STATUS" => {
            if c.len() < 30 {
                return Err(DecodeError::BadBody("STATUS", "shorter than 30 bytes"));
            }
            let msg = &c[30..];
            let end = msg.iter().position(|&b| b == 0).unwrap_or(msg.len());
            Ok(Body::Status {
                code: be16(c),
                subcode: be64(&c[2..]) as i64,
                error_name: Name::from_field(&c[10..30]),
                message: String::from_utf8_lossy(&msg[..end]).into_owned(),
            })
        }
        other => Err(DecodeError::UnsupportedType(other.to_string())),
    }
}

fn put_f32s(out: &mut Vec<u8>, v: &[f32]) {
    for x in v {
        out.extend_from_slice(&x.to_be_bytes());
    }
}

/// Appends the encoded content of `body` to `out`.
fn encode_body(body: &Body, out: &mut Vec<u8>) {
    match body {
        Body::Image(img) => encode_image(img, out),
        Body::GetImage => {}
        Body::Transform(m) => {
            for ((a, b), c) in m[0].iter().zip(&m[1]).zip(&m[2]) {
                put_f32s(out, &[*a, *b, *c]);
            }
        }
        Body::Position { p, q } => {
            put_f32s(out, p);
            put_f32s(out, q);
        }
        Body::Point(pts) => {
            for e in pts {
                out.extend_from_slice(e.name.bytes());
                out.extend_from_slice(e.group.bytes());
                out.extend_from_slice(&e.rgba);
                put_f32s(out, &e.xyz);
                put_f32s(out, &[e.diameter]);
                out.extend_from_slice(e.owner.bytes());
            }
        }
        Body::String { encoding, text } => {
            let n = text.len().min(u16::MAX as usize);
            let mut end = n;
            while !text.is_char_boundary(end) {
                end -= 1;
            }
            out.extend_from_slice(&encoding.to_be_bytes());
            out.extend_from_slice(&(end as u16).to_be_bytes());
            out.extend_from_slice(&text.as_bytes()[..end]);
        }
        Body::Status {
            code,
            subcode,
            error_name,
            message,
        } => {
            out.extend_from_slice(&code.to_be_bytes());
            out.extend_from_slice(&subcode.to_be_bytes());
            out.extend_from_slice(error_name.bytes());
            let m = message.as_bytes();
            let end = m.iter().position(|&b| b == 0).unwrap_or(m.len());
            out.extend_from_slice(&m[..end]);
            out.push(0);
        }
    }
}

/// Appends `m` as a header-version-1 message to `out` and returns its size.
pub fn encode(m: &Message, out: &mut Vec<u8>) -> usize {
    let start = out.len();
    out.extend_from_slice(&1u16.to_be_bytes());
    out.extend_from_slice(Name::<12>::new(m.body.type_name()).bytes());
    out.extend_from_slice(m.device.bytes());
    out.extend_from_slice(&m.timestamp.0.to_be_bytes());
    out.extend_from_slice(&[0u8; 16]);
    let body_start = out.len();
    encode_body(&m.body, out);
    let size = (out.len() - body_start) as u64;
    let crc = crc64(&out[body_start..]);
    out[start + 42..start + 50].copy_from_slice(&size.to_be_bytes());
    out[start + 50..start + 58].copy_from_slice(&crc.to_be_bytes());
    out.len() - start
}
