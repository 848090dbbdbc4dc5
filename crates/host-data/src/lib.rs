//! The host's data layer, shared by `ctbot` and the Python module without the host's I/O:
//!
//! - [`config`]: the TOML configuration (one schema with its defaults, unknown keys
//!   refused, validation naming the key path) and [`config::motion_settings`], the loop
//!   law's tuning resolved from it;
//! - [`input`]: the input vocabulary (device state, events, command keys) and [`keys`],
//!   the key names and the key map;
//! - [`schema`]: JSON Schemas derived from the message types;
//! - [`recording`]: the session recording (MCAP): channels, messages, writer and reader.
//!
//! No tokio, no devices, no sockets: files and values only.

#[macro_use]
pub mod schema;
pub mod config;
pub mod input;
pub mod keys;
pub mod recording;
