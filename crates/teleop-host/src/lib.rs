//! Teleoperation host of the CT-bore needle robot: input devices, the host's configuration
//! file and MCAP session recording.
//!
//! Modules:
//! - [`input`]: device-independent readings and events, the spacenavd socket client, HID
//!   report parsing for SpaceMouse devices, the terminal keyboard, scripted input and its
//!   recorder, and the [`input::InputGuard`] that turns raw input into gated motion.
//! - [`config`], [`recording`], [`schema`]: the `host-data` crate (the TOML file, the MCAP
//!   recording, the message schemas), shared with the Python module; [`settings`]: the runtime settings resolved from it, in one place.
//! - the loop law is the `teleop-core` crate (DLS or QP step, gate, frames); [`cycle`]:
//!   one host cycle around it as a pure step; [`logger`]: the recorder thread; [`session`]: the 400 Hz
//!   runner; [`link`]: the board link thread; [`app`]: the jobs (demo, replay);
//!   [`ct`]: a CT scan as the patient (scene, placement, the demo on its plan).
//! - [`slicer`]: 3D Slicer over OpenIGTLink (`--igtl`): the workflow and the pose stream;
//!   [`serve`]: the servers of a session (Slicer, the live Foxglove view).
//!
//! See `docs/TELEOP.md`.

pub mod app;
pub mod cli;
pub mod ct;
pub mod ct_demo;
pub mod cycle;
pub mod demo;
pub mod error;
pub mod input;
pub mod link;
pub mod logger;
pub mod scene_view;
pub mod serve;
pub mod session;
pub mod settings;
pub mod setup;
pub mod slicer;

// The data layer (configuration, message schemas, recording) is its own crate, shared with
// the Python module; the host names it as its own modules.
pub use host_data::{config, recording, schema};
