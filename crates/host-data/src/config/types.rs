//! The configuration's types: one struct per section with its defaults, and the
//! serialisation to TOML.

use crate::keys::default_bindings;
use kinematics::ModelParams;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// spacenavd's default socket.
pub const DEFAULT_SPACENAV_SOCKET: &str = "/var/run/spnav.sock";

/// The whole configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Speed limits, gamma, singularity thresholds, insertion step.
    #[serde(default)]
    pub limits: Limits,
    /// Input devices and input safety.
    #[serde(default)]
    pub devices: Devices,
    /// The link to the board daemon.
    #[serde(default)]
    pub link: Link,
    /// Session recording.
    #[serde(default)]
    pub recording: Recording,
    /// The robot model (DH rows, joint limits, mixing matrix, drives); default: the paper's.
    #[serde(default)]
    pub robot: ModelParams,
    /// The collision scene: bore, table, patient, robot geometry and base pose
    /// (`collision::scene::SceneConfig`; see docs/COLLISION.md); the patient may also be
    /// a CT scan (`kind = "ct"`, see docs/IMAGING.md).
    #[serde(default)]
    pub scene: super::ct::SceneSection,
    /// The robot-to-CT registration (`ctbot register`); absent: the nominal placement.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub registration: Option<super::ct::RegistrationSection>,
    /// The loop's step: solver, command frame, pivot, the QP's weights.
    #[serde(default)]
    pub motion: Motion,
    /// The DICOM storage node a session runs for the scanner's check scans.
    #[serde(default)]
    pub dicom: Dicom,
}

/// The DICOM storage node of a session (`[dicom]`): the scanner sends its series here
/// (C-STORE); each is written under `directory/<SeriesInstanceUID>/` (owner-only) and
/// announced when its association is released (docs/PROCEDURE.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Dicom {
    /// Run the node during `ctbot teleop` sessions.
    pub enabled: bool,
    /// Address and port to listen on (`host:port`).
    pub address: String,
    /// The node's AE title (the scanner's "called AE title").
    pub ae_title: String,
    /// Calling AE titles allowed to send; empty: any.
    pub allowed_calling: Vec<String>,
    /// Where the series are written.
    pub directory: PathBuf,
}

impl Default for Dicom {
    fn default() -> Self {
        Self {
            enabled: false,
            address: "0.0.0.0:11112".into(),
            ae_title: "CTBOT".into(),
            allowed_calling: Vec::new(),
            directory: PathBuf::from("received"),
        }
    }
}

/// The loop's step (`[motion]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Motion {
    /// `qp` (the constrained QP, the default) or `dls` (damped least squares, the paper's
    /// loop).
    pub solver: teleop_core::qp::Solver,
    /// The frame of the device's twist: `base`, `tool` or `patient`.
    pub frame: teleop_core::command::CommandFrame,
    /// Pivot mode: the needle line keeps passing through a fixed point.
    pub pivot: bool,
    /// The pivot is this far (m) ahead of the tip along the needle when the loop is armed.
    pub pivot_offset_m: f64,
    /// The QP's weights, distances and limits.
    pub qp: teleop_core::qp::QpParams,
}

impl Default for Motion {
    fn default() -> Self {
        Self {
            solver: teleop_core::qp::Solver::Qp,
            frame: teleop_core::command::CommandFrame::Base,
            pivot: false,
            pivot_offset_m: 0.0,
            qp: teleop_core::qp::QpParams::default(),
        }
    }
}

/// Motion limits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Cartesian speed limit of frame 6 (m/s).
    pub cartesian_speed_max_m_s: f64,
    /// Angular speed limit of frame 6 (rad/s).
    pub angular_speed_max_rad_s: f64,
    /// Initial gamma, in `[gamma_min, 1]`.
    pub gamma_default: f64,
    /// Gamma change per side-button or key press.
    pub gamma_step: f64,
    /// Smallest gamma, > 0.
    pub gamma_min: f64,
    /// Needle insertion/retraction per key press (m); the paper uses 0.1 mm.
    pub insertion_step_m: f64,
    /// Per-joint speed of joint-space moves (pre-positioning): m/s for the prismatic
    /// joints, rad/s for the revolute ones.
    pub joint_move_speed: [f64; 7],
    /// Mirror mode: a tip divergence (m) between command and measurement above this is
    /// reported.
    pub mirror_divergence_m: f64,
    /// Singularity handling by the Jacobian condition number.
    pub singularity: Singularity,
    /// The collision gate and the collision scaling of the loop.
    pub collision: CollisionLimits,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            cartesian_speed_max_m_s: 0.01,
            angular_speed_max_rad_s: 0.2,
            gamma_default: 0.5,
            gamma_step: 0.1,
            gamma_min: 0.1,
            insertion_step_m: 1e-4,
            joint_move_speed: [0.01, 0.01, 0.1, 0.1, 0.1, 0.1, 0.01],
            mirror_divergence_m: 0.002,
            singularity: Singularity::default(),
            collision: CollisionLimits::default(),
        }
    }
}

/// The collision gate's margin and the loop's collision scaling.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollisionLimits {
    /// A configuration closer than this (m) to the bore, table, patient or itself is
    /// never commanded.
    pub margin_m: f64,
    /// Clearance (m) below which motion toward an obstacle slows.
    pub slow_distance_m: f64,
    /// Clearance (m) at which motion toward an obstacle stops.
    pub stop_distance_m: f64,
    /// Rate (1/m) of the scaling `1 - exp(-rate (d - stop_distance))`.
    pub rate_per_m: f64,
}

impl Default for CollisionLimits {
    fn default() -> Self {
        Self {
            margin_m: 0.002,
            slow_distance_m: 0.02,
            stop_distance_m: 0.002,
            rate_per_m: 300.0,
        }
    }
}

/// Singularity thresholds (MoveIt Servo's defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Singularity {
    /// Condition number above which motion towards the singularity slows down.
    pub decelerate_condition: f64,
    /// Condition number at which motion towards the singularity stops (moving away is
    /// always allowed).
    pub halt_condition: f64,
}

impl Default for Singularity {
    fn default() -> Self {
        Self {
            decelerate_condition: 17.0,
            halt_condition: 30.0,
        }
    }
}

/// Which input the host uses by default (`--input` overrides it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputKind {
    /// spacenavd's socket.
    Spacenav,
    /// Direct HID.
    Hid,
    /// Terminal keyboard only.
    Keyboard,
}

/// Input devices.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Devices {
    /// Default input.
    pub input: InputKind,
    /// The 6-DoF device, through spacenavd (the shaping also applies to direct HID).
    pub spacenav: Spacenav,
    /// Direct HID.
    pub hid: Hid,
    /// The keyboard.
    pub keyboard: Keyboard,
    /// The deadman.
    pub deadman: Deadman,
}

impl Default for Devices {
    fn default() -> Self {
        Self {
            input: InputKind::Spacenav,
            spacenav: Spacenav::default(),
            hid: Hid::default(),
            keyboard: Keyboard::default(),
            deadman: Deadman::default(),
        }
    }
}

/// The 6-DoF device and its shaping.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Spacenav {
    /// spacenavd's socket.
    pub socket: PathBuf,
    /// Negotiate protocol 1 (device name, axes, buttons).
    pub negotiate: bool,
    /// Timeout of the negotiation and of each request (ms).
    pub timeout_ms: u64,
    /// Raw value of a full deflection (readings are raw / full_scale).
    pub full_scale: f64,
    /// Deadzone in normalised units, `[0, 1)`.
    pub deadzone: f64,
    /// Full-deflection rate per axis `[x, y, z, rx, ry, rz]`: m/s, then rad/s.
    pub scale: [f64; 6],
    /// Sign per axis, +1 or -1.
    pub sign: [f64; 6],
    /// An axis outside the deadzone that holds one value longer than this is stuck (s).
    pub stuck_timeout_s: f64,
    /// Side button that decreases gamma.
    pub gamma_down_button: u8,
    /// Side button that increases gamma.
    pub gamma_up_button: u8,
}

impl Default for Spacenav {
    fn default() -> Self {
        Self {
            socket: PathBuf::from(DEFAULT_SPACENAV_SOCKET),
            negotiate: true,
            timeout_ms: 300,
            full_scale: 350.0,
            deadzone: 0.05,
            scale: [0.01, 0.01, 0.01, 0.2, 0.2, 0.2],
            sign: [1.0; 6],
            stuck_timeout_s: 5.0,
            gamma_down_button: 0,
            gamma_up_button: 1,
        }
    }
}

/// Direct HID.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Hid {
    /// USB vendor id to open; 0 = the first known 3Dconnexion device.
    pub vendor_id: u16,
    /// USB product id to open (with `vendor_id`).
    pub product_id: u16,
}

/// The keyboard.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Keyboard {
    /// Action -> key names. Esc, Space and Ctrl-C always stop.
    pub map: BTreeMap<String, Vec<String>>,
    /// A held key counts as released after this long without a repeat (s).
    pub hold_s: f64,
}

impl Default for Keyboard {
    fn default() -> Self {
        Self {
            map: default_bindings(),
            hold_s: 0.6,
        }
    }
}

/// Where the deadman comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeadmanKind {
    /// The `deadman` key, held.
    Key,
    /// A device button, held.
    Button,
    /// None: only for scripted input and simulation.
    None,
}

/// The deadman.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Deadman {
    /// Key, button or none.
    pub source: DeadmanKind,
    /// The device button, when `source = "button"`.
    pub button: u8,
}

impl Default for Deadman {
    fn default() -> Self {
        Self {
            source: DeadmanKind::Key,
            button: 2,
        }
    }
}

/// The link to the board daemon.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Link {
    /// Board address (host name or IP).
    pub address: String,
    /// TCP port.
    pub port: u16,
    /// File holding the shared authentication key (hex, at least 32 bytes), readable by
    /// its owner only (mode 0600); empty = use `key`.
    pub key_file: String,
    /// The shared key in hex (at least 64 hex digits, 32 bytes); empty = use `key_file`.
    pub key: String,
    /// Heartbeat period (ms).
    pub heartbeat_ms: u64,
    /// The link is lost after this long without traffic (ms).
    pub timeout_ms: u64,
    /// First reconnect delay (ms), doubled on each failure.
    pub reconnect_initial_ms: u64,
    /// Largest reconnect delay (ms).
    pub reconnect_max_ms: u64,
}

impl Default for Link {
    fn default() -> Self {
        Self {
            address: "127.0.0.1".into(),
            port: 7878,
            key_file: String::new(),
            key: String::new(),
            heartbeat_ms: 50,
            timeout_ms: 1000,
            reconnect_initial_ms: 100,
            reconnect_max_ms: 5000,
        }
    }
}

/// MCAP compression.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    /// zstd chunks.
    Zstd,
    /// lz4 chunks.
    Lz4,
    /// Uncompressed chunks.
    None,
}

/// Session recording.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Recording {
    /// Record sessions at all.
    pub enabled: bool,
    /// Directory of the MCAP files.
    pub directory: PathBuf,
    /// Chunks are flushed at least this often (s), so a crash loses at most this much;
    /// in (0, 1].
    pub flush_period_s: f64,
    /// Chunk compression.
    pub compression: Compression,
}

impl Default for Recording {
    fn default() -> Self {
        Self {
            enabled: true,
            directory: PathBuf::from("recordings"),
            flush_period_s: 0.5,
            compression: Compression::Zstd,
        }
    }
}

impl Config {
    /// Serialises the configuration to TOML (without comments).
    pub fn to_toml(&self) -> String {
        // Every field is a plain number, string, bool, array or table: serialisation
        // cannot fail.
        toml::to_string(self).unwrap_or_default()
    }
}
