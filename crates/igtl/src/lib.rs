//! OpenIGTLink for the host: the wire format ([`codec`]: the protocol-2 header with its
//! CRC-64, TRANSFORM, POSITION, POINT, STRING, STATUS and IMAGE) and a server on its own thread
//! ([`server`]) that exchanges with a real-time loop only through bounded, non-blocking
//! queues. Beyond `std` it uses only the `crc` crate (the header's CRC-64 ECMA-182).

pub mod codec;
pub mod image;
pub mod server;

pub use codec::{Body, DecodeError, DeviceName, Message, Name, Point, StatusCode, Timestamp};
pub use image::Image;
pub use server::{ClientId, Event, Server, ServerOptions, Stats, Target};

#[cfg(test)]
mod tests;
