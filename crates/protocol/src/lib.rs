//! Binary wire protocol between the teleoperation host and the board daemon
//! (`hps-controller`).
//!
//! `no_std` and allocation-free (the optional `std` feature adds the blocking TCP
//! [`client`], key files and the CSPRNG helper). Every frame is
//!
//! ```text
//! offset size field
//! 0      2    magic "CT"
//! 2      1    wire format version (WIRE_VERSION = 2)
//! 3      1    message type (MsgType)
//! 4      8    frame counter (u64; 0 in the handshake, then strictly increasing per direction)
//! 12     2    payload length (u16, <= MAX_PAYLOAD, exact per message type)
//! 14     n    payload (little-endian fields)
//! 14+n   16   trailer: handshake frames a SHA-256 checksum (first 16 bytes),
//!             session frames HMAC-SHA256(direction key, bytes 0 .. 14+n) (first 16 bytes)
//! ```
//!
//! The session starts with a mutual handshake ([`session`]): the host sends [`Hello`]
//! (protocol version, requested [`Role`], a random nonce); the board answers [`Welcome`]
//! with a random challenge or [`Reject`] with a [`RejectReason`] (an old 1.x peer gets
//! its refusal in its own frame format, [`encode_legacy_reject`]). Both derive
//! per-direction session keys with HKDF-SHA256 from the pre-shared key, both random
//! values and the transcript; [`Auth`] and [`AuthResult`] carry the two Finished tags
//! that prove knowledge of the key and that nobody altered the handshake. From then on
//! every frame in both directions is sealed ([`session::Sealer`] / [`session::Opener`]):
//! a frame with a wrong tag, or a counter not above the last one, ends the session.
//! Only the one [`Role::Commander`] may move the robot; observers receive [`Status`].
//!
//! Setpoints ([`Setpoints`]) travel in motor encoder counts ([`Units::Counts`]) or in
//! joint units ([`Units::Joint`], metres / radians of q1..q7, the eighth value in counts),
//! which the board converts with its kinematic model. Decoding never panics: malformed,
//! truncated, oversized, out-of-range, non-finite or unauthenticated input yields a
//! [`DecodeError`].
#![no_std]
#![cfg_attr(docsrs, feature(doc_cfg))]

#[cfg(feature = "std")]
extern crate std;

pub mod auth;
#[cfg(feature = "std")]
pub mod client;
mod frame;
mod message;
#[cfg(feature = "std")]
pub mod random;
pub mod session;
mod wire;

pub use frame::{
    Frame, HEADER_LEN, Header, LEGACY_REJECT_LEN, MAGIC, MAX_FRAME, MAX_PAYLOAD, TAG_LEN,
    WIRE_VERSION, decode_plain, encode_legacy_reject, encode_plain, legacy_frame_len, parse_header,
};
pub use message::*;

/// Protocol version carried by [`Hello`] and [`Welcome`]. Peers with a different major
/// version are rejected during the handshake.
pub const PROTOCOL_VERSION: Version = Version { major: 2, minor: 1 };

/// Number of motor axes on the board (7 used + 1 spare).
pub const N_AXES: usize = 8;

/// Number of auxiliary (joint-side) encoders.
pub const N_AUX: usize = 4;

/// Largest magnitude of a setpoint in counts (2^53: exact in f64).
pub const MAX_SETPOINT_COUNTS: f64 = 9_007_199_254_740_992.0;

/// Largest magnitude of a setpoint in joint units (m or rad); anything beyond is garbage.
pub const MAX_SETPOINT_JOINT: f64 = 1000.0;

/// Failure to decode a frame. No variant ever causes motion.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DecodeError {
    /// More bytes are needed; `needed` is the total frame length known so far.
    Incomplete {
        /// Total number of bytes needed for the frame (at least the header).
        needed: usize,
    },
    /// The frame does not start with [`MAGIC`].
    BadMagic,
    /// The wire format version byte is not [`WIRE_VERSION`].
    UnsupportedWireVersion(u8),
    /// The payload length exceeds [`MAX_PAYLOAD`].
    Oversized(usize),
    /// The checksum of a plain (handshake) frame does not match.
    BadChecksum,
    /// The authentication tag of a sealed frame does not verify: the frame was altered,
    /// injected, or belongs to another session or direction.
    BadTag,
    /// A sealed frame's counter is not above the last accepted one (replay or reorder).
    Replayed {
        /// Counter carried by the frame.
        counter: u64,
        /// The last accepted counter.
        last: u64,
    },
    /// A sealed frame's counter skips one or more (a frame of the reliable stream was
    /// dropped on the way: a relay without the key can drop, but not forge).
    Gap {
        /// Counter carried by the frame.
        counter: u64,
        /// The counter expected (the last accepted one plus one).
        expected: u64,
    },
    /// A session message arrived in a plain frame (before the session exists).
    ExpectedHandshake(MsgType),
    /// A handshake message arrived inside an established session.
    UnexpectedHandshake(MsgType),
    /// Unknown message type byte.
    UnknownType(u8),
    /// The payload length does not match the message type.
    BadLength {
        /// Message type.
        msg: MsgType,
        /// Received payload length.
        got: usize,
        /// Length the type requires.
        expected: usize,
    },
    /// An enumerated field holds an undefined value.
    InvalidEnum {
        /// Field name.
        field: &'static str,
        /// Received raw value.
        value: u8,
    },
    /// A floating-point field is NaN or infinite.
    NotFinite {
        /// Field name.
        field: &'static str,
    },
    /// A numeric field is outside its allowed range.
    OutOfRange {
        /// Field name.
        field: &'static str,
    },
}

impl core::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            DecodeError::Incomplete { needed } => {
                write!(f, "incomplete frame: {needed} bytes needed")
            }
            DecodeError::BadMagic => write!(f, "bad frame magic"),
            DecodeError::UnsupportedWireVersion(v) => {
                write!(f, "unsupported wire version {v} (expected {WIRE_VERSION})")
            }
            DecodeError::Oversized(n) => write!(f, "payload of {n} bytes exceeds {MAX_PAYLOAD}"),
            DecodeError::BadChecksum => write!(f, "handshake frame checksum mismatch"),
            DecodeError::BadTag => write!(f, "authentication tag does not verify"),
            DecodeError::Replayed { counter, last } => {
                write!(f, "frame counter {counter} not above the last one ({last})")
            }
            DecodeError::Gap { counter, expected } => write!(
                f,
                "frame counter {counter} skips from {expected}: frames were dropped on the way"
            ),
            DecodeError::ExpectedHandshake(t) => {
                write!(f, "{t:?} before the session is established")
            }
            DecodeError::UnexpectedHandshake(t) => {
                write!(f, "handshake message {t:?} inside a session")
            }
            DecodeError::UnknownType(t) => write!(f, "unknown message type {t:#04x}"),
            DecodeError::BadLength { msg, got, expected } => {
                write!(f, "{msg:?} payload is {got} bytes, expected {expected}")
            }
            DecodeError::InvalidEnum { field, value } => {
                write!(f, "invalid value {value} for {field}")
            }
            DecodeError::NotFinite { field } => write!(f, "{field} is not finite"),
            DecodeError::OutOfRange { field } => write!(f, "{field} is out of range"),
        }
    }
}

impl core::error::Error for DecodeError {}

/// Failure to encode a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EncodeError {
    /// The output buffer is too small; `needed` bytes are required.
    BufferTooSmall {
        /// Bytes required.
        needed: usize,
    },
    /// A field cannot be represented (NaN, infinity or out of range); the frame would be
    /// rejected by the peer, so it is not produced.
    InvalidField(&'static str),
    /// A session message cannot travel in a plain frame.
    RequiresSession(MsgType),
    /// A handshake message cannot travel in a sealed frame.
    HandshakeOnly(MsgType),
    /// The frame counter would wrap (after 2^64 - 1 frames): the session must end.
    CounterExhausted,
}

impl core::fmt::Display for EncodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            EncodeError::BufferTooSmall { needed } => {
                write!(f, "output buffer too small ({needed} bytes needed)")
            }
            EncodeError::InvalidField(field) => {
                write!(f, "field {field} is not encodable (NaN or out of range)")
            }
            EncodeError::RequiresSession(t) => {
                write!(f, "{t:?} travels only in an established session")
            }
            EncodeError::HandshakeOnly(t) => write!(f, "{t:?} belongs to the handshake"),
            EncodeError::CounterExhausted => write!(f, "frame counter exhausted"),
        }
    }
}

impl core::error::Error for EncodeError {}
