//! Framing: header, payload, CRC-32.

use crate::message::{Message, MsgType};
use crate::wire::{Reader, Writer};
use crate::{DecodeError, EncodeError};

/// Frame magic.
pub const MAGIC: [u8; 2] = *b"CT";
/// Wire format version carried in every frame header.
pub const WIRE_VERSION: u8 = 1;
/// Header length: magic (2), version (1), type (1), sequence (4), payload length (2).
pub const HEADER_LEN: usize = 10;
/// Trailer length (CRC-32).
pub const CRC_LEN: usize = 4;
/// Largest payload accepted.
pub const MAX_PAYLOAD: usize = 512;
/// Largest frame.
pub const MAX_FRAME: usize = HEADER_LEN + MAX_PAYLOAD + CRC_LEN;

/// A decoded frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// Sender's frame sequence number.
    pub seq: u32,
    /// The message.
    pub message: Message,
}

/// Encodes `msg` with sequence number `seq` into `out`; returns the frame length.
///
/// Refuses fields the peer would reject (NaN, out-of-range setpoints).
pub fn encode_frame(seq: u32, msg: &Message, out: &mut [u8]) -> Result<usize, EncodeError> {
    msg.validate()?;
    let t = msg.msg_type();
    let len = t.payload_len();
    let total = HEADER_LEN + len + CRC_LEN;
    if out.len() < total {
        return Err(EncodeError::BufferTooSmall { needed: total });
    }
    let (head, _) = out.split_at_mut(total);
    {
        let mut w = Writer::new(head);
        w.bytes(&MAGIC);
        w.u8(WIRE_VERSION);
        w.u8(t.as_u8());
        w.u32(seq);
        w.u16(len as u16);
        msg.write_payload(&mut w);
        debug_assert_eq!(w.pos(), HEADER_LEN + len);
    }
    let crc = crc32fast::hash(&head[..HEADER_LEN + len]);
    head[HEADER_LEN + len..].copy_from_slice(&crc.to_le_bytes());
    Ok(total)
}

/// Validates a header (at least [`HEADER_LEN`] bytes) and returns the total frame length.
///
/// Stream readers call this after receiving the header to know how much more to read.
pub fn frame_len_from_header(buf: &[u8]) -> Result<usize, DecodeError> {
    let head = buf
        .get(..HEADER_LEN)
        .ok_or(DecodeError::Incomplete { needed: HEADER_LEN })?;
    if head[0..2] != MAGIC {
        return Err(DecodeError::BadMagic);
    }
    if head[2] != WIRE_VERSION {
        return Err(DecodeError::UnsupportedWireVersion(head[2]));
    }
    let len = u16::from_le_bytes([head[8], head[9]]) as usize;
    if len > MAX_PAYLOAD {
        return Err(DecodeError::Oversized(len));
    }
    Ok(HEADER_LEN + len + CRC_LEN)
}

/// Decodes one frame from the start of `buf`; returns it and the bytes consumed.
///
/// Returns [`DecodeError::Incomplete`] when `buf` holds only part of a frame; every
/// other error means the bytes are not a valid frame. Never panics.
pub fn decode_frame(buf: &[u8]) -> Result<(Frame, usize), DecodeError> {
    let total = frame_len_from_header(buf)?;
    let frame = buf
        .get(..total)
        .ok_or(DecodeError::Incomplete { needed: total })?;
    let body_end = total - CRC_LEN;
    let got = u32::from_le_bytes([
        frame[body_end],
        frame[body_end + 1],
        frame[body_end + 2],
        frame[body_end + 3],
    ]);
    let computed = crc32fast::hash(&frame[..body_end]);
    if got != computed {
        return Err(DecodeError::BadCrc { got, computed });
    }
    let t = MsgType::from_u8(frame[3]).map_err(|_| DecodeError::UnknownType(frame[3]))?;
    let seq = u32::from_le_bytes([frame[4], frame[5], frame[6], frame[7]]);
    let len = body_end - HEADER_LEN;
    let expected = t.payload_len();
    if len != expected {
        return Err(DecodeError::BadLength {
            msg: t,
            got: len,
            expected,
        });
    }
    let mut r = Reader::new(&frame[HEADER_LEN..body_end]);
    let message = Message::read_payload(t, &mut r)?;
    Ok((Frame { seq, message }, total))
}
