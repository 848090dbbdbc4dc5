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
pub use crate::schema::{JsonSchema, Message};
use kinematics::{CountVector, JointVector, Pose};
use serde::Serialize;
use serde::de::DeserializeOwned;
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
    /// A message that does not decode as its channel's type.
    #[error("{topic}: message {index}: {message}")]
    Decode {
        /// Topic.
        topic: String,
        /// Index of the message in the channel.
        index: usize,
        /// What is wrong.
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

/// One channel of a session recording: its topic and its message type's schema.
#[derive(Clone, Copy, Debug)]
pub struct ChannelSpec {
    /// Topic name.
    pub topic: &'static str,
    /// Schema name (`foxglove.*` well-known or `ctbot.*`).
    pub schema_name: &'static str,
    /// What it carries.
    pub description: &'static str,
    /// The JSON Schema of the message type, derived from its fields.
    pub schema: fn() -> Value,
}

impl ChannelSpec {
    /// The channel of `topic` carrying messages of type `T`.
    pub const fn of<T: Message>(topic: &'static str, description: &'static str) -> Self {
        Self {
            topic,
            schema_name: T::SCHEMA_NAME,
            description,
            schema: T::schema,
        }
    }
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

/// `ctbot.InputEvent`: the flat JSON form of an [`InputEvent`] ([`input_event_json`]).
#[derive(Clone, Copy, Debug)]
pub struct InputEventMessage;

impl JsonSchema for InputEventMessage {
    fn schema() -> Value {
        crate::schema::object_schema(
            Some((
                "ctbot.InputEvent",
                "Input event; kind is motion, button_press, button_release, key_down, key_up or disconnected",
            )),
            &[
                ("kind", "", String::schema()),
                ("axes", "", <[f64; 6]>::schema()),
                ("period_ms", "", json!({"type": ["integer", "null"]})),
                ("button", "", u8::schema()),
                ("action", "", String::schema()),
                ("reason", "", String::schema()),
            ],
        )
    }
}

impl Message for InputEventMessage {
    const SCHEMA_NAME: &'static str = "ctbot.InputEvent";
}

/// `ctbot.BoardStatus`: the board's status as a JSON object
/// ([`crate::logger::board_status_json`]).
#[derive(Clone, Copy, Debug)]
pub struct BoardStatusMessage;

impl JsonSchema for BoardStatusMessage {
    fn schema() -> Value {
        json!({"title": "ctbot.BoardStatus",
            "description": "Status message of the board daemon", "type": "object"})
    }
}

impl Message for BoardStatusMessage {
    const SCHEMA_NAME: &'static str = "ctbot.BoardStatus";
}

/// The channels every session recording has, in registration order: each with the type
/// of its messages, which gives the schema.
pub const CHANNELS: &[ChannelSpec] = &[
    ChannelSpec::of::<InputReading>(
        topic::INPUT_READING,
        "device state: axes [x y z rx ry rz] normalised, buttons bitmask, t, connected",
    ),
    ChannelSpec::of::<InputEventMessage>(
        topic::INPUT_EVENT,
        "device and key events (motion, press, release, key_down, key_up, disconnected)",
    ),
    ChannelSpec::of::<PoseInFrame>(
        topic::TARGET_POSE,
        "target pose of frame 6 in the robot base frame",
    ),
    ChannelSpec::of::<PoseInFrame>(
        topic::TIP_POSE,
        "needle tip pose (frame 8) in the robot base frame",
    ),
    ChannelSpec::of::<FrameTransform>(
        topic::TF,
        "transforms base -> frame6_target, base -> needle_tip, ...",
    ),
    ChannelSpec::of::<JointState>(
        topic::JOINTS_COMMANDED,
        "commanded joint positions q1..q7 (m, rad)",
    ),
    ChannelSpec::of::<JointState>(
        topic::JOINTS_MEASURED,
        "measured joint positions q1..q7 (m, rad)",
    ),
    ChannelSpec::of::<MotorCounts>(topic::MOTORS_COMMANDED, "commanded encoder counts m1..m7"),
    ChannelSpec::of::<MotorCounts>(topic::MOTORS_MEASURED, "measured encoder counts m1..m7"),
    ChannelSpec::of::<CollisionDistances>(
        topic::COLLISION,
        "closest distances per pair, the minimum and the speed scale applied",
    ),
    ChannelSpec::of::<Fault>(topic::FAULTS, "faults with their source, code and reason"),
    ChannelSpec::of::<BoardStatusMessage>(
        topic::BOARD_STATUS,
        "the board's status messages as JSON objects",
    ),
    ChannelSpec::of::<LoopTiming>(
        topic::LOOP_TIMING,
        "loop period, compute time, overruns, records the recorder dropped",
    ),
    ChannelSpec::of::<SceneUpdate>(
        topic::SCENE,
        "bore, table, patient and robot geometry (cubes, cylinders, triangle lists)",
    ),
    ChannelSpec::of::<Log>(topic::LOG, "operator messages and host log lines"),
    ChannelSpec::of::<TeleopCycle>(
        topic::TELEOP_CYCLE,
        "per loop cycle: the guarded input (twist, gamma, insertion steps, enabled), the branch that ran and the motion status",
    ),
    ChannelSpec::of::<SessionInfo>(
        topic::SESSION,
        "session metadata: mode, start configuration, loop rate",
    ),
];

schema_struct! {
    /// Foxglove `time`.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
    pub struct Time {
        /// Seconds.
        pub sec: u32,
        /// Nanoseconds, < 1e9.
        pub nsec: u32,
    }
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

schema_struct! {
    /// Foxglove `duration`.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
    pub struct FoxDuration {
        /// Seconds.
        pub sec: i32,
        /// Nanoseconds.
        pub nsec: u32,
    }
}

schema_struct! {
    /// Foxglove `Vector3`.
    #[derive(Clone, Copy, Debug, PartialEq, Default)]
    pub struct Vector3 {
        /// x.
        pub x: f64,
        /// y.
        pub y: f64,
        /// z.
        pub z: f64,
    }
}

schema_struct! {
    /// Foxglove `Quaternion`.
    #[derive(Clone, Copy, Debug, PartialEq)]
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

schema_struct! {
    /// Foxglove `Pose`.
    #[derive(Clone, Copy, Debug, PartialEq, Default)]
    pub struct FoxPose {
        /// Position (m).
        pub position: Vector3,
        /// Orientation.
        pub orientation: Quaternion,
    }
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

schema_struct! {
    /// `foxglove.FrameTransform`.
    #[derive(Clone, Debug, PartialEq)]
    message = "foxglove.FrameTransform", "A transform between two reference frames in 3D space";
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
}

schema_struct! {
    /// `foxglove.PoseInFrame`.
    #[derive(Clone, Debug, PartialEq)]
    message = "foxglove.PoseInFrame", "A timestamped pose for an object or reference frame in 3D space";
    pub struct PoseInFrame {
        /// Time.
        pub timestamp: Time,
        /// Frame of the pose.
        pub frame_id: String,
        /// The pose.
        pub pose: FoxPose,
    }
}

schema_struct! {
    /// Foxglove `Color` (0..1).
    #[derive(Clone, Copy, Debug, PartialEq)]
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
}

schema_struct! {
    /// Foxglove `CubePrimitive`.
    #[derive(Clone, Debug, PartialEq)]
    pub struct CubePrimitive {
        /// Centre and orientation.
        pub pose: FoxPose,
        /// Size along each axis (m).
        pub size: Vector3,
        /// Colour.
        pub color: Color,
    }
}

schema_struct! {
    /// Foxglove `CylinderPrimitive` (axis along z).
    #[derive(Clone, Debug, PartialEq)]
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
}

schema_struct! {
    /// Foxglove `TriangleListPrimitive`.
    #[derive(Clone, Debug, PartialEq)]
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
}

schema_struct! {
    /// Foxglove `KeyValuePair`.
    #[derive(Clone, Debug, PartialEq)]
    pub struct KeyValuePair {
        /// Key.
        pub key: String,
        /// Value.
        pub value: String,
    }
}

schema_struct! {
    /// Foxglove `SceneEntity` (the primitive kinds this host uses; the others are empty).
    #[derive(Clone, Debug, PartialEq)]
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

schema_struct! {
    /// Foxglove `SceneEntityDeletion`.
    #[derive(Clone, Debug, PartialEq)]
    pub struct SceneEntityDeletion {
        /// Time.
        pub timestamp: Time,
        /// 0 = matching id, 1 = all.
        #[serde(rename = "type")]
        pub kind: u8,
        /// Id (for kind 0).
        pub id: String,
    }
}

schema_struct! {
    /// `foxglove.SceneUpdate`.
    #[derive(Clone, Debug, PartialEq, Default)]
    message = "foxglove.SceneUpdate", "An update to the entities displayed in a 3D scene";
    pub struct SceneUpdate {
        /// Deletions.
        pub deletions: Vec<SceneEntityDeletion>,
        /// Entities to add or replace.
        pub entities: Vec<SceneEntity>,
    }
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

schema_struct! {
    /// `foxglove.Log`.
    #[derive(Clone, Debug, PartialEq)]
    message = "foxglove.Log", "A log message";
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
}

schema_struct! {
    /// `ctbot.JointState`.
    #[derive(Clone, Debug, PartialEq)]
    message = "ctbot.JointState", "Joint positions q1..q7 (m for prismatic, rad for revolute joints)";
    pub struct JointState {
        /// Time.
        pub timestamp: Time,
        /// q1..q7 (m for prismatic, rad for revolute).
        pub q: Vec<f64>,
    }
}

schema_struct! {
    /// `ctbot.MotorCounts`.
    #[derive(Clone, Debug, PartialEq)]
    message = "ctbot.MotorCounts", "Encoder counts of actuators m1..m7";
    pub struct MotorCounts {
        /// Time.
        pub timestamp: Time,
        /// Encoder counts m1..m7.
        pub counts: Vec<i64>,
    }
}

schema_struct! {
    /// One closest-distance pair.
    #[derive(Clone, Debug, PartialEq)]
    pub struct DistancePair {
        /// First body (e.g. "arm_tube").
        pub a: String,
        /// Second body (e.g. "bore").
        pub b: String,
        /// Distance (m), negative = penetration.
        pub distance_m: f64,
    }
}

schema_struct! {
    /// `ctbot.CollisionDistances`.
    #[derive(Clone, Debug, PartialEq)]
    message = "ctbot.CollisionDistances", "Closest distances between robot bodies and the scene";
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
}

schema_struct! {
    /// `ctbot.Fault`.
    #[derive(Clone, Debug, PartialEq)]
    message = "ctbot.Fault", "A fault with its source and reason";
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
}

schema_struct! {
    /// `ctbot.TeleopCycle`: the loop's guarded input and outcome of one cycle.
    #[derive(Clone, Debug, PartialEq)]
    message = "ctbot.TeleopCycle", "Input and outcome of one teleoperation cycle";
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
}

schema_struct! {
    /// `ctbot.SessionInfo`.
    #[derive(Clone, Debug, PartialEq)]
    message = "ctbot.SessionInfo", "Session metadata";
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
}

schema_struct! {
    /// `ctbot.LoopTiming`.
    #[derive(Clone, Debug, PartialEq)]
    message = "ctbot.LoopTiming", "Timing of the teleoperation loop";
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
        pub dropped_records: u64,
    }
}

/// Which joint/motor stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    /// What the host commands.
    Commanded,
    /// What the board measures.
    Measured,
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
            let schema = (spec.schema)();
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
    /// The messages of `topic` decoded as `T` (e.g. `decode::<SessionInfo>(topic::SESSION)`);
    /// a channel whose schema is not `T`'s is refused. An absent topic gives no messages.
    pub fn decode<T: Message + DeserializeOwned>(
        &self,
        topic: &str,
    ) -> Result<Vec<(u64, T)>, RecordError> {
        let Some(series) = self.channels.get(topic) else {
            return Ok(Vec::new());
        };
        if series.schema_name != T::SCHEMA_NAME {
            return Err(RecordError::Decode {
                topic: topic.into(),
                index: 0,
                message: format!(
                    "the channel's schema is {}, not {}",
                    series.schema_name,
                    T::SCHEMA_NAME
                ),
            });
        }
        series
            .messages
            .iter()
            .enumerate()
            .map(|(index, (t, v))| {
                T::deserialize(v)
                    .map(|m| (*t, m))
                    .map_err(|e| RecordError::Decode {
                        topic: topic.into(),
                        index,
                        message: e.to_string(),
                    })
            })
            .collect()
    }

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
    fn every_channel_schema_is_derived_from_its_type() {
        for c in CHANNELS {
            let s = (c.schema)();
            assert_eq!(s["title"], c.schema_name);
            assert_eq!(s["type"], "object");
        }
        // Fields, their types and their doc comments come from the struct.
        let s = LoopTiming::schema();
        assert_eq!(s["properties"]["compute_us"]["type"], "number");
        assert_eq!(s["properties"]["overruns"]["minimum"], 0);
        assert_eq!(
            s["properties"]["compute_us"]["description"],
            "Compute time of this iteration (us)."
        );
        assert_eq!(
            JointState::schema()["properties"]["timestamp"]["properties"]["nsec"]["type"],
            "integer"
        );
        // A renamed field is named as in the JSON.
        let d = SceneEntityDeletion::schema();
        assert!(d["properties"].get("type").is_some() && d["properties"].get("kind").is_none());
        assert_eq!(
            SessionInfo::schema()["properties"]["start_q"]["maxItems"],
            7
        );
    }

    #[test]
    fn typed_decode_checks_the_schema() {
        let mut data = RecordingData::default();
        let msg = JointState {
            timestamp: Time::from_ns(5),
            q: vec![0.1; 7],
        };
        data.channels.insert(
            topic::JOINTS_COMMANDED.into(),
            Series {
                schema_name: "ctbot.JointState".into(),
                schema_encoding: "jsonschema".into(),
                message_encoding: "json".into(),
                messages: vec![(5, serde_json::to_value(&msg).expect("json"))],
            },
        );
        let got = data
            .decode::<JointState>(topic::JOINTS_COMMANDED)
            .expect("decodes");
        assert_eq!(got, vec![(5, msg)]);
        let e = data
            .decode::<SessionInfo>(topic::JOINTS_COMMANDED)
            .expect_err("wrong type");
        assert!(e.to_string().contains("not ctbot.SessionInfo"), "{e}");
        assert!(
            data.decode::<Fault>(topic::FAULTS)
                .expect("absent")
                .is_empty()
        );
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
