//! Framing: header, payload, 16-byte trailer (checksum or authentication tag).
//!
//! Handshake messages ([`MsgType::is_handshake`]) travel in *plain* frames: counter 0
//! and a keyless checksum (the first 16 bytes of SHA-256 over header and payload) that
//! catches corruption; their authenticity comes from the handshake itself, which MACs
//! the transcript (see [`crate::session`]). Every other message travels in a *sealed*
//! frame of an established session, whose trailer is an HMAC tag under the
//! per-direction key and whose counter must strictly increase; see
//! [`crate::session::Sealer`] and [`crate::session::Opener`].

use crate::message::{Message, MsgType};
use crate::wire::{Reader, Writer};
use crate::{DecodeError, EncodeError};
use sha2::{Digest, Sha256};

/// Frame magic.
pub const MAGIC: [u8; 2] = *b"CT";
/// Wire format version carried in every frame header.
pub const WIRE_VERSION: u8 = 2;
/// Header length: magic (2), version (1), type (1), counter (8), payload length (2).
pub const HEADER_LEN: usize = 14;
/// Trailer length: checksum of a plain frame or tag of a sealed frame.
pub const TAG_LEN: usize = 16;
/// Largest payload accepted.
pub const MAX_PAYLOAD: usize = 512;
/// Largest frame.
pub const MAX_FRAME: usize = HEADER_LEN + MAX_PAYLOAD + TAG_LEN;

/// A decoded frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// The sender's frame counter (0 for plain handshake frames, strictly increasing
    /// from 1 per direction in a session).
    pub counter: u64,
    /// The message.
    pub message: Message,
}

/// Writes header and payload of `msg` into `out`; returns the body length (header +
/// payload). The caller appends the trailer.
pub(crate) fn encode_body(
    counter: u64,
    msg: &Message,
    out: &mut [u8],
) -> Result<usize, EncodeError> {
    msg.validate()?;
    let t = msg.msg_type();
    let len = t.payload_len();
    let total = HEADER_LEN + len + TAG_LEN;
    if out.len() < total {
        return Err(EncodeError::BufferTooSmall { needed: total });
    }
    let mut w = Writer::new(&mut out[..HEADER_LEN + len]);
    w.bytes(&MAGIC);
    w.u8(WIRE_VERSION);
    w.u8(t.as_u8());
    w.u64(counter);
    w.u16(len as u16);
    msg.write_payload(&mut w);
    debug_assert_eq!(w.pos(), HEADER_LEN + len);
    Ok(HEADER_LEN + len)
}

fn checksum(body: &[u8]) -> [u8; TAG_LEN] {
    let d = Sha256::digest(body);
    let mut c = [0u8; TAG_LEN];
    c.copy_from_slice(&d[..TAG_LEN]);
    c
}

/// Encodes a handshake message ([`MsgType::is_handshake`]) as a plain frame; returns
/// the frame length. Session messages are refused: they only travel sealed.
pub fn encode_plain(msg: &Message, out: &mut [u8]) -> Result<usize, EncodeError> {
    if !msg.msg_type().is_handshake() {
        return Err(EncodeError::RequiresSession(msg.msg_type()));
    }
    let body = encode_body(0, msg, out)?;
    let c = checksum(&out[..body]);
    out[body..body + TAG_LEN].copy_from_slice(&c);
    Ok(body + TAG_LEN)
}

/// A validated header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Message type.
    pub msg_type: MsgType,
    /// Frame counter.
    pub counter: u64,
    /// Total frame length (header, payload, trailer).
    pub frame_len: usize,
}

/// Validates a header (at least [`HEADER_LEN`] bytes): magic, wire version, a known
/// type and its exact payload length.
///
/// Stream readers call this after receiving the header to know how much more to read.
pub fn parse_header(buf: &[u8]) -> Result<Header, DecodeError> {
    let head = buf
        .get(..HEADER_LEN)
        .ok_or(DecodeError::Incomplete { needed: HEADER_LEN })?;
    if head[0..2] != MAGIC {
        return Err(DecodeError::BadMagic);
    }
    if head[2] != WIRE_VERSION {
        return Err(DecodeError::UnsupportedWireVersion(head[2]));
    }
    let t = MsgType::from_u8(head[3]).map_err(|_| DecodeError::UnknownType(head[3]))?;
    let mut c = [0u8; 8];
    c.copy_from_slice(&head[4..12]);
    let counter = u64::from_le_bytes(c);
    let len = u16::from_le_bytes([head[12], head[13]]) as usize;
    if len > MAX_PAYLOAD {
        return Err(DecodeError::Oversized(len));
    }
    let expected = t.payload_len();
    if len != expected {
        return Err(DecodeError::BadLength {
            msg: t,
            got: len,
            expected,
        });
    }
    Ok(Header {
        msg_type: t,
        counter,
        frame_len: HEADER_LEN + len + TAG_LEN,
    })
}

/// The whole frame at the start of `buf` and its header, or `Incomplete`.
pub(crate) fn split_frame(buf: &[u8]) -> Result<(Header, &[u8]), DecodeError> {
    let h = parse_header(buf)?;
    let frame = buf.get(..h.frame_len).ok_or(DecodeError::Incomplete {
        needed: h.frame_len,
    })?;
    Ok((h, frame))
}

/// Decodes the payload of a frame whose trailer was already checked.
pub(crate) fn decode_payload(h: &Header, frame: &[u8]) -> Result<Message, DecodeError> {
    let mut r = Reader::new(&frame[HEADER_LEN..h.frame_len - TAG_LEN]);
    Message::read_payload(h.msg_type, &mut r)
}

/// Decodes one plain (handshake) frame from the start of `buf`; returns it and the
/// bytes consumed.
///
/// Returns [`DecodeError::Incomplete`] when `buf` holds only part of a frame; every
/// other error means the bytes are not a valid plain frame (a session message here is
/// [`DecodeError::ExpectedHandshake`]). Never panics.
pub fn decode_plain(buf: &[u8]) -> Result<(Frame, usize), DecodeError> {
    let (h, frame) = split_frame(buf)?;
    if !h.msg_type.is_handshake() {
        return Err(DecodeError::ExpectedHandshake(h.msg_type));
    }
    if h.counter != 0 {
        return Err(DecodeError::OutOfRange { field: "counter" });
    }
    let body = h.frame_len - TAG_LEN;
    if checksum(&frame[..body]) != frame[body..] {
        return Err(DecodeError::BadChecksum);
    }
    let message = decode_payload(&h, frame)?;
    Ok((
        Frame {
            counter: 0,
            message,
        },
        h.frame_len,
    ))
}

/// Length of the one frame of wire version 1 this crate still writes: the refusal of
/// an old peer (see [`encode_legacy_reject`]).
pub const LEGACY_REJECT_LEN: usize = 10 + 5 + 4;

/// Encodes `Reject { VersionMismatch, board version }` in the frame format of wire
/// version 1 (10-byte header with a 32-bit sequence, CRC-32 trailer), so that a peer
/// of protocol 1.x can decode the refusal and say why instead of reporting garbage.
pub fn encode_legacy_reject(version: crate::Version) -> [u8; LEGACY_REJECT_LEN] {
    let mut f = [0u8; LEGACY_REJECT_LEN];
    f[0..2].copy_from_slice(&MAGIC);
    f[2] = 1; // wire version 1
    f[3] = MsgType::Reject.as_u8();
    f[4..8].copy_from_slice(&1u32.to_le_bytes());
    f[8..10].copy_from_slice(&5u16.to_le_bytes());
    f[10] = crate::RejectReason::VersionMismatch.as_u8();
    f[11..13].copy_from_slice(&version.major.to_le_bytes());
    f[13..15].copy_from_slice(&version.minor.to_le_bytes());
    let crc = crc32fast::hash(&f[..15]);
    f[15..].copy_from_slice(&crc.to_le_bytes());
    f
}

/// Length of a wire-version-1 frame from its 10-byte header (payload <= 512), for
/// skipping an old peer's first frame before answering it.
pub fn legacy_frame_len(head: &[u8]) -> Option<usize> {
    if head.len() < 10 || head[0..2] != MAGIC || head[2] != 1 {
        return None;
    }
    let len = u16::from_le_bytes([head[8], head[9]]) as usize;
    (len <= MAX_PAYLOAD).then_some(10 + len + 4)
}
