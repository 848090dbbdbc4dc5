//! The host's one TOML configuration file.
//!
//! Sections: `robot` (the kinematic model, `kinematics::ModelParams`), `limits`,
//! `devices`, `link`, `recording`. Every key is optional and defaults to the values
//! printed by [`default_toml`] (`ctbot config`); unknown keys are errors. The collision
//! scene is not part of this file yet: the collision crate owns its scene description.
//!
//! Loading goes: defaults (as a TOML table) <- the file, merged table by table (a value,
//! including an array such as `robot.joints` or a key list of `devices.keyboard.map`,
//! replaces the default value; the keyboard map therefore keeps the default bindings of
//! the actions the file does not mention) <- `key.path=value` overrides (CLI flags) ->
//! typed [`Config`] -> [`Config::validate`]. Validation errors name the key path, e.g.
//! `devices.spacenav.deadzone: must be in [0, 1), got 1.5`.

use crate::input::keyboard::{KeyMap, default_bindings};
use crate::input::spacenav::DEFAULT_SOCKET;
use kinematics::{ModelParams, RobotModel};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Why a configuration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read: {message}")]
    Read {
        /// File path.
        path: String,
        /// OS error text.
        message: String,
    },
    /// The TOML does not parse or does not match the expected shape.
    #[error("{origin}{message}")]
    Parse {
        /// `"FILE: "` or empty.
        origin: String,
        /// The parser's message (names the line and the key).
        message: String,
    },
    /// A value is out of range; names the key path.
    #[error("{key}: {message}")]
    Invalid {
        /// Dotted key path, e.g. `devices.spacenav.deadzone`.
        key: String,
        /// What is wrong, with the value.
        message: String,
    },
    /// A `key.path=value` override is malformed.
    #[error("override {text:?}: {message}")]
    Override {
        /// The override as given.
        text: String,
        /// What is wrong.
        message: String,
    },
}

fn invalid(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.to_string(),
        message: message.into(),
    }
}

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
    /// (`collision::scene::SceneConfig`; see docs/COLLISION.md).
    #[serde(default)]
    pub scene: collision::scene::SceneConfig,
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
            socket: PathBuf::from(DEFAULT_SOCKET),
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

fn finite(key: &str, v: f64) -> Result<f64, ConfigError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(key, format!("must be a finite number, got {v}")))
    }
}

fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if finite(key, v)? > 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be > 0, got {v}")))
    }
}

fn non_negative(key: &str, v: f64) -> Result<(), ConfigError> {
    if finite(key, v)? >= 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be >= 0, got {v}")))
    }
}

fn in_unit_interval(key: &str, v: f64) -> Result<(), ConfigError> {
    let v = finite(key, v)?;
    if v > 0.0 && v <= 1.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be in (0, 1], got {v}")))
    }
}

impl Config {
    /// Checks every value; the first problem is returned with its key path.
    pub fn validate(&self) -> Result<(), ConfigError> {
        RobotModel::new(self.robot).map_err(|e| invalid("robot", e.to_string()))?;

        let l = &self.limits;
        positive("limits.cartesian_speed_max_m_s", l.cartesian_speed_max_m_s)?;
        positive("limits.angular_speed_max_rad_s", l.angular_speed_max_rad_s)?;
        in_unit_interval("limits.gamma_min", l.gamma_min)?;
        in_unit_interval("limits.gamma_step", l.gamma_step)?;
        in_unit_interval("limits.gamma_default", l.gamma_default)?;
        if l.gamma_default < l.gamma_min {
            return Err(invalid(
                "limits.gamma_default",
                format!(
                    "must be >= limits.gamma_min ({}), got {}",
                    l.gamma_min, l.gamma_default
                ),
            ));
        }
        positive("limits.insertion_step_m", l.insertion_step_m)?;
        if l.insertion_step_m > 0.005 {
            return Err(invalid(
                "limits.insertion_step_m",
                format!(
                    "must be at most 0.005 m (5 mm) per key press, got {}",
                    l.insertion_step_m
                ),
            ));
        }
        let s = &l.singularity;
        // finite() refuses NaN, so `<=` is the exact negation of `>` here.
        if finite(
            "limits.singularity.decelerate_condition",
            s.decelerate_condition,
        )? <= 1.0
        {
            return Err(invalid(
                "limits.singularity.decelerate_condition",
                format!(
                    "must be > 1 (a condition number), got {}",
                    s.decelerate_condition
                ),
            ));
        }
        if finite("limits.singularity.halt_condition", s.halt_condition)? <= s.decelerate_condition
        {
            return Err(invalid(
                "limits.singularity.halt_condition",
                format!(
                    "must be > limits.singularity.decelerate_condition ({}), got {}",
                    s.decelerate_condition, s.halt_condition
                ),
            ));
        }

        for (i, v) in l.joint_move_speed.iter().enumerate() {
            positive(&format!("limits.joint_move_speed[{i}]"), *v)?;
        }
        positive("limits.mirror_divergence_m", l.mirror_divergence_m)?;
        let c = &l.collision;
        non_negative("limits.collision.margin_m", c.margin_m)?;
        non_negative("limits.collision.stop_distance_m", c.stop_distance_m)?;
        if finite("limits.collision.slow_distance_m", c.slow_distance_m)? <= c.stop_distance_m {
            return Err(invalid(
                "limits.collision.slow_distance_m",
                format!(
                    "must be > limits.collision.stop_distance_m ({}), got {}",
                    c.stop_distance_m, c.slow_distance_m
                ),
            ));
        }
        positive("limits.collision.rate_per_m", c.rate_per_m)?;

        let d = &self.devices;
        let sn = &d.spacenav;
        if sn.socket.as_os_str().is_empty() {
            return Err(invalid("devices.spacenav.socket", "must not be empty"));
        }
        if sn.timeout_ms == 0 {
            return Err(invalid("devices.spacenav.timeout_ms", "must be > 0, got 0"));
        }
        positive("devices.spacenav.full_scale", sn.full_scale)?;
        let dz = finite("devices.spacenav.deadzone", sn.deadzone)?;
        if !(0.0..1.0).contains(&dz) {
            return Err(invalid(
                "devices.spacenav.deadzone",
                format!("must be in [0, 1), got {dz}"),
            ));
        }
        for (i, v) in sn.scale.iter().enumerate() {
            let key = format!("devices.spacenav.scale[{i}]");
            if finite(&key, *v)? < 0.0 {
                return Err(invalid(&key, format!("must be >= 0, got {v}")));
            }
        }
        for (i, v) in sn.sign.iter().enumerate() {
            if *v != 1.0 && *v != -1.0 {
                return Err(invalid(
                    &format!("devices.spacenav.sign[{i}]"),
                    format!("must be 1 or -1, got {v}"),
                ));
            }
        }
        positive("devices.spacenav.stuck_timeout_s", sn.stuck_timeout_s)?;
        for (key, b) in [
            ("devices.spacenav.gamma_down_button", sn.gamma_down_button),
            ("devices.spacenav.gamma_up_button", sn.gamma_up_button),
            ("devices.deadman.button", d.deadman.button),
        ] {
            if b >= 32 {
                return Err(invalid(
                    key,
                    format!("must be a button number 0..31, got {b}"),
                ));
            }
        }
        if sn.gamma_down_button == sn.gamma_up_button {
            return Err(invalid(
                "devices.spacenav.gamma_up_button",
                format!(
                    "must differ from devices.spacenav.gamma_down_button ({})",
                    sn.gamma_down_button
                ),
            ));
        }
        if d.deadman.source == DeadmanKind::Button
            && (d.deadman.button == sn.gamma_down_button || d.deadman.button == sn.gamma_up_button)
        {
            return Err(invalid(
                "devices.deadman.button",
                format!("button {} is already a gamma button", d.deadman.button),
            ));
        }
        if (d.hid.vendor_id == 0) != (d.hid.product_id == 0) {
            return Err(invalid(
                "devices.hid.product_id",
                "set both devices.hid.vendor_id and devices.hid.product_id, or neither",
            ));
        }
        KeyMap::from_bindings(&d.keyboard.map)
            .map_err(|e| invalid("devices.keyboard.map", e.to_string()))?;
        positive("devices.keyboard.hold_s", d.keyboard.hold_s)?;

        let k = &self.link;
        if k.address.trim().is_empty() {
            return Err(invalid("link.address", "must not be empty"));
        }
        if k.port == 0 {
            return Err(invalid("link.port", "must be 1..65535, got 0"));
        }
        if !k.key.is_empty() && !k.key_file.is_empty() {
            return Err(invalid(
                "link.key",
                "set link.key or link.key_file, not both",
            ));
        }
        if !k.key.is_empty()
            && (k.key.len() < 32
                || !k.key.len().is_multiple_of(2)
                || !k.key.bytes().all(|b| b.is_ascii_hexdigit()))
        {
            return Err(invalid(
                "link.key",
                format!(
                    "must be an even number (>= 32) of hex digits, got {} characters",
                    k.key.len()
                ),
            ));
        }
        if k.heartbeat_ms == 0 {
            return Err(invalid("link.heartbeat_ms", "must be > 0, got 0"));
        }
        if k.timeout_ms <= k.heartbeat_ms {
            return Err(invalid(
                "link.timeout_ms",
                format!(
                    "must be > link.heartbeat_ms ({}), got {}",
                    k.heartbeat_ms, k.timeout_ms
                ),
            ));
        }
        if k.reconnect_initial_ms == 0 {
            return Err(invalid("link.reconnect_initial_ms", "must be > 0, got 0"));
        }
        if k.reconnect_max_ms < k.reconnect_initial_ms {
            return Err(invalid(
                "link.reconnect_max_ms",
                format!(
                    "must be >= link.reconnect_initial_ms ({}), got {}",
                    k.reconnect_initial_ms, k.reconnect_max_ms
                ),
            ));
        }

        let r = &self.recording;
        if r.directory.as_os_str().is_empty() {
            return Err(invalid("recording.directory", "must not be empty"));
        }
        in_unit_interval("recording.flush_period_s", r.flush_period_s)?;
        Ok(())
    }

    /// Serialises the configuration to TOML (without comments).
    pub fn to_toml(&self) -> String {
        // Every field is a plain number, string, bool, array or table: serialisation
        // cannot fail.
        toml::to_string(self).unwrap_or_default()
    }
}

/// Sets `path = value` in `table`, creating intermediate tables. `value` is parsed as a TOML
/// value (`0.2`, `true`, `[1, -1, 1, 1, 1, 1]`, `"text"`); anything that does not parse
/// is taken as a string (so `devices.spacenav.socket=/tmp/s.sock` works unquoted).
pub fn apply_override(table: &mut toml::Table, text: &str) -> Result<(), ConfigError> {
    let err = |message: &str| ConfigError::Override {
        text: text.to_string(),
        message: message.to_string(),
    };
    let (path, raw) = text
        .split_once('=')
        .ok_or_else(|| err("expected key.path=value"))?;
    let path = path.trim();
    if path.is_empty() || path.split('.').any(|p| p.trim().is_empty()) {
        return Err(err("empty key in the path"));
    }
    let raw = raw.trim();
    let value = match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let parts: Vec<&str> = path.split('.').map(str::trim).collect();
    let (last, parents) = parts.split_last().ok_or_else(|| err("empty key"))?;
    let mut cur = table;
    for (i, p) in parents.iter().enumerate() {
        let entry = cur
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = match entry {
            toml::Value::Table(t) => t,
            _ => {
                return Err(err(&format!("{} is not a table", parts[..=i].join("."))));
            }
        };
    }
    cur.insert(last.to_string(), value);
    Ok(())
}

const ROBOT_KEYS: [&str; 4] = ["joints", "tool", "mixing", "drives"];
const JOINT_KEYS: [&str; 4] = ["kind", "dh", "lower", "upper"];
const DH_KEYS: [&str; 4] = ["a", "alpha", "d", "theta"];
const DRIVE_KEYS: [&str; 2] = ["counts_per_motor_rev", "gear_ratio"];

fn check_keys(t: &toml::Table, allowed: &[&str], at: &str) -> Result<(), ConfigError> {
    for k in t.keys() {
        if !allowed.contains(&k.as_str()) {
            return Err(invalid(
                &format!("{at}.{k}"),
                format!("unknown key (expected one of {})", allowed.join(", ")),
            ));
        }
    }
    Ok(())
}

/// The kinematics crate's model types accept unknown keys; the host does not.
fn check_robot_keys(root: &toml::Table) -> Result<(), ConfigError> {
    let Some(robot) = root.get("robot") else {
        return Ok(());
    };
    let Some(robot) = robot.as_table() else {
        return Err(invalid("robot", "must be a table"));
    };
    check_keys(robot, &ROBOT_KEYS, "robot")?;
    let arrays = [("joints", &JOINT_KEYS[..]), ("drives", &DRIVE_KEYS[..])];
    for (name, keys) in arrays {
        if let Some(toml::Value::Array(items)) = robot.get(name) {
            for (i, item) in items.iter().enumerate() {
                if let Some(t) = item.as_table() {
                    let at = format!("robot.{name}[{i}]");
                    check_keys(t, keys, &at)?;
                    if let Some(toml::Value::Table(dh)) = t.get("dh") {
                        check_keys(dh, &DH_KEYS, &format!("{at}.dh"))?;
                    }
                }
            }
        }
    }
    if let Some(toml::Value::Table(tool)) = robot.get("tool") {
        check_keys(tool, &DH_KEYS, "robot.tool")?;
    }
    Ok(())
}

/// Merges `over` into `base`: tables merge key by key, every other value (arrays too)
/// replaces the base value.
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Parses and validates a configuration from TOML text with `key.path=value` overrides
/// applied on top. `origin` prefixes parse errors (e.g. the file name).
pub fn parse_config(text: &str, overrides: &[String], origin: &str) -> Result<Config, ConfigError> {
    let user: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
    check_robot_keys(&user)?;
    let mut table: toml::Table =
        Config::default()
            .to_toml()
            .parse()
            .map_err(|e: toml::de::Error| ConfigError::Parse {
                origin: "defaults: ".to_string(),
                message: e.to_string(),
            })?;
    merge(&mut table, user);
    for o in overrides {
        apply_override(&mut table, o)?;
    }
    check_robot_keys(&table)?;
    let cfg: Config = table
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
    cfg.validate()?;
    Ok(cfg)
}

/// Loads a configuration file (or the defaults when `path` is `None`) with overrides.
pub fn load_config(path: Option<&Path>, overrides: &[String]) -> Result<Config, ConfigError> {
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| ConfigError::Read {
                path: p.display().to_string(),
                message: e.to_string(),
            })?;
            parse_config(&text, overrides, &format!("{}: ", p.display()))
        }
        None => parse_config("", overrides, ""),
    }
}

/// The comments of the printed default configuration, by key path (a section's comment
/// goes above its header). The values come from [`Config::default`] alone.
const COMMENTS: &[(&str, &str)] = &[
    (
        "",
        "ctbot host configuration (TOML). Every section and key is optional; the values\n\
         below are the defaults. Unknown keys are errors. Any key can be overridden on the\n\
         command line with --set key.path=value (e.g. --set devices.spacenav.deadzone=0.1).",
    ),
    ("limits", "Motion limits of the 400 Hz loop."),
    (
        "limits.cartesian_speed_max_m_s",
        "Cartesian speed limit of frame 6 (m/s).",
    ),
    (
        "limits.angular_speed_max_rad_s",
        "Angular speed limit of frame 6 (rad/s).",
    ),
    (
        "limits.gamma_default",
        "gamma scales the input as in the paper: p += gamma * v, R = euler2mat(gamma * r) * R.\n\
         It starts at gamma_default and steps by gamma_step within [gamma_min, 1] with the two\n\
         side buttons of the SpaceMouse (or the gamma keys).",
    ),
    ("limits.gamma_step", "Gamma change per button or key press."),
    ("limits.gamma_min", "Smallest gamma, > 0."),
    (
        "limits.insertion_step_m",
        "Needle insertion / retraction per key press (m): 0.1 mm as in the paper.",
    ),
    (
        "limits.joint_move_speed",
        "Per-joint speed of joint-space moves (pre-positioning) [q1..q7]: m/s for the\n\
         prismatic joints, rad/s for the revolute ones.",
    ),
    (
        "limits.mirror_divergence_m",
        "Mirror mode: a tip divergence between command and measurement above this (m) is\n\
         reported.",
    ),
    (
        "limits.singularity",
        "Jacobian condition number: slow down above decelerate_condition, stop motion towards\n\
         the singularity at halt_condition (moving away is always allowed). MoveIt Servo: 17/30.",
    ),
    ("limits.singularity.decelerate_condition", ""),
    ("limits.singularity.halt_condition", ""),
    (
        "limits.collision",
        "The collision gate never commands a configuration closer than margin_m (m) to the\n\
         bore, table, patient or the robot itself. Below slow_distance_m of clearance, motion\n\
         toward the obstacle is scaled by 1 - exp(-rate_per_m (d - stop_distance_m)): zero at\n\
         stop_distance_m (moving away is always allowed).",
    ),
    ("limits.collision.margin_m", ""),
    ("limits.collision.slow_distance_m", ""),
    ("limits.collision.stop_distance_m", ""),
    ("limits.collision.rate_per_m", ""),
    ("devices", "Input devices and input safety."),
    (
        "devices.input",
        "Default input: \"spacenav\" (spacenavd socket), \"hid\" (direct USB HID) or \"keyboard\".",
    ),
    (
        "devices.spacenav",
        "The 6-DoF device through spacenavd (the shaping also applies to direct HID).",
    ),
    ("devices.spacenav.socket", "spacenavd's UNIX socket."),
    (
        "devices.spacenav.negotiate",
        "Negotiate protocol 1 (device name, axes, buttons).",
    ),
    (
        "devices.spacenav.timeout_ms",
        "Timeout of the negotiation and of each request (ms).",
    ),
    (
        "devices.spacenav.full_scale",
        "Raw value of a full deflection; readings are raw / full_scale (about [-1, 1]).",
    ),
    (
        "devices.spacenav.deadzone",
        "Deadzone in normalised units, [0, 1).",
    ),
    (
        "devices.spacenav.scale",
        "Full-deflection rate per axis [x, y, z, rx, ry, rz] in m/s and rad/s.",
    ),
    ("devices.spacenav.sign", "Sign per axis (1 or -1)."),
    (
        "devices.spacenav.stuck_timeout_s",
        "spacenavd sends events only when the reading changes: no event means \"unchanged\". An\n\
         axis outside the deadzone that keeps exactly one value longer than this (s) is treated\n\
         as stuck and stops motion until the device is centred and re-armed.",
    ),
    (
        "devices.spacenav.gamma_down_button",
        "The side button that steps gamma down.",
    ),
    (
        "devices.spacenav.gamma_up_button",
        "The side button that steps gamma up.",
    ),
    (
        "devices.hid",
        "USB ids of the device to open directly; 0/0 = the first known 3Dconnexion device.",
    ),
    ("devices.hid.vendor_id", ""),
    ("devices.hid.product_id", ""),
    ("devices.keyboard", "The terminal keyboard."),
    (
        "devices.keyboard.hold_s",
        "A held key counts as released after hold_s without a key repeat (terminals do not\n\
         report releases); keep it above the terminal's repeat delay.",
    ),
    (
        "devices.keyboard.map",
        "Action = [key names]. Names: a character, or esc enter tab backspace space up down left\n\
         right pageup pagedown home end f1..f12, optionally \"ctrl+\". Esc, Space and Ctrl-C\n\
         always mean stop and cannot be bound to anything else.",
    ),
    (
        "devices.deadman",
        "Motion passes only while the deadman is held: \"key\" (the deadman key), \"button\" (a\n\
         device button, `button`), or \"none\" (scripted input and simulation only).",
    ),
    ("devices.deadman.source", ""),
    ("devices.deadman.button", ""),
    ("link", "The board daemon."),
    ("link.address", "Host name or IP address of the board."),
    ("link.port", "TCP port."),
    (
        "link.key_file",
        "Shared authentication key: a file holding hex, or the hex itself (not both).",
    ),
    ("link.key", ""),
    ("link.heartbeat_ms", "Heartbeat period (ms)."),
    (
        "link.timeout_ms",
        "The link counts as lost after this long without traffic (ms); > heartbeat_ms.",
    ),
    (
        "link.reconnect_initial_ms",
        "Reconnect backoff (ms): starts here and doubles up to reconnect_max_ms.",
    ),
    ("link.reconnect_max_ms", ""),
    (
        "recording",
        "Every session is recorded to an MCAP file in `directory`. Chunks are flushed at least\n\
         every flush_period_s seconds (in (0, 1]) so that a crash loses at most that much.",
    ),
    ("recording.enabled", ""),
    ("recording.directory", ""),
    ("recording.flush_period_s", ""),
    ("recording.compression", "\"zstd\", \"lz4\" or \"none\"."),
    (
        "robot",
        "The robot model: modified-DH rows (Craig), joint kinds and limits (m, rad), the fixed\n\
         tool row, the actuator-to-joint mixing matrix q = M m (rows = joints, lower-triangular)\n\
         and the drives. Default: the paper's Tables I and II. Arrays replace the default whole.",
    ),
    (
        "scene",
        "The collision scene (bore, table, patient, robot geometry and base pose in the bore\n\
         frame); see docs/COLLISION.md for every key.",
    ),
];

fn comment(out: &mut String, path: &str) {
    if let Some((_, c)) = COMMENTS.iter().find(|(p, _)| *p == path) {
        for line in c.lines().filter(|l| !l.is_empty()) {
            out.push_str("# ");
            out.push_str(line.trim_start());
            out.push('\n');
        }
    }
}

fn is_table_array(v: &toml::Value) -> bool {
    matches!(v, toml::Value::Array(a) if !a.is_empty() && a.iter().all(toml::Value::is_table))
}

/// A value as TOML; an array of arrays (a matrix) is written a row per line.
fn value_text(v: &toml::Value) -> String {
    match v {
        toml::Value::Array(rows) if !rows.is_empty() && rows.iter().all(toml::Value::is_array) => {
            let mut s = String::from("[\n");
            for r in rows {
                s.push_str("    ");
                s.push_str(&r.to_string());
                s.push_str(",\n");
            }
            s.push(']');
            s
        }
        other => other.to_string(),
    }
}

/// Writes the keys of `t` (at `path`), then its sub-tables and arrays of tables.
fn emit_table(out: &mut String, path: &str, t: &toml::Table) {
    let key = |k: &str| {
        if path.is_empty() {
            k.to_string()
        } else {
            format!("{path}.{k}")
        }
    };
    for (k, v) in t {
        if v.is_table() || is_table_array(v) {
            continue;
        }
        comment(out, &key(k));
        out.push_str(&format!("{k} = {}\n", value_text(v)));
    }
    for (k, v) in t {
        let p = key(k);
        match v {
            toml::Value::Table(sub) => {
                out.push('\n');
                comment(out, &p);
                out.push_str(&format!("[{p}]\n"));
                emit_table(out, &p, sub);
            }
            toml::Value::Array(items) if is_table_array(v) => {
                if !path.is_empty() {
                    comment(out, &p);
                }
                for item in items {
                    if let toml::Value::Table(sub) = item {
                        out.push_str(&format!("\n[[{p}]]\n"));
                        emit_table(out, &p, sub);
                    }
                }
            }
            _ => {}
        }
    }
}

/// The documented default configuration (what `ctbot config` prints): every value from
/// [`Config::default`], commented from one table of key paths. Parsing it gives
/// [`Config::default`].
pub fn default_toml() -> String {
    let table = toml::Table::try_from(Config::default()).unwrap_or_default();
    let mut out = String::new();
    comment(&mut out, "");
    emit_table(&mut out, "", &table);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_toml_parses_to_default() {
        let text = default_toml();
        let cfg = parse_config(&text, &[], "default: ").expect("default TOML parses");
        assert_eq!(cfg, Config::default());
        assert!(text.contains("# ctbot host configuration"));
    }

    fn key_paths(prefix: &str, t: &toml::Table, out: &mut Vec<String>) {
        for (k, v) in t {
            let p = format!("{prefix}{k}");
            if let toml::Value::Table(sub) = v {
                key_paths(&format!("{p}."), sub, out);
            }
            out.push(p);
        }
    }

    #[test]
    fn every_host_key_is_documented_and_every_comment_has_its_key() {
        let table = toml::Table::try_from(Config::default()).expect("table");
        let mut paths = Vec::new();
        key_paths("", &table, &mut paths);
        for p in &paths {
            let host = ["limits", "devices", "link", "recording"]
                .iter()
                .any(|s| p == s || p.starts_with(&format!("{s}.")));
            if host && !p.starts_with("devices.keyboard.map.") {
                assert!(
                    COMMENTS.iter().any(|(c, _)| c == p),
                    "{p} has no comment in COMMENTS"
                );
            }
        }
        for (c, _) in COMMENTS {
            assert!(
                c.is_empty() || paths.contains(&c.to_string()),
                "stale comment {c}"
            );
        }
    }

    #[test]
    fn printed_matrices_have_a_row_per_line() {
        let text = default_toml();
        let start = text.find("mixing = [\n").expect("mixing is multi-line");
        let rows: Vec<&str> = text[start..].lines().skip(1).take(7).collect();
        for (i, r) in rows.iter().enumerate() {
            let r = r.trim().trim_end_matches(',');
            let v: Vec<f64> = r
                .trim_matches(|c| c == '[' || c == ']')
                .split(',')
                .map(|x| x.trim().parse().expect("number"))
                .collect();
            assert_eq!(v.len(), 7, "row {i}: {r}");
            assert_eq!(v[i], Config::default().robot.mixing[i][i]);
        }
    }

    #[test]
    fn round_trip_through_to_toml() {
        let mut cfg = Config::default();
        cfg.devices.spacenav.deadzone = 0.12;
        cfg.link.port = 9000;
        cfg.robot.joints[6].upper = 0.08;
        let back = parse_config(&cfg.to_toml(), &[], "").expect("round trip");
        assert_eq!(back, cfg);
    }

    #[test]
    fn empty_file_is_default() {
        assert_eq!(parse_config("", &[], "").expect("empty"), Config::default());
    }

    #[test]
    fn overrides_apply_and_parse_values() {
        let cfg = parse_config(
            "",
            &[
                "devices.spacenav.deadzone=0.2".into(),
                "devices.spacenav.socket=/tmp/x.sock".into(),
                "devices.spacenav.sign=[1, -1, -1, 1, 1, 1]".into(),
                "recording.enabled=false".into(),
                "devices.deadman.source=none".into(),
            ],
            "",
        )
        .expect("overrides");
        assert_eq!(cfg.devices.spacenav.deadzone, 0.2);
        assert_eq!(cfg.devices.spacenav.socket, PathBuf::from("/tmp/x.sock"));
        assert_eq!(cfg.devices.spacenav.sign[1], -1.0);
        assert!(!cfg.recording.enabled);
        assert_eq!(cfg.devices.deadman.source, DeadmanKind::None);
        let e = parse_config("", &["nokey".into()], "").expect_err("malformed");
        assert!(matches!(e, ConfigError::Override { .. }));
        let e = parse_config("", &["limits.gamma_min.x=1".into()], "").expect_err("not a table");
        assert!(
            e.to_string().contains("limits.gamma_min is not a table"),
            "{e}"
        );
        let e = parse_config("", &["=1".into()], "").expect_err("empty key");
        assert!(matches!(e, ConfigError::Override { .. }));
    }

    #[test]
    fn unknown_keys_are_errors() {
        let e = parse_config("[limits]\nspeed = 1\n", &[], "f.toml: ").expect_err("unknown");
        let s = e.to_string();
        assert!(s.starts_with("f.toml: "), "{s}");
        assert!(s.contains("unknown field `speed`"), "{s}");
        let e = parse_config("[bogus]\n", &[], "").expect_err("unknown section");
        assert!(e.to_string().contains("bogus"));
        let mut t: toml::Table = default_toml().parse().expect("toml");
        t["robot"]["joints"][0]["dh"]
            .as_table_mut()
            .expect("dh")
            .insert("offset".into(), toml::Value::Float(1.0));
        let e = parse_config(&toml::to_string(&t).expect("ser"), &[], "").expect_err("robot key");
        assert_eq!(
            e,
            ConfigError::Invalid {
                key: "robot.joints[0].dh.offset".into(),
                message: "unknown key (expected one of a, alpha, d, theta)".into()
            }
        );
        let e = parse_config("[robot]\ncolour = 1\n", &[], "").expect_err("robot key");
        assert!(
            e.to_string().starts_with("robot.colour: unknown key"),
            "{e}"
        );
        let e = parse_config("[devices]\ninput = \"mouse\"\n", &[], "").expect_err("enum");
        assert!(e.to_string().contains("mouse"), "{e}");
    }

    fn invalid_key(overrides: &[&str]) -> (String, String) {
        let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        match parse_config("", &o, "") {
            Err(ConfigError::Invalid { key, message }) => (key, message),
            other => panic!("{overrides:?}: expected an Invalid error, got {other:?}"),
        }
    }

    #[test]
    fn every_validation_error_names_its_key() {
        let cases: &[(&[&str], &str, &str)] = &[
            (
                &["limits.cartesian_speed_max_m_s=0"],
                "limits.cartesian_speed_max_m_s",
                "must be > 0, got 0",
            ),
            (
                &["limits.angular_speed_max_rad_s=-1"],
                "limits.angular_speed_max_rad_s",
                "must be > 0",
            ),
            (
                &["limits.collision.margin_m=-0.001"],
                "limits.collision.margin_m",
                "must be >= 0, got -0.001",
            ),
            (
                &["limits.collision.slow_distance_m=0.001"],
                "limits.collision.slow_distance_m",
                "must be > limits.collision.stop_distance_m (0.002), got 0.001",
            ),
            (
                &["limits.joint_move_speed=[0.01, 0.01, 0.1, 0, 0.1, 0.1, 0.01]"],
                "limits.joint_move_speed[3]",
                "must be > 0, got 0",
            ),
            (
                &["limits.mirror_divergence_m=0"],
                "limits.mirror_divergence_m",
                "must be > 0, got 0",
            ),
            (
                &["limits.gamma_min=0"],
                "limits.gamma_min",
                "must be in (0, 1], got 0",
            ),
            (
                &["limits.gamma_step=2"],
                "limits.gamma_step",
                "must be in (0, 1]",
            ),
            (
                &["limits.gamma_default=1.5"],
                "limits.gamma_default",
                "must be in (0, 1]",
            ),
            (
                &["limits.gamma_default=0.05"],
                "limits.gamma_default",
                "must be >= limits.gamma_min",
            ),
            (
                &["limits.insertion_step_m=0"],
                "limits.insertion_step_m",
                "must be > 0",
            ),
            (
                &["limits.insertion_step_m=0.01"],
                "limits.insertion_step_m",
                "at most 0.005",
            ),
            (
                &["limits.cartesian_speed_max_m_s=nan"],
                "limits.cartesian_speed_max_m_s",
                "finite",
            ),
            (
                &["limits.singularity.decelerate_condition=1"],
                "limits.singularity.decelerate_condition",
                "must be > 1",
            ),
            (
                &["limits.singularity.halt_condition=10"],
                "limits.singularity.halt_condition",
                "must be > limits.singularity.decelerate_condition (17)",
            ),
            (
                &["devices.spacenav.socket=\"\""],
                "devices.spacenav.socket",
                "must not be empty",
            ),
            (
                &["devices.spacenav.timeout_ms=0"],
                "devices.spacenav.timeout_ms",
                "must be > 0",
            ),
            (
                &["devices.spacenav.full_scale=0"],
                "devices.spacenav.full_scale",
                "must be > 0",
            ),
            (
                &["devices.spacenav.deadzone=1.5"],
                "devices.spacenav.deadzone",
                "must be in [0, 1), got 1.5",
            ),
            (
                &["devices.spacenav.deadzone=-0.1"],
                "devices.spacenav.deadzone",
                "must be in [0, 1)",
            ),
            (
                &["devices.spacenav.scale=[1, 1, 1, 1, -2, 1]"],
                "devices.spacenav.scale[4]",
                "must be >= 0, got -2",
            ),
            (
                &["devices.spacenav.sign=[1, 1, 0.5, 1, 1, 1]"],
                "devices.spacenav.sign[2]",
                "must be 1 or -1, got 0.5",
            ),
            (
                &["devices.spacenav.stuck_timeout_s=0"],
                "devices.spacenav.stuck_timeout_s",
                "must be > 0",
            ),
            (
                &["devices.spacenav.gamma_down_button=40"],
                "devices.spacenav.gamma_down_button",
                "0..31",
            ),
            (
                &["devices.spacenav.gamma_up_button=32"],
                "devices.spacenav.gamma_up_button",
                "0..31",
            ),
            (
                &["devices.deadman.button=99"],
                "devices.deadman.button",
                "0..31",
            ),
            (
                &["devices.spacenav.gamma_up_button=0"],
                "devices.spacenav.gamma_up_button",
                "must differ",
            ),
            (
                &["devices.deadman.source=button", "devices.deadman.button=1"],
                "devices.deadman.button",
                "already a gamma button",
            ),
            (
                &["devices.hid.vendor_id=1133"],
                "devices.hid.product_id",
                "set both",
            ),
            (
                &["devices.keyboard.map.arm=[\"space\"]"],
                "devices.keyboard.map",
                "reserved for stop",
            ),
            (
                &["devices.keyboard.map.jump=[\"j\"]"],
                "devices.keyboard.map",
                "unknown action",
            ),
            (
                &["devices.keyboard.map.arm=[\"i\"]"],
                "devices.keyboard.map",
                "bound to both",
            ),
            (
                &["devices.keyboard.hold_s=0"],
                "devices.keyboard.hold_s",
                "must be > 0",
            ),
            (&["link.address=\" \""], "link.address", "must not be empty"),
            (&["link.port=0"], "link.port", "1..65535"),
            (
                &[
                    "link.key=00112233445566778899aabbccddeeff",
                    "link.key_file=k.hex",
                ],
                "link.key",
                "not both",
            ),
            (&["link.key=abc"], "link.key", "hex digits"),
            (
                &["link.key=zz112233445566778899aabbccddeeff"],
                "link.key",
                "hex digits",
            ),
            (&["link.heartbeat_ms=0"], "link.heartbeat_ms", "must be > 0"),
            (
                &["link.timeout_ms=50"],
                "link.timeout_ms",
                "must be > link.heartbeat_ms (50)",
            ),
            (
                &["link.reconnect_initial_ms=0"],
                "link.reconnect_initial_ms",
                "must be > 0",
            ),
            (
                &["link.reconnect_max_ms=10"],
                "link.reconnect_max_ms",
                "must be >= link.reconnect_initial_ms",
            ),
            (
                &["recording.directory=\"\""],
                "recording.directory",
                "must not be empty",
            ),
            (
                &["recording.flush_period_s=2"],
                "recording.flush_period_s",
                "must be in (0, 1], got 2",
            ),
            (
                &["recording.flush_period_s=0"],
                "recording.flush_period_s",
                "must be in (0, 1]",
            ),
        ];
        for (ov, key, msg) in cases {
            let (k, m) = invalid_key(ov);
            assert_eq!(&k, key, "{ov:?}");
            assert!(m.contains(msg), "{ov:?}: {m:?} should contain {msg:?}");
        }
        // A valid key passes.
        parse_config(
            "",
            &["link.key=00112233445566778899aabbccddeeff".into()],
            "",
        )
        .expect("valid key");
    }

    #[test]
    fn robot_model_errors_are_reported_under_robot() {
        let mut cfg = Config::default();
        cfg.robot.joints[2].lower = 4.0;
        let e = parse_config(&cfg.to_toml(), &[], "").expect_err("reversed limits");
        match e {
            ConfigError::Invalid { key, message } => {
                assert_eq!(key, "robot");
                assert!(message.contains("q3"), "{message}");
            }
            other => panic!("{other:?}"),
        }
        let mut cfg = Config::default();
        cfg.robot.mixing[0][3] = 1.0;
        assert!(parse_config(&cfg.to_toml(), &[], "").is_err());
    }

    #[test]
    fn load_config_reports_missing_file() {
        let e = load_config(Some(Path::new("/nonexistent/ctbot.toml")), &[]).expect_err("missing");
        assert!(
            e.to_string()
                .starts_with("/nonexistent/ctbot.toml: cannot read"),
            "{e}"
        );
        assert_eq!(load_config(None, &[]).expect("defaults"), Config::default());
    }
}
