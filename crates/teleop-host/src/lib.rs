//! Teleoperation host of the CT-bore needle robot: input devices, the host's configuration
//! file and MCAP session recording.
//!
//! Modules:
//! - [`input`]: device-independent readings and events, the spacenavd socket client, HID
//!   report parsing for SpaceMouse devices, the terminal keyboard, scripted input and its
//!   recorder, and the [`input::InputGuard`] that turns raw input into gated motion.
//! - [`config`]: the one TOML file of the host, validated with messages naming the key;
//!   [`settings`]: the runtime settings resolved from it, in one place.
//! - [`recording`]: the MCAP session recorder (Foxglove well-known schemas, JSON
//!   encoding; one type per message, its schema derived by [`schema`]) and a typed reader.
//! - the loop law is the `teleop-core` crate (DLS or QP step, gate, frames); [`cycle`]:
//!   one host cycle around it as a pure step; [`logger`]: the recorder thread; [`session`]: the 400 Hz
//!   runner; [`link`]: the board link thread; [`app`]: the jobs (demo, replay);
//!   [`ct`]: a CT scan as the patient (scene, placement, the demo on its plan).
//! - [`slicer`]: 3D Slicer over OpenIGTLink (`--igtl`): the workflow and the pose stream;
//!   [`serve`]: the servers of a session (Slicer, the live Foxglove view).
//!
//! See `docs/TELEOP.md`.

#[macro_use]
pub mod schema;
pub mod app;
pub mod cli;
pub mod config;
pub mod ct;
pub mod ct_demo;
pub mod cycle;
pub mod demo;
pub mod error;
pub mod input;
pub mod link;
pub mod logger;
pub mod recording;
pub mod scene_view;
pub mod serve;
pub mod session;
pub mod settings;
pub mod setup;
pub mod slicer;
