//! The message types of a recording: Foxglove well-known schemas (`foxglove.*`, with
//! their field names) and the host's `ctbot.*` messages, each a [`schema_struct!`] whose
//! JSON Schema is derived from its fields.

use kinematics::Pose;
use serde_json::Value;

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
        /// Motion status label (e.g. `FOLLOWING`, `SLIDE_ALONG_OBSTACLE`).
        pub status: String,
        /// The constraint that bound the motion: `none`, `obstacle <part> - <other>`, `joint limit q<i>`, `acceleration q<i>`, `speed q<i>`, `insertion lock`, `singularity` or `infeasible`.
        pub constraint: String,
        /// The fraction of the command executed (0..1).
        pub scale: f64,
        /// The configuration the command re-started from before this cycle's law ran (the board acknowledged an arm or refused a setpoint: the command continues from the measurement); null when it did not.
        pub reseed_q: Option<[f64; 7]>,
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
    /// `ctbot.CtRegistration`: where the session's CT scan is. Poses map LPS (in metres:
    /// the image's mm / 1000) to the scene and to the robot base frame.
    #[derive(Clone, Debug, PartialEq)]
    message = "ctbot.CtRegistration", "The CT scan's placement: the robot-to-CT registration or the nominal placement";
    pub struct CtRegistration {
        /// Time.
        pub timestamp: Time,
        /// The scan (DICOM folder, NRRD or NIfTI file).
        pub scan: String,
        /// True without a registration: the documented nominal placement, not a measured one.
        pub nominal: bool,
        /// Scene <- LPS (m).
        pub scene_from_lps: FoxPose,
        /// Robot base <- LPS (m): the registration's rigid transform.
        pub base_from_lps: FoxPose,
        /// Fiducial registration error (RMS, mm); null when nominal.
        pub fre_mm: Option<f64>,
        /// Leave-one-out target registration error estimate (RMS, mm); null when nominal or with 3 fiducials.
        pub tre_loo_mm: Option<f64>,
        /// Fiducial pairs of the registration (0 when nominal).
        pub points: u32,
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
