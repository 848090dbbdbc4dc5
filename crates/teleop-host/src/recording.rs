//! Session recording to MCAP, and reading recordings back.
//!
//! Every message is JSON (`message_encoding = "json"`) with a JSON Schema
//! (`schema_encoding = "jsonschema"`). Where a Foxglove well-known schema fits, the schema
//! is named after it (`foxglove.FrameTransform`, `foxglove.PoseInFrame`,
//! `foxglove.SceneUpdate`, `foxglove.Log`) and the JSON has its field names, so the file
//! opens meaningfully in Foxglove; the host's own channels use `ctbot.*` schemas. See
//! [`CHANNELS`] for the list.
//!
//! Crash safety: the writer buffers each chunk in memory and writes it whole (the mcap
//! writer's non-seeking mode), and the recorder finishes the current chunk and flushes the
//! file at least every `flush_period_s` of log time (and on [`Recorder::flush`]). A process
//! that is killed therefore leaves a file of complete chunks without a summary, which
//! [`read_recording_bytes`] (a linear scan) reads up to the last flushed chunk: at most
//! the last flush period is lost.
//!
//! Timestamps: `log_time_ns` is chosen by the caller (the loop uses nanoseconds since the
//! UNIX epoch so that Foxglove shows wall time); Foxglove `timestamp` fields are derived
//! from it.

use crate::config::Compression;
use crate::input::{InputEvent, InputReading};
use kinematics::{CountVector, JointVector, Pose};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Errors of the recorder and the reader.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// File could not be created, written or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// OS error.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP library refused.
    #[error("{path}: MCAP error: {source}")]
    Mcap {
        /// The file.
        path: String,
        /// MCAP error.
        #[source]
        source: mcap::McapError,
    },
    /// A topic that the recorder does not have.
    #[error("unknown topic {0:?}")]
    UnknownTopic(String),
    /// A message that does not serialise to JSON.
    #[error("cannot encode message for {topic}: {message}")]
    Encode {
        /// Topic.
        topic: String,
        /// serde_json error.
        message: String,
    },
    /// A file that is not MCAP at all.
    #[error("{path}: not a readable MCAP file: {message}")]
    NotMcap {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
}

/// One channel of a session recording.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChannelSpec {
    /// Topic name.
    pub topic: &'static str,
    /// Schema name (`foxglove.*` well-known or `ctbot.*`).
    pub schema_name: &'static str,
    /// What it carries.
    pub description: &'static str,
}

/// Topic names.
pub mod topic {
    /// Device readings.
    pub const INPUT_READING: &str = "/input/reading";
    /// Device and key events.
    pub const INPUT_EVENT: &str = "/input/event";
    /// Target pose of frame 6.
    pub const TARGET_POSE: &str = "/teleop/target_pose";
    /// Needle tip pose.
    pub const TIP_POSE: &str = "/robot/tip_pose";
    /// Transforms (base -> frame6 target, base -> needle tip...).
    pub const TF: &str = "/tf";
    /// Commanded joint positions.
    pub const JOINTS_COMMANDED: &str = "/joints/commanded";
    /// Measured joint positions.
    pub const JOINTS_MEASURED: &str = "/joints/measured";
    /// Commanded motor counts.
    pub const MOTORS_COMMANDED: &str = "/motors/commanded";
    /// Measured motor counts.
    pub const MOTORS_MEASURED: &str = "/motors/measured";
    /// Collision distances.
    pub const COLLISION: &str = "/collision/distances";
    /// Faults.
    pub const FAULTS: &str = "/faults";
    /// Board status.
    pub const BOARD_STATUS: &str = "/board/status";
    /// Loop timing.
    pub const LOOP_TIMING: &str = "/loop/timing";
    /// Scene geometry.
    pub const SCENE: &str = "/scene";
    /// Log lines.
    pub const LOG: &str = "/log";
    /// The teleoperation loop's per-cycle input and outcome (what `replay` feeds back).
    pub const TELEOP_CYCLE: &str = "/teleop/cycle";
    /// Session metadata: mode, start configuration, scene.
    pub const SESSION: &str = "/session/info";
}

/// The channels every session recording has, in registration order.
pub const CHANNELS: &[ChannelSpec] = &[
    ChannelSpec {
        topic: topic::INPUT_READING,
        schema_name: "ctbot.InputReading",
        description: "device state: axes [x y z rx ry rz] normalised, buttons bitmask, t, connected",
    },
    ChannelSpec {
        topic: topic::INPUT_EVENT,
        schema_name: "ctbot.InputEvent",
        description: "device and key events (motion, press, release, key_down, key_up, disconnected)",
    },
    ChannelSpec {
        topic: topic::TARGET_POSE,
        schema_name: "foxglove.PoseInFrame",
        description: "target pose of frame 6 in the robot base frame",
    },
    ChannelSpec {
        topic: topic::TIP_POSE,
        schema_name: "foxglove.PoseInFrame",
        description: "needle tip pose (frame 8) in the robot base frame",
    },
    ChannelSpec {
        topic: topic::TF,
        schema_name: "foxglove.FrameTransform",
        description: "transforms base -> frame6_target, base -> needle_tip, ...",
    },
    ChannelSpec {
        topic: topic::JOINTS_COMMANDED,
        schema_name: "ctbot.JointState",
        description: "commanded joint positions q1..q7 (m, rad)",
    },
    ChannelSpec {
        topic: topic::JOINTS_MEASURED,
        schema_name: "ctbot.JointState",
        description: "measured joint positions q1..q7 (m, rad)",
    },
    ChannelSpec {
        topic: topic::MOTORS_COMMANDED,
        schema_name: "ctbot.MotorCounts",
        description: "commanded encoder counts m1..m7",
    },
    ChannelSpec {
        topic: topic::MOTORS_MEASURED,
        schema_name: "ctbot.MotorCounts",
        description: "measured encoder counts m1..m7",
    },
    ChannelSpec {
        topic: topic::COLLISION,
        schema_name: "ctbot.CollisionDistances",
        description: "closest distances per pair, the minimum and the speed scale applied",
    },
    ChannelSpec {
        topic: topic::FAULTS,
        schema_name: "ctbot.Fault",
        description: "faults with their source, code and reason",
    },
    ChannelSpec {
        topic: topic::BOARD_STATUS,
        schema_name: "ctbot.BoardStatus",
        description: "the board's status messages as JSON objects",
    },
    ChannelSpec {
        topic: topic::LOOP_TIMING,
        schema_name: "ctbot.LoopTiming",
        description: "loop period, compute time, overruns",
    },
    ChannelSpec {
        topic: topic::SCENE,
        schema_name: "foxglove.SceneUpdate",
        description: "bore, table, patient and robot geometry (cubes, cylinders, triangle lists)",
    },
    ChannelSpec {
        topic: topic::LOG,
        schema_name: "foxglove.Log",
        description: "operator messages and host log lines",
    },
    ChannelSpec {
        topic: topic::TELEOP_CYCLE,
        schema_name: "ctbot.TeleopCycle",
        description: "per loop cycle: the guarded input (twist, gamma, insertion steps, enabled) and the motion status",
    },
    ChannelSpec {
        topic: topic::SESSION,
        schema_name: "ctbot.SessionInfo",
        description: "session metadata: mode, start configuration, loop rate",
    },
];

/// Foxglove `time`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct Time {
    /// Seconds.
    pub sec: u32,
    /// Nanoseconds, < 1e9.
    pub nsec: u32,
}

impl Time {
    /// From nanoseconds.
    pub fn from_ns(ns: u64) -> Self {
        Self {
            sec: (ns / 1_000_000_000) as u32,
            nsec: (ns % 1_000_000_000) as u32,
        }
    }
}

/// Foxglove `duration`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct FoxDuration {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds.
    pub nsec: u32,
}

/// Foxglove `Vector3`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// Foxglove `Quaternion`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// Foxglove `Pose`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct FoxPose {
    /// Position (m).
    pub position: Vector3,
    /// Orientation.
    pub orientation: Quaternion,
}

impl FoxPose {
    /// From a kinematics pose (rotation matrix + translation).
    pub fn from_pose(p: &Pose) -> Self {
        let q = nalgebra::UnitQuaternion::from_rotation_matrix(&p.rotation);
        let t = p.translation.vector;
        Self {
            position: Vector3 {
                x: t.x,
                y: t.y,
                z: t.z,
            },
            orientation: Quaternion {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            },
        }
    }
}

/// `foxglove.FrameTransform`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameTransform {
    /// Time.
    pub timestamp: Time,
    /// Parent frame.
    pub parent_frame_id: String,
    /// Child frame.
    pub child_frame_id: String,
    /// Translation of the child in the parent (m).
    pub translation: Vector3,
    /// Rotation of the child in the parent.
    pub rotation: Quaternion,
}

/// `foxglove.PoseInFrame`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseInFrame {
    /// Time.
    pub timestamp: Time,
    /// Frame of the pose.
    pub frame_id: String,
    /// The pose.
    pub pose: FoxPose,
}

/// Foxglove `Color` (0..1).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Color {
    /// Red.
    pub r: f64,
    /// Green.
    pub g: f64,
    /// Blue.
    pub b: f64,
    /// Alpha.
    pub a: f64,
}

/// Foxglove `CubePrimitive`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CubePrimitive {
    /// Centre and orientation.
    pub pose: FoxPose,
    /// Size along each axis (m).
    pub size: Vector3,
    /// Colour.
    pub color: Color,
}

/// Foxglove `CylinderPrimitive` (axis along z).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CylinderPrimitive {
    /// Centre and orientation.
    pub pose: FoxPose,
    /// Bounding box size (m).
    pub size: Vector3,
    /// Bottom face diameter ratio (0..1).
    pub bottom_scale: f64,
    /// Top face diameter ratio (0..1).
    pub top_scale: f64,
    /// Colour.
    pub color: Color,
}

/// Foxglove `TriangleListPrimitive`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TriangleListPrimitive {
    /// Origin of the points.
    pub pose: FoxPose,
    /// Vertices; every three form a triangle (or see `indices`).
    pub points: Vec<Vector3>,
    /// Colour of all triangles.
    pub color: Color,
    /// Per-vertex colours (empty = use `color`).
    pub colors: Vec<Color>,
    /// Indices into `points` (empty = consecutive).
    pub indices: Vec<u32>,
}

/// Foxglove `KeyValuePair`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyValuePair {
    /// Key.
    pub key: String,
    /// Value.
    pub value: String,
}

/// Foxglove `SceneEntity` (the primitive kinds this host uses; the others are empty).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneEntity {
    /// Time.
    pub timestamp: Time,
    /// Frame of reference.
    pub frame_id: String,
    /// Entity id (replaces earlier entities with the same id).
    pub id: String,
    /// Lifetime (zero = until replaced).
    pub lifetime: FoxDuration,
    /// Follow `frame_id` as it moves.
    pub frame_locked: bool,
    /// Metadata.
    pub metadata: Vec<KeyValuePair>,
    /// Arrows (unused, empty).
    pub arrows: Vec<Value>,
    /// Cubes.
    pub cubes: Vec<CubePrimitive>,
    /// Spheres (unused, empty).
    pub spheres: Vec<Value>,
    /// Cylinders.
    pub cylinders: Vec<CylinderPrimitive>,
    /// Lines (unused, empty).
    pub lines: Vec<Value>,
    /// Triangle lists.
    pub triangles: Vec<TriangleListPrimitive>,
    /// Texts (unused, empty).
    pub texts: Vec<Value>,
    /// Models (unused, empty).
    pub models: Vec<Value>,
}

impl SceneEntity {
    /// An empty entity.
    pub fn new(timestamp: Time, frame_id: &str, id: &str) -> Self {
        Self {
            timestamp,
            frame_id: frame_id.into(),
            id: id.into(),
            lifetime: FoxDuration::default(),
            frame_locked: false,
            metadata: Vec::new(),
            arrows: Vec::new(),
            cubes: Vec::new(),
            spheres: Vec::new(),
            cylinders: Vec::new(),
            lines: Vec::new(),
            triangles: Vec::new(),
            texts: Vec::new(),
            models: Vec::new(),
        }
    }
}

/// Foxglove `SceneEntityDeletion`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneEntityDeletion {
    /// Time.
    pub timestamp: Time,
    /// 0 = matching id, 1 = all.
    #[serde(rename = "type")]
    pub kind: u8,
    /// Id (for kind 0).
    pub id: String,
}

/// `foxglove.SceneUpdate`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct SceneUpdate {
    /// Deletions.
    pub deletions: Vec<SceneEntityDeletion>,
    /// Entities to add or replace.
    pub entities: Vec<SceneEntity>,
}

/// Foxglove log levels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogLevel {
    /// 1.
    Debug = 1,
    /// 2.
    Info = 2,
    /// 3.
    Warning = 3,
    /// 4.
    Error = 4,
    /// 5.
    Fatal = 5,
}

/// `foxglove.Log`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Log {
    /// Time.
    pub timestamp: Time,
    /// 1 debug, 2 info, 3 warning, 4 error, 5 fatal.
    pub level: u8,
    /// The message.
    pub message: String,
    /// Source name.
    pub name: String,
    /// Source file.
    pub file: String,
    /// Source line.
    pub line: u32,
}

/// `ctbot.JointState`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    /// Time.
    pub timestamp: Time,
    /// q1..q7 (m for prismatic, rad for revolute).
    pub q: Vec<f64>,
}

/// `ctbot.MotorCounts`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotorCounts {
    /// Time.
    pub timestamp: Time,
    /// Encoder counts m1..m7.
    pub counts: Vec<i64>,
}

/// One closest-distance pair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DistancePair {
    /// First body (e.g. "arm_tube").
    pub a: String,
    /// Second body (e.g. "bore").
    pub b: String,
    /// Distance (m), negative = penetration.
    pub distance_m: f64,
}

/// `ctbot.CollisionDistances`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CollisionDistances {
    /// Time.
    pub timestamp: Time,
    /// Per pair.
    pub pairs: Vec<DistancePair>,
    /// Smallest distance (m).
    pub min_distance_m: f64,
    /// Speed scale applied by the collision gate (0..1).
    pub scale: f64,
}

/// `ctbot.Fault`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Fault {
    /// Time.
    pub timestamp: Time,
    /// Who raised it: "board", "link", "input", "teleop", "collision".
    pub source: String,
    /// Machine-readable code.
    pub code: String,
    /// Why, for a person.
    pub reason: String,
    /// Whether it is latched.
    pub latched: bool,
}

/// `ctbot.TeleopCycle`: the loop's guarded input and outcome of one cycle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TeleopCycle {
    /// Time.
    pub timestamp: Time,
    /// Cycle index since the session start.
    pub cycle: u64,
    /// `[vx vy vz wx wy wz]` (m/s, rad/s) before gamma.
    pub twist: [f64; 6],
    /// Gamma.
    pub gamma: f64,
    /// Net insertion steps (+ insert, - retract).
    pub insert_steps: i32,
    /// Whether motion was enabled (armed, deadman held, no inhibit).
    pub enabled: bool,
    /// Which branch produced the command: `follow` (not armed), `teleop` (the law) or
    /// `joint_move` (a joint-space move).
    pub branch: String,
    /// Motion status label (e.g. `FOLLOWING`).
    pub status: String,
    /// Speed scale applied (0..1).
    pub scale: f64,
}

/// `ctbot.SessionInfo`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionInfo {
    /// Time.
    pub timestamp: Time,
    /// `sim`, `robot`, `mirror` or `replay`.
    pub mode: String,
    /// Commanded configuration at the start of teleoperation.
    pub start_q: [f64; 7],
    /// Loop rate (Hz).
    pub rate_hz: f64,
    /// Collision margin (m).
    pub margin_m: f64,
    /// Robot base pose in the scene (bore/patient) frame.
    pub base_pose: FoxPose,
}

/// `ctbot.LoopTiming`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopTiming {
    /// Time.
    pub timestamp: Time,
    /// Iteration index.
    pub iteration: u64,
    /// Measured period since the previous iteration (us).
    pub period_us: f64,
    /// Compute time of this iteration (us).
    pub compute_us: f64,
    /// Overruns so far.
    pub overruns: u64,
    /// Loop records the recorder thread did not get so far (its queue was full).
    #[serde(default)]
    pub dropped_records: u64,
}

/// Which joint/motor stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    /// What the host commands.
    Commanded,
    /// What the board measures.
    Measured,
}

fn s_time() -> Value {
    json!({"type": "object", "title": "time", "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}})
}

fn s_vec3() -> Value {
    json!({"type": "object", "properties": {
        "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}})
}

fn s_quat() -> Value {
    json!({"type": "object", "properties": {
        "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}})
}

fn s_pose() -> Value {
    json!({"type": "object", "properties": {"position": s_vec3(), "orientation": s_quat()}})
}

fn s_color() -> Value {
    json!({"type": "object", "properties": {
        "r": {"type": "number"}, "g": {"type": "number"}, "b": {"type": "number"}, "a": {"type": "number"}}})
}

fn s_object(title: &str, description: &str, props: Value) -> Value {
    json!({"title": title, "description": description, "$comment": "Generated by ctbot",
        "type": "object", "properties": props})
}

fn number_array() -> Value {
    json!({"type": "array", "items": {"type": "number"}})
}

/// The JSON Schema text of a schema name in [`CHANNELS`].
pub fn schema_json(name: &str) -> Option<Value> {
    let any_array = json!({"type": "array", "items": {"type": "object"}});
    Some(match name {
        "foxglove.FrameTransform" => s_object(
            "foxglove.FrameTransform",
            "A transform between two reference frames in 3D space",
            json!({"timestamp": s_time(), "parent_frame_id": {"type": "string"},
                "child_frame_id": {"type": "string"}, "translation": s_vec3(), "rotation": s_quat()}),
        ),
        "foxglove.PoseInFrame" => s_object(
            "foxglove.PoseInFrame",
            "A timestamped pose for an object or reference frame in 3D space",
            json!({"timestamp": s_time(), "frame_id": {"type": "string"}, "pose": s_pose()}),
        ),
        "foxglove.Log" => s_object(
            "foxglove.Log",
            "A log message",
            json!({"timestamp": s_time(),
                "level": {"type": "integer", "oneOf": [
                    {"title": "UNKNOWN", "const": 0}, {"title": "DEBUG", "const": 1},
                    {"title": "INFO", "const": 2}, {"title": "WARNING", "const": 3},
                    {"title": "ERROR", "const": 4}, {"title": "FATAL", "const": 5}]},
                "message": {"type": "string"}, "name": {"type": "string"},
                "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}),
        ),
        "foxglove.SceneUpdate" => {
            let cube = json!({"type": "object", "properties": {"pose": s_pose(), "size": s_vec3(), "color": s_color()}});
            let cylinder = json!({"type": "object", "properties": {"pose": s_pose(), "size": s_vec3(),
                "bottom_scale": {"type": "number"}, "top_scale": {"type": "number"}, "color": s_color()}});
            let triangles = json!({"type": "object", "properties": {"pose": s_pose(),
                "points": {"type": "array", "items": s_vec3()}, "color": s_color(),
                "colors": {"type": "array", "items": s_color()},
                "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}}});
            let entity = json!({"type": "object", "properties": {
                "timestamp": s_time(), "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0}}},
                "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object", "properties": {
                    "key": {"type": "string"}, "value": {"type": "string"}}}},
                "arrows": any_array, "cubes": {"type": "array", "items": cube},
                "spheres": any_array, "cylinders": {"type": "array", "items": cylinder},
                "lines": any_array, "triangles": {"type": "array", "items": triangles},
                "texts": any_array, "models": any_array}});
            let deletion = json!({"type": "object", "properties": {"timestamp": s_time(),
                "type": {"type": "integer", "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]},
                "id": {"type": "string"}}});
            s_object(
                "foxglove.SceneUpdate",
                "An update to the entities displayed in a 3D scene",
                json!({"deletions": {"type": "array", "items": deletion},
                    "entities": {"type": "array", "items": entity}}),
            )
        }
        "ctbot.InputReading" => s_object(
            "ctbot.InputReading",
            "Input device state: axes [x, y, z, rx, ry, rz] normalised to about [-1, 1]",
            json!({"axes": number_array(), "buttons": {"type": "integer", "minimum": 0},
                "t": {"type": "number"}, "connected": {"type": "boolean"}}),
        ),
        "ctbot.InputEvent" => s_object(
            "ctbot.InputEvent",
            "Input event; kind is motion, button_press, button_release, key_down, key_up or disconnected",
            json!({"kind": {"type": "string"}, "axes": number_array(),
                "period_ms": {"type": ["integer", "null"]}, "button": {"type": "integer"},
                "action": {"type": "string"}, "reason": {"type": "string"}}),
        ),
        "ctbot.JointState" => s_object(
            "ctbot.JointState",
            "Joint positions q1..q7 (m for prismatic, rad for revolute joints)",
            json!({"timestamp": s_time(), "q": number_array()}),
        ),
        "ctbot.MotorCounts" => s_object(
            "ctbot.MotorCounts",
            "Encoder counts of actuators m1..m7",
            json!({"timestamp": s_time(), "counts": {"type": "array", "items": {"type": "integer"}}}),
        ),
        "ctbot.CollisionDistances" => s_object(
            "ctbot.CollisionDistances",
            "Closest distances between robot bodies and the scene",
            json!({"timestamp": s_time(), "pairs": {"type": "array", "items": {"type": "object", "properties": {
                    "a": {"type": "string"}, "b": {"type": "string"}, "distance_m": {"type": "number"}}}},
                "min_distance_m": {"type": "number"}, "scale": {"type": "number"}}),
        ),
        "ctbot.Fault" => s_object(
            "ctbot.Fault",
            "A fault with its source and reason",
            json!({"timestamp": s_time(), "source": {"type": "string"}, "code": {"type": "string"},
                "reason": {"type": "string"}, "latched": {"type": "boolean"}}),
        ),
        "ctbot.BoardStatus" => json!({"title": "ctbot.BoardStatus",
            "description": "Status message of the board daemon", "type": "object"}),
        "ctbot.LoopTiming" => s_object(
            "ctbot.LoopTiming",
            "Timing of the teleoperation loop",
            json!({"timestamp": s_time(), "iteration": {"type": "integer", "minimum": 0},
                "period_us": {"type": "number"}, "compute_us": {"type": "number"},
                "overruns": {"type": "integer", "minimum": 0},
                "dropped_records": {"type": "integer", "minimum": 0}}),
        ),
        "ctbot.TeleopCycle" => s_object(
            "ctbot.TeleopCycle",
            "Input and outcome of one teleoperation cycle",
            json!({"timestamp": s_time(), "cycle": {"type": "integer", "minimum": 0},
                "twist": number_array(), "gamma": {"type": "number"},
                "insert_steps": {"type": "integer"}, "enabled": {"type": "boolean"},
                "branch": {"type": "string", "enum": ["follow", "teleop", "joint_move"]},
                "status": {"type": "string"}, "scale": {"type": "number"}}),
        ),
        "ctbot.SessionInfo" => s_object(
            "ctbot.SessionInfo",
            "Session metadata",
            json!({"timestamp": s_time(), "mode": {"type": "string"}, "start_q": number_array(),
                "rate_hz": {"type": "number"}, "margin_m": {"type": "number"},
                "base_pose": {"type": "object"}}),
        ),
        _ => return None,
    })
}

/// The JSON form of an input event on `/input/event` (flat, with a `kind` tag).
pub fn input_event_json(ev: &InputEvent) -> Value {
    match ev {
        InputEvent::Motion { axes, period_ms } => {
            json!({"kind": "motion", "axes": axes, "period_ms": period_ms})
        }
        InputEvent::ButtonPress(n) => json!({"kind": "button_press", "button": n}),
        InputEvent::ButtonRelease(n) => json!({"kind": "button_release", "button": n}),
        InputEvent::KeyDown(a) => json!({"kind": "key_down", "action": a.name()}),
        InputEvent::KeyUp(a) => json!({"kind": "key_up", "action": a.name()}),
        InputEvent::Disconnected { reason } => json!({"kind": "disconnected", "reason": reason}),
    }
}

/// Recorder options.
#[derive(Clone, Debug, PartialEq)]
pub struct RecorderOptions {
    /// Flush at least this often in log time (s).
    pub flush_period_s: f64,
    /// Chunk compression.
    pub compression: Compression,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            flush_period_s: 0.5,
            compression: Compression::Zstd,
        }
    }
}

/// Writes a session recording. Not for the real-time thread itself: the loop hands
/// snapshots to the thread that owns the recorder.
pub struct Recorder {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    channels: BTreeMap<&'static str, u16>,
    sequence: u32,
    flush_period_ns: u64,
    last_flush_ns: Option<u64>,
    counts: BTreeMap<&'static str, u64>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("path", &self.path)
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

impl Recorder {
    /// Creates `path` and registers every channel of [`CHANNELS`]; the schemas and channels
    /// are flushed to disk at once.
    pub fn create(path: &Path, opts: &RecorderOptions) -> Result<Self, RecordError> {
        let p = path.display().to_string();
        let mcap_err = |source| RecordError::Mcap {
            path: p.clone(),
            source,
        };
        let file = File::create(path).map_err(|source| RecordError::Io {
            path: p.clone(),
            source,
        })?;
        let compression = match opts.compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        };
        let mut writer = mcap::WriteOptions::new()
            .profile("")
            .library("ctbot teleop-host")
            .compression(compression)
            // Buffer each chunk in memory and write it whole: a killed process leaves only
            // complete chunks on disk.
            .disable_seeking(true)
            .chunk_size(Some(1024 * 1024))
            .create(BufWriter::new(file))
            .map_err(mcap_err)?;
        let mut channels = BTreeMap::new();
        for spec in CHANNELS {
            let schema = schema_json(spec.schema_name).unwrap_or_else(|| json!({"type": "object"}));
            let schema_id = writer
                .add_schema(
                    spec.schema_name,
                    "jsonschema",
                    schema.to_string().as_bytes(),
                )
                .map_err(mcap_err)?;
            let mut meta = BTreeMap::new();
            meta.insert("description".to_string(), spec.description.to_string());
            let id = writer
                .add_channel(schema_id, spec.topic, "json", &meta)
                .map_err(mcap_err)?;
            channels.insert(spec.topic, id);
        }
        writer.flush().map_err(mcap_err)?;
        Ok(Self {
            writer,
            path: path.to_path_buf(),
            channels,
            sequence: 0,
            flush_period_ns: (opts.flush_period_s.clamp(1e-3, 1.0) * 1e9) as u64,
            last_flush_ns: None,
            counts: BTreeMap::new(),
        })
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Messages written per topic so far.
    pub fn counts(&self) -> &BTreeMap<&'static str, u64> {
        &self.counts
    }

    fn mcap_err(&self, source: mcap::McapError) -> RecordError {
        RecordError::Mcap {
            path: self.path.display().to_string(),
            source,
        }
    }

    /// Writes one JSON message on `topic`; flushes when the flush period has elapsed.
    pub fn write_json(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        value: &Value,
    ) -> Result<(), RecordError> {
        let (&name, &id) = self
            .channels
            .get_key_value(topic)
            .ok_or_else(|| RecordError::UnknownTopic(topic.to_string()))?;
        let data = serde_json::to_vec(value).map_err(|e| RecordError::Encode {
            topic: topic.into(),
            message: e.to_string(),
        })?;
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.writer
            .write_to_known_channel(&header, &data)
            .map_err(|e| self.mcap_err(e))?;
        *self.counts.entry(name).or_insert(0) += 1;
        self.maybe_flush(log_time_ns)
    }

    /// Serialises `msg` and writes it on `topic`.
    pub fn write<T: Serialize>(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<(), RecordError> {
        let v = serde_json::to_value(msg).map_err(|e| RecordError::Encode {
            topic: topic.into(),
            message: e.to_string(),
        })?;
        self.write_json(topic, log_time_ns, &v)
    }

    /// Flushes if at least the flush period of log time passed since the last flush.
    pub fn maybe_flush(&mut self, now_ns: u64) -> Result<(), RecordError> {
        match self.last_flush_ns {
            None => {
                self.last_flush_ns = Some(now_ns);
                Ok(())
            }
            Some(t) if now_ns.saturating_sub(t) >= self.flush_period_ns => {
                self.last_flush_ns = Some(now_ns);
                self.flush()
            }
            Some(_) => Ok(()),
        }
    }

    /// Finishes the current chunk and flushes it to the file.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush().map_err(|e| self.mcap_err(e))
    }

    /// Records a device reading.
    pub fn record_input(&mut self, log_time_ns: u64, r: &InputReading) -> Result<(), RecordError> {
        self.write(topic::INPUT_READING, log_time_ns, r)
    }

    /// Records an input event.
    pub fn record_input_event(
        &mut self,
        log_time_ns: u64,
        ev: &InputEvent,
    ) -> Result<(), RecordError> {
        self.write_json(topic::INPUT_EVENT, log_time_ns, &input_event_json(ev))
    }

    fn pose_and_tf(
        &mut self,
        topic: &str,
        child: &str,
        log_time_ns: u64,
        pose: &Pose,
    ) -> Result<(), RecordError> {
        let p = FoxPose::from_pose(pose);
        let ts = Time::from_ns(log_time_ns);
        self.write(
            topic,
            log_time_ns,
            &PoseInFrame {
                timestamp: ts,
                frame_id: "base".into(),
                pose: p,
            },
        )?;
        self.write(
            topic::TF,
            log_time_ns,
            &FrameTransform {
                timestamp: ts,
                parent_frame_id: "base".into(),
                child_frame_id: child.into(),
                translation: p.position,
                rotation: p.orientation,
            },
        )
    }

    /// Records the frame-6 target (PoseInFrame and a `base -> frame6_target` transform).
    pub fn record_target_pose(&mut self, log_time_ns: u64, pose: &Pose) -> Result<(), RecordError> {
        self.pose_and_tf(topic::TARGET_POSE, "frame6_target", log_time_ns, pose)
    }

    /// Records the needle tip pose (PoseInFrame and a `base -> needle_tip` transform).
    pub fn record_tip_pose(&mut self, log_time_ns: u64, pose: &Pose) -> Result<(), RecordError> {
        self.pose_and_tf(topic::TIP_POSE, "needle_tip", log_time_ns, pose)
    }

    /// Records joint positions.
    pub fn record_joints(
        &mut self,
        log_time_ns: u64,
        stream: Stream,
        q: &JointVector,
    ) -> Result<(), RecordError> {
        let t = match stream {
            Stream::Commanded => topic::JOINTS_COMMANDED,
            Stream::Measured => topic::JOINTS_MEASURED,
        };
        self.write(
            t,
            log_time_ns,
            &JointState {
                timestamp: Time::from_ns(log_time_ns),
                q: q.iter().copied().collect(),
            },
        )
    }

    /// Records motor counts.
    pub fn record_motor_counts(
        &mut self,
        log_time_ns: u64,
        stream: Stream,
        c: &CountVector,
    ) -> Result<(), RecordError> {
        let t = match stream {
            Stream::Commanded => topic::MOTORS_COMMANDED,
            Stream::Measured => topic::MOTORS_MEASURED,
        };
        self.write(
            t,
            log_time_ns,
            &MotorCounts {
                timestamp: Time::from_ns(log_time_ns),
                counts: c.to_vec(),
            },
        )
    }

    /// Records collision distances.
    pub fn record_collision(
        &mut self,
        log_time_ns: u64,
        d: &CollisionDistances,
    ) -> Result<(), RecordError> {
        self.write(topic::COLLISION, log_time_ns, d)
    }

    /// Records a fault (and the same as an error line on `/log`).
    pub fn record_fault(&mut self, log_time_ns: u64, f: &Fault) -> Result<(), RecordError> {
        self.write(topic::FAULTS, log_time_ns, f)?;
        self.record_log(
            log_time_ns,
            LogLevel::Error,
            &f.source,
            &format!("fault {}: {}", f.code, f.reason),
        )
    }

    /// Records a board status message (any JSON object).
    pub fn record_board_status<T: Serialize>(
        &mut self,
        log_time_ns: u64,
        status: &T,
    ) -> Result<(), RecordError> {
        self.write(topic::BOARD_STATUS, log_time_ns, status)
    }

    /// Records loop timing.
    pub fn record_loop_timing(
        &mut self,
        log_time_ns: u64,
        t: &LoopTiming,
    ) -> Result<(), RecordError> {
        self.write(topic::LOOP_TIMING, log_time_ns, t)
    }

    /// Records scene geometry.
    pub fn record_scene(&mut self, log_time_ns: u64, s: &SceneUpdate) -> Result<(), RecordError> {
        self.write(topic::SCENE, log_time_ns, s)
    }

    /// Records one loop cycle on `/teleop/cycle`.
    pub fn record_cycle(&mut self, log_time_ns: u64, c: &TeleopCycle) -> Result<(), RecordError> {
        self.write(topic::TELEOP_CYCLE, log_time_ns, c)
    }

    /// Records the session metadata on `/session/info`.
    pub fn record_session(&mut self, log_time_ns: u64, s: &SessionInfo) -> Result<(), RecordError> {
        self.write(topic::SESSION, log_time_ns, s)
    }

    /// Records a log line on `/log`.
    pub fn record_log(
        &mut self,
        log_time_ns: u64,
        level: LogLevel,
        name: &str,
        message: &str,
    ) -> Result<(), RecordError> {
        self.write(
            topic::LOG,
            log_time_ns,
            &Log {
                timestamp: Time::from_ns(log_time_ns),
                level: level as u8,
                message: message.into(),
                name: name.into(),
                file: String::new(),
                line: 0,
            },
        )
    }

    /// Writes the summary and closes the file; returns its path.
    pub fn finish(mut self) -> Result<PathBuf, RecordError> {
        self.writer.finish().map_err(|e| self.mcap_err(e))?;
        let path = self.path.clone();
        let buf = self.writer.into_inner();
        let file = buf.into_inner().map_err(|e| RecordError::Io {
            path: path.display().to_string(),
            source: e.into_error(),
        })?;
        file.sync_all().map_err(|source| RecordError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Ok(path)
    }
}

/// One channel's messages.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Schema name.
    pub schema_name: String,
    /// Schema encoding (`jsonschema`).
    pub schema_encoding: String,
    /// Message encoding (`json`).
    pub message_encoding: String,
    /// `(log_time_ns, message)` in file order.
    pub messages: Vec<(u64, Value)>,
}

/// A recording read back.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct RecordingData {
    /// Per topic.
    pub channels: BTreeMap<String, Series>,
    /// `Some(reason)` when the file ended early (killed writer, no summary): everything up
    /// to the last complete chunk was read.
    pub truncated: Option<String>,
}

impl RecordingData {
    /// Messages of a topic (empty if absent).
    pub fn messages(&self, topic: &str) -> &[(u64, Value)] {
        self.channels
            .get(topic)
            .map(|s| s.messages.as_slice())
            .unwrap_or(&[])
    }
}

/// Reads a recording from bytes by a linear scan (no summary needed).
pub fn read_recording_bytes(bytes: &[u8], origin: &str) -> Result<RecordingData, RecordError> {
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(RecordError::NotMcap {
            path: origin.into(),
            message: "the file does not start with the MCAP magic".into(),
        });
    }
    let stream = mcap::MessageStream::new(bytes).map_err(|e| RecordError::NotMcap {
        path: origin.into(),
        message: e.to_string(),
    })?;
    let mut data = RecordingData::default();
    let mut any = false;
    for m in stream {
        match m {
            Ok(msg) => {
                any = true;
                let value: Value =
                    serde_json::from_slice(&msg.data).map_err(|e| RecordError::NotMcap {
                        path: origin.into(),
                        message: format!("message on {} is not JSON: {e}", msg.channel.topic),
                    })?;
                let series = data
                    .channels
                    .entry(msg.channel.topic.clone())
                    .or_insert_with(|| Series {
                        schema_name: msg
                            .channel
                            .schema
                            .as_ref()
                            .map(|s| s.name.clone())
                            .unwrap_or_default(),
                        schema_encoding: msg
                            .channel
                            .schema
                            .as_ref()
                            .map(|s| s.encoding.clone())
                            .unwrap_or_default(),
                        message_encoding: msg.channel.message_encoding.clone(),
                        messages: Vec::new(),
                    });
                series.messages.push((msg.log_time, value));
            }
            Err(e) => {
                data.truncated = Some(if any {
                    e.to_string()
                } else {
                    format!("{e} (before the first message)")
                });
                break;
            }
        }
    }
    Ok(data)
}

/// Reads a recording file (finished or not).
pub fn read_recording(path: &Path) -> Result<RecordingData, RecordError> {
    let bytes = std::fs::read(path).map_err(|source| RecordError::Io {
        path: path.display().to_string(),
        source,
    })?;
    read_recording_bytes(&bytes, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_channel_has_a_schema() {
        for c in CHANNELS {
            let s = schema_json(c.schema_name).expect(c.schema_name);
            assert_eq!(s["title"], c.schema_name);
        }
        assert!(schema_json("nope").is_none());
    }

    #[test]
    fn time_and_pose_conversion() {
        let t = Time::from_ns(3_000_000_042);
        assert_eq!((t.sec, t.nsec), (3, 42));
        let pose = Pose::from_parts(
            nalgebra::Translation3::new(0.1, 0.2, 0.3),
            nalgebra::Rotation3::from_axis_angle(
                &nalgebra::Vector3::z_axis(),
                std::f64::consts::FRAC_PI_2,
            ),
        );
        let p = FoxPose::from_pose(&pose);
        assert_eq!(p.position.y, 0.2);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!((p.orientation.z - h).abs() < 1e-12 && (p.orientation.w - h).abs() < 1e-12);
    }

    #[test]
    fn input_event_json_shapes() {
        let v = input_event_json(&InputEvent::KeyDown(crate::input::KeyAction::GammaUp));
        assert_eq!(v, json!({"kind": "key_down", "action": "gamma_up"}));
        let v = input_event_json(&InputEvent::ButtonPress(1));
        assert_eq!(v["button"], 1);
    }
}
