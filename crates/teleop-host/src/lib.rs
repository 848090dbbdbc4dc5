//! Teleoperation host of the CT-bore needle robot: input devices, the host's configuration
//! file and MCAP session recording.
//!
//! Modules:
//! - [`input`]: device-independent readings and events, the spacenavd socket client, HID
//!   report parsing for SpaceMouse devices, the terminal keyboard, scripted input and its
//!   recorder, and the [`input::InputGuard`] that turns raw input into gated motion.
//! - [`config`]: the one TOML file of the host, validated with messages naming the key.
//! - [`recording`]: the MCAP session recorder (Foxglove well-known schemas, JSON
//!   encoding) and a reader for replay and tests.
//!
//! The 400 Hz teleoperation loop, the board link, the simulation and the modes are built
//! on these modules (see `docs/TELEOP.md`).

#[macro_use]
pub mod schema;
pub mod app;
pub mod config;
pub mod cycle;
pub mod demo;
pub mod gate;
pub mod input;
pub mod link;
pub mod logger;
pub mod recording;
pub mod scene_view;
pub mod session;
pub mod settings;
pub mod teleop;
