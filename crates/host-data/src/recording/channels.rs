//! The channels of a session recording: topic names, the [`CHANNELS`] list with each
//! channel's message type, and the JSON form of the host's own `ctbot.InputEvent` and
//! `ctbot.BoardStatus` messages.

use super::messages::{
    CollisionDistances, CtRegistration, Fault, FrameTransform, JointState, Log, LoopTiming,
    MotorCounts, PoseInFrame, SceneUpdate, SessionInfo, TeleopCycle,
};
use crate::input::{InputEvent, InputReading};
use crate::schema::{JsonSchema, Message};
use serde_json::{Value, json};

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
    /// The CT scan's placement (registration or nominal), in CT sessions.
    pub const CT_REGISTRATION: &str = "/ct/registration";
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
/// (the host's `logger::board_status_json`).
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
    ChannelSpec::of::<CtRegistration>(
        topic::CT_REGISTRATION,
        "the CT scan's placement: registration (LPS -> base, FRE, TRE, fiducials) or nominal",
    ),
];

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

/// The channels of a live Foxglove view: [`CHANNELS`] in order, with the same topics,
/// schema names and JSON Schemas as the recording.
pub fn live_channels() -> Vec<live::Channel> {
    CHANNELS
        .iter()
        .map(|c| live::Channel {
            topic: c.topic.to_string(),
            schema_name: c.schema_name.to_string(),
            schema: (c.schema)().to_string(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::messages::SceneEntityDeletion;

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
    fn input_event_json_shapes() {
        let v = input_event_json(&InputEvent::KeyDown(crate::input::KeyAction::GammaUp));
        assert_eq!(v, json!({"kind": "key_down", "action": "gamma_up"}));
        let v = input_event_json(&InputEvent::ButtonPress(1));
        assert_eq!(v["button"], 1);
    }
}
