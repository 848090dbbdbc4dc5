//! Integration tests of teleop-host (one binary, one module per area).

mod calibrate;
mod common;
mod config_cli;
mod ct;
mod hid_reports;
mod recording;
mod script;
mod slicer_ct;
mod spacenav_server;
