//! Binary wire protocol between the teleoperation host and the board daemon
//! (`hps-controller`).
//!
//! `no_std` and allocation-free (the optional `std` feature adds the blocking TCP
//! [`client`]). Every frame is
//!
//! ```text
//! offset size field
//! 0      2    magic "CT"
//! 2      1    wire format version (WIRE_VERSION)
//! 3      1    message type (MsgType)
//! 4      4    sequence number (u32, sender-local, incremented per frame)
//! 8      2    payload length (u16, <= MAX_PAYLOAD, exact per message type)
//! 10     n    payload (little-endian fields)
//! 10+n   4    CRC-32 (IEEE) of bytes 0 .. 10+n
//! ```
//!
//! The session starts with a handshake: the host sends [`Hello`] (protocol version and
//! requested [`Role`]); the board answers [`Welcome`] with a random challenge or
//! [`Reject`] with a [`RejectReason`] (e.g. an incompatible version). The host proves
//! knowledge of the pre-shared key with [`Auth`] (HMAC-SHA256, see [`auth`]); the board
//! answers [`AuthResult`] with the granted role and its own proof. Only the one
//! [`Role::Commander`] may move the robot; observers receive [`Status`] only.
//!
//! Setpoints ([`Setpoints`]) travel in motor encoder counts ([`Units::Counts`]) or in
//! joint units ([`Units::Joint`], metres / radians of q1..q7, the eighth value in counts),
//! which the board converts with its kinematic model. Decoding never panics: malformed,
//! truncated, oversized, out-of-range or non-finite input yields a [`DecodeError`].
#![no_std]
#![cfg_attr(docsrs, feature(doc_cfg))]

#[cfg(feature = "std")]
extern crate std;

pub mod auth;
#[cfg(feature = "std")]
pub mod client;
mod frame;
mod message;
mod wire;

pub use frame::{
    CRC_LEN, Frame, HEADER_LEN, MAGIC, MAX_FRAME, MAX_PAYLOAD, WIRE_VERSION, decode_frame,
    encode_frame, frame_len_from_header,
};
pub use message::*;

/// Protocol version carried by [`Hello`] and [`Welcome`]. Peers with a different major
/// version are rejected during the handshake.
pub const PROTOCOL_VERSION: Version = Version { major: 1, minor: 0 };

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
    /// The CRC does not match.
    BadCrc {
        /// CRC carried by the frame.
        got: u32,
        /// CRC computed over the received bytes.
        computed: u32,
    },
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
            DecodeError::BadCrc { got, computed } => {
                write!(
                    f,
                    "CRC mismatch: frame {got:#010x}, computed {computed:#010x}"
                )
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
        }
    }
}

impl core::error::Error for EncodeError {}
