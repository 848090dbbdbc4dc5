//! The ProstateBRP-style workflow as a pure state machine: OpenIGTLink messages and the
//! loop's view in, replies, key actions, a planning request and a joint-space goal out.
//!
//! Commands are STRING messages with device name `CMD_<id>` and the command as text;
//! each is acknowledged with a STRING `ACK_<id>` holding the same text, then answered
//! with a STATUS whose device name is the command. The calibration (`CLB_<id>`) and the
//! target (`TGT_<id>`, a TRANSFORM, POSITION or POINT) are acknowledged with the same
//! body under `ACK_<id>`. Nothing here moves the robot: motion goes out as key actions
//! (arm, stop) through the input guard and as a joint-space goal through the loop's
//! collision-gated joint move, like the SpaceMouse and the scripted operator.

use super::frames::{self, Frames};
use super::planner::Planned;
use crate::cycle::View;
use crate::demo::BiopsyPlan;
use crate::input::KeyAction;
use igtl::{Body, DeviceName, Message, Point, StatusCode, Timestamp};
use kinematics::{JointVector, Pose, Vector3};
use protocol::State;

/// The phase of the workflow.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// No command received yet: the session's own input drives.
    Idle,
    /// Arming the board.
    StartUp,
    /// Planning in Slicer (the robot waits).
    Planning,
    /// Waiting for the CT-to-robot transform.
    Calibration,
    /// Waiting for a target; planning it.
    Targeting,
    /// Moving to the pre-insertion pose of the plan.
    MoveToTarget,
    /// Teleoperation with the session's input (insertion with the insert keys).
    Manual,
    /// Stopped (the board is disarmed).
    Stop,
    /// Emergency stop: every command but START_UP is refused.
    Emergency,
}

impl Phase {
    /// The command name of the phase (`IDLE` before any command).
    pub fn name(self) -> &'static str {
        match self {
            Phase::Idle => "IDLE",
            Phase::StartUp => "START_UP",
            Phase::Planning => "PLANNING",
            Phase::Calibration => "CALIBRATION",
            Phase::Targeting => "TARGETING",
            Phase::MoveToTarget => "MOVE_TO_TARGET",
            Phase::Manual => "MANUAL",
            Phase::Stop => "STOP",
            Phase::Emergency => "EMERGENCY",
        }
    }

    /// The phase a command names.
    pub fn from_command(s: &str) -> Option<Self> {
        [
            Phase::StartUp,
            Phase::Planning,
            Phase::Calibration,
            Phase::Targeting,
            Phase::MoveToTarget,
            Phase::Manual,
            Phase::Stop,
            Phase::Emergency,
        ]
        .into_iter()
        .find(|p| p.name() == s)
    }
}

/// Seconds START_UP waits for the board to arm.
pub const START_UP_TIMEOUT_S: f64 = 10.0;
/// Tip distance (m) between command and measurement under which a move has arrived.
pub const ARRIVED_M: f64 = 2e-4;

/// The target and what the planner said about it.
#[derive(Clone, Debug)]
pub enum Targeted {
    /// Planning on the worker thread (target in the CT frame, m).
    Planning(Vector3),
    /// Reachable: the plan.
    Reachable(Box<BiopsyPlan>),
    /// Not reachable, and why.
    Unreachable(String),
}

/// The workflow state and its outputs of the current cycle.
pub struct Workflow {
    phase: Phase,
    frames: Frames,
    target: Option<Targeted>,
    startup_since: Option<f64>,
    arrived: bool,
    /// Replies to send (drained by the caller).
    pub replies: Vec<Message>,
    /// Key actions to give the input guard this cycle (drained by the caller).
    pub keys: Vec<KeyAction>,
    /// A target (scene frame, m) to plan on the worker thread (taken by the caller).
    pub plan_request: Option<Vector3>,
    /// Whether to send the scan to every client (START_UP; reset by the caller).
    pub send_image: bool,
}

fn message(device: &str, body: Body) -> Message {
    Message {
        device: DeviceName::new(device),
        timestamp: Timestamp::default(),
        body,
    }
}

fn status(device: &str, code: StatusCode, name: &str, text: impl Into<String>) -> Message {
    message(device, Body::status(code, name, text))
}

impl Workflow {
    /// A workflow in `Idle` with the robot's base pose in the scene (m).
    pub fn new(base: Pose) -> Self {
        Self::with_frames(Frames::new(base))
    }

    /// A workflow in `Idle` with these frames (a CT session's are placed).
    pub fn with_frames(frames: Frames) -> Self {
        Self {
            phase: Phase::Idle,
            frames,
            target: None,
            startup_since: None,
            arrived: false,
            replies: Vec::new(),
            keys: Vec::new(),
            plan_request: None,
            send_image: false,
        }
    }

    /// The phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The frames (base pose, calibration).
    pub fn frames(&self) -> &Frames {
        &self.frames
    }

    /// The target state.
    pub fn target(&self) -> Option<&Targeted> {
        self.target.as_ref()
    }

    /// Whether the session's own input (device, keyboard, script) may move the robot:
    /// before any command and in `MANUAL`. The stop, arm and disarm keys always pass.
    pub fn device_allowed(&self) -> bool {
        matches!(self.phase, Phase::Idle | Phase::Manual)
    }

    /// The joint-space goal of `MOVE_TO_TARGET` (the plan's pre-insertion configuration).
    pub fn goal(&self) -> Option<JointVector> {
        match (&self.target, self.phase) {
            (Some(Targeted::Reachable(p)), Phase::MoveToTarget) => Some(p.q_pre),
            _ => None,
        }
    }

    fn reply(&mut self, m: Message) {
        self.replies.push(m);
    }

    /// Handles one well-formed message.
    pub fn handle(&mut self, m: &Message, v: &View) {
        let device = m.device.as_str().into_owned();
        let id = device.split_once('_').map(|(_, id)| id.to_string());
        let kind = device.split_once('_').map(|(k, _)| k).unwrap_or("");
        match (&m.body, kind, id) {
            (Body::String { text, .. }, "CMD", Some(id)) => self.command(text.trim(), &id, v),
            (Body::Transform(_), "CLB", Some(id)) => self.calibration(m, &id),
            (Body::Transform(_) | Body::Position { .. } | Body::Point(_), "TGT", Some(id)) => {
                self.targeting(m, &id)
            }
            _ => self.reply(status(
                "ERROR",
                StatusCode::UnknownInstruction,
                "UNEXPECTED",
                format!(
                    "unexpected {} {device:?}: send STRING CMD_<id>, TRANSFORM CLB_<id> or TRANSFORM/POINT TGT_<id>",
                    m.body.type_name()
                ),
            )),
        }
    }

    fn command(&mut self, text: &str, id: &str, v: &View) {
        let Some(p) = Phase::from_command(text) else {
            self.reply(status(
                "ERROR",
                StatusCode::UnknownInstruction,
                "UNKNOWN_COMMAND",
                format!(
                    "unknown command {text:?} (START_UP, PLANNING, CALIBRATION, TARGETING, MOVE_TO_TARGET, MANUAL, STOP, EMERGENCY)"
                ),
            ));
            return;
        };
        self.reply(message(&format!("ACK_{id}"), Body::string(text)));
        let name = p.name();
        if self.phase == Phase::Emergency && !matches!(p, Phase::StartUp | Phase::Emergency) {
            self.reply(status(
                name,
                StatusCode::Panic,
                "EMERGENCY",
                "in emergency stop: send START_UP first",
            ));
            return;
        }
        match p {
            Phase::StartUp => {
                self.keys.push(KeyAction::Arm);
                self.send_image = true;
                self.startup_since = Some(v.t);
                self.phase = p;
            }
            Phase::Planning => {
                self.phase = p;
                self.reply(status(name, StatusCode::Ok, "OK", "planning"));
            }
            Phase::Calibration => {
                self.phase = p;
                self.reply(status(
                    name,
                    StatusCode::NotReady,
                    "WAITING",
                    "send the CT-to-robot TRANSFORM CLB_<id>",
                ));
            }
            Phase::Targeting => {
                if self.frames.calibration().is_none() {
                    self.reply(status(
                        name,
                        StatusCode::NotReady,
                        "NO_CALIBRATION",
                        "no calibration: send CALIBRATION and the TRANSFORM CLB_<id> first",
                    ));
                    return;
                }
                self.phase = p;
                self.reply(status(
                    name,
                    StatusCode::NotReady,
                    "WAITING",
                    format!(
                        "send the target as TRANSFORM or POINT TGT_<id> (CT frame from the {})",
                        self.frames.calibration_source()
                    ),
                ));
            }
            Phase::MoveToTarget => {
                let why = match &self.target {
                    _ if !v.armed => Some("the board is not armed: send START_UP".to_string()),
                    _ if v.depth.is_some_and(|d| d > 0.0) => Some(format!(
                        "the needle is {:.1} mm inside the patient: retract in MANUAL first",
                        v.depth.unwrap_or(0.0) * 1e3
                    )),
                    Some(Targeted::Reachable(_)) => None,
                    Some(Targeted::Planning(_)) => Some("the target is still being planned".into()),
                    Some(Targeted::Unreachable(r)) => {
                        Some(format!("the target is unreachable: {r}"))
                    }
                    None => Some("no target: send TARGETING and a target first".into()),
                };
                match why {
                    Some(why) => self.reply(status(name, StatusCode::NotReady, "NOT_READY", why)),
                    None => {
                        self.phase = p;
                        self.arrived = false;
                    }
                }
            }
            Phase::Manual => {
                self.phase = p;
                self.reply(status(
                    name,
                    StatusCode::Ok,
                    "OK",
                    "manual: the operator's input drives (insertion along the needle only)",
                ));
            }
            Phase::Stop | Phase::Emergency => {
                self.keys.push(KeyAction::Stop);
                self.phase = p;
                let (code, text) = if p == Phase::Stop {
                    (StatusCode::Ok, "motion stopped, board disarmed")
                } else {
                    (
                        StatusCode::Panic,
                        "emergency stop: motion stopped, board disarmed; START_UP re-arms",
                    )
                };
                self.reply(status(name, code, name, text));
            }
            Phase::Idle => {}
        }
    }

    fn calibration(&mut self, m: &Message, id: &str) {
        let Body::Transform(mat) = &m.body else {
            return;
        };
        self.reply(message(&format!("ACK_{id}"), m.body.clone()));
        if self.phase != Phase::Calibration {
            self.reply(status(
                "CALIBRATION",
                StatusCode::NotReady,
                "NOT_IN_CALIBRATION",
                "send CMD CALIBRATION before the transform",
            ));
            return;
        }
        match frames::pose_from_igtl(mat) {
            Ok(t) => {
                self.frames.set_calibration(t);
                self.target = None;
                self.reply(status(
                    "CALIBRATION",
                    StatusCode::Ok,
                    "OK",
                    "calibration received: poses are streamed in the CT frame",
                ));
            }
            Err(why) => self.reply(status(
                "CALIBRATION",
                StatusCode::ConfigError,
                "BAD_TRANSFORM",
                why,
            )),
        }
    }

    fn targeting(&mut self, m: &Message, id: &str) {
        self.reply(message(&format!("ACK_{id}"), m.body.clone()));
        let p_ct = match &m.body {
            Body::Transform(t) => Some([t[0][3], t[1][3], t[2][3]]),
            Body::Position { p, .. } => Some(*p),
            Body::Point(pts) => pts.first().map(|p| p.xyz),
            _ => None,
        };
        let why = if self.phase != Phase::Targeting {
            Some("send CMD TARGETING before the target")
        } else if matches!(self.target, Some(Targeted::Planning(_))) {
            Some("busy: the previous target is still being planned")
        } else {
            None
        };
        if let Some(why) = why {
            self.reply(status("TARGET", StatusCode::NotReady, "NOT_READY", why));
            return;
        }
        let (Some(p), Some(scene)) = (p_ct, p_ct.and_then(|p| self.frames.scene_from_ct_mm(&p)))
        else {
            self.reply(status(
                "TARGET",
                StatusCode::NotReady,
                "NO_CALIBRATION",
                "no calibration",
            ));
            return;
        };
        let p = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) * 1e-3;
        self.target = Some(Targeted::Planning(p));
        self.plan_request = Some(scene);
    }

    /// The answer of the planner named `planner` for the requested target.
    pub fn plan_done(&mut self, planner: &str, r: Result<Planned, String>) {
        let Some(Targeted::Planning(_)) = self.target else {
            return;
        };
        match r {
            Ok(Planned { plan, numbers }) => {
                let f = &self.frames;
                let entry = f.ct_mm_from_scene(&plan.entry);
                let target = f.ct_mm_from_scene(&plan.target);
                let q: Vec<String> = plan.q_pre.iter().map(|x| format!("{x:.6}")).collect();
                let own: Vec<String> = numbers.iter().map(|(k, v)| format!("{k}={v}")).collect();
                let text = format!(
                    "reachable; planner={planner}; entry_mm=[{:.1}, {:.1}, {:.1}]; depth_mm={:.1}; tilt_deg={:.1}; {}; q_pre=[{}]",
                    entry[0],
                    entry[1],
                    entry[2],
                    plan.depth * 1e3,
                    plan.tilt.to_degrees(),
                    own.join("; "),
                    q.join(", ")
                );
                let point = |name: &str, xyz: [f32; 3], rgba| Point {
                    name: igtl::Name::new(name),
                    group: igtl::Name::new("plan"),
                    rgba,
                    xyz,
                    diameter: 2.0,
                    owner: igtl::Name::new("ctbot"),
                };
                self.reply(message(
                    "PLAN",
                    Body::Point(vec![
                        point("entry", entry, [0, 255, 0, 255]),
                        point("target", target, [255, 0, 0, 255]),
                    ]),
                ));
                self.reply(status("TARGET", StatusCode::Ok, "REACHABLE", text));
                self.target = Some(Targeted::Reachable(Box::new(plan)));
            }
            Err(why) => {
                self.reply(status(
                    "TARGET",
                    StatusCode::NotFound,
                    "UNREACHABLE",
                    format!("planner={planner}; {why}"),
                ));
                self.target = Some(Targeted::Unreachable(why));
            }
        }
    }

    /// Per cycle: the completion of START_UP and MOVE_TO_TARGET.
    pub fn tick(&mut self, v: &View, tip_divergence: Option<f64>) {
        if let Some(t0) = self.startup_since {
            if v.armed {
                self.startup_since = None;
                self.reply(status("START_UP", StatusCode::Ok, "OK", "board armed"));
            } else if v.t - t0 > START_UP_TIMEOUT_S {
                self.startup_since = None;
                let why = match v.board.map(|s| s.state) {
                    Some(State::Fault) => "the board is in fault and did not re-arm",
                    None => "no board status (link down?)",
                    _ => "the board did not arm",
                };
                self.reply(status("START_UP", StatusCode::TimeOut, "TIMEOUT", why));
            }
        }
        if self.phase == Phase::MoveToTarget && !self.arrived {
            if !v.armed {
                self.phase = Phase::Stop;
                self.reply(status(
                    "MOVE_TO_TARGET",
                    StatusCode::NotReady,
                    "DISARMED",
                    "the board disarmed during the move",
                ));
            } else if let Some(goal) = self.goal()
                && (v.q_cmd - goal).amax() < 1e-9
                && tip_divergence.is_some_and(|d| d < ARRIVED_M)
            {
                self.arrived = true;
                self.reply(status(
                    "MOVE_TO_TARGET",
                    StatusCode::Ok,
                    "ARRIVED",
                    "at the pre-insertion pose, needle aligned with the plan: MANUAL to insert",
                ));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(t: f64, armed: bool) -> View {
        View::at_rest(t, JointVector::zeros(), armed, 0.5)
    }

    fn cmd(id: &str, text: &str) -> Message {
        message(&format!("CMD_{id}"), Body::string(text))
    }

    fn statuses(w: &mut Workflow) -> Vec<(String, u16, String)> {
        w.replies
            .drain(..)
            .filter_map(|m| match m.body {
                Body::Status { code, message, .. } => {
                    Some((m.device.as_str().into_owned(), code, message))
                }
                _ => None,
            })
            .collect()
    }

    fn plan(q_pre: JointVector) -> BiopsyPlan {
        BiopsyPlan {
            target: Vector3::new(-0.085, -0.03, 0.57),
            entry: Vector3::new(-0.085, -0.08, 0.57),
            direction: Vector3::y(),
            depth: 0.05,
            standoff: 0.01,
            q_pre,
            q7_target: 0.062,
            bone_clearance: 0.004,
            crossed: vec!["skin".into(), "lung".into()],
            tilt: 0.0,
        }
    }

    #[test]
    fn commands_are_acknowledged_and_start_up_reports_the_arm() {
        let mut w = Workflow::new(Pose::identity());
        w.handle(&cmd("0001", "START_UP"), &view(0.0, false));
        assert_eq!(w.keys, [KeyAction::Arm]);
        assert_eq!(w.replies[0].device.as_str(), "ACK_0001");
        assert_eq!(w.replies[0].body, Body::string("START_UP"));
        w.replies.clear();
        w.tick(&view(0.1, false), None);
        assert!(w.replies.is_empty(), "nothing until the board armed");
        w.tick(&view(0.2, true), None);
        assert_eq!(
            statuses(&mut w),
            [("START_UP".into(), 1, "board armed".into())]
        );
        // A second START_UP that never arms times out.
        w.handle(&cmd("2", "START_UP"), &view(1.0, false));
        w.replies.clear();
        w.tick(&view(1.0 + START_UP_TIMEOUT_S + 0.1, false), None);
        assert_eq!(statuses(&mut w)[0].1, StatusCode::TimeOut as u16);
    }

    #[test]
    fn unknown_and_unexpected_messages_get_a_status_error_and_no_ack() {
        let mut w = Workflow::new(Pose::identity());
        w.handle(&cmd("9", "FLY"), &view(0.0, false));
        w.handle(&message("Hello", Body::string("hi")), &view(0.0, false));
        w.handle(
            &message("TGT_x", Body::string("not a transform")),
            &view(0.0, false),
        );
        let s = statuses(&mut w);
        assert_eq!(s.len(), 3);
        assert!(s.iter().all(|(d, c, _)| d == "ERROR" && *c == 12), "{s:?}");
        assert!(s[0].2.contains("unknown command \"FLY\""));
        assert_eq!(w.phase(), Phase::Idle);
        assert!(w.keys.is_empty());
    }

    #[test]
    fn calibration_then_target_then_move_goes_through_the_plan() {
        let base = Pose::from_parts(
            nalgebra::Translation3::new(0.0, 0.2, 0.3),
            kinematics::Rotation3::from_axis_angle(&Vector3::z_axis(), 0.5),
        );
        let mut w = Workflow::new(base);
        let v = view(0.0, true);
        w.handle(&cmd("1", "TARGETING"), &v);
        assert_eq!(statuses(&mut w)[0].1, StatusCode::NotReady as u16);
        assert_eq!(w.phase(), Phase::Idle);
        // A transform outside CALIBRATION is not taken.
        let calib = Pose::from_parts(
            nalgebra::Translation3::new(0.01, -0.02, 0.1),
            kinematics::Rotation3::from_axis_angle(&Vector3::x_axis(), 0.3),
        );
        let clb = message("CLB_2", Body::Transform(frames::igtl_from_pose(&calib)));
        w.handle(&clb, &v);
        assert!(w.frames().calibration().is_none());
        w.handle(&cmd("3", "CALIBRATION"), &v);
        w.handle(&clb, &v);
        assert!(
            w.replies
                .iter()
                .any(|m| m.device.as_str() == "ACK_2" && m.body == clb.body)
        );
        assert_eq!(statuses(&mut w).last().map(|s| s.1), Some(1));
        assert!(w.frames().calibration().is_some());
        w.handle(&cmd("4", "TARGETING"), &v);
        let mut t = [[0.0f32; 4]; 3];
        t[0][3] = 10.0;
        t[1][3] = -20.0;
        t[2][3] = 50.0;
        w.handle(&message("TGT_5", Body::Transform(t)), &v);
        let req = w.plan_request.take().expect("a planning request");
        let expect = base * calib * nalgebra::Point3::new(0.01, -0.02, 0.05);
        assert!((req - expect.coords).norm() < 1e-6);
        // MOVE_TO_TARGET while planning is refused.
        w.handle(&cmd("6", "MOVE_TO_TARGET"), &v);
        assert!(statuses(&mut w).last().is_some_and(|s| s.1 == 13));
        assert_eq!(w.goal(), None);
        let q_pre = JointVector::from_column_slice(&[0.01, 0.0, 0.1, 0.0, 0.2, 0.0, 0.002]);
        let numbers = vec![("crosses", "skin+lung".to_string())];
        w.plan_done(
            "phantom",
            Ok(Planned {
                plan: plan(q_pre),
                numbers,
            }),
        );
        let s = statuses(&mut w);
        assert_eq!(s[0].0, "TARGET");
        assert_eq!(s[0].1, 1);
        assert!(s[0].2.contains("depth_mm=50.0") && s[0].2.contains("q_pre=[0.010000"));
        assert!(s[0].2.starts_with("reachable; planner=phantom; entry_mm="));
        assert!(s[0].2.contains("; crosses=skin+lung; q_pre="), "{}", s[0].2);
        // Not armed, or the needle inside the patient: refused.
        w.handle(&cmd("7", "MOVE_TO_TARGET"), &view(0.0, false));
        assert!(
            statuses(&mut w)
                .last()
                .is_some_and(|s| s.2.contains("not armed"))
        );
        let mut inside = v.clone();
        inside.depth = Some(0.01);
        w.handle(&cmd("8", "MOVE_TO_TARGET"), &inside);
        assert!(
            statuses(&mut w)
                .last()
                .is_some_and(|s| s.2.contains("inside the patient"))
        );
        assert_eq!(w.goal(), None);
        w.handle(&cmd("9", "MOVE_TO_TARGET"), &v);
        assert_eq!(w.goal(), Some(q_pre));
        assert!(!w.device_allowed());
        // Arrival: the command at the goal and the measurement close to it.
        let mut at = v.clone();
        at.q_cmd = q_pre;
        w.replies.clear();
        w.tick(&at, Some(1e-3));
        assert!(w.replies.is_empty(), "the measurement is still 1 mm away");
        w.tick(&at, Some(1e-5));
        assert_eq!(
            statuses(&mut w),
            [(
                "MOVE_TO_TARGET".into(),
                1,
                "at the pre-insertion pose, needle aligned with the plan: MANUAL to insert".into()
            )]
        );
        w.handle(&cmd("10", "MANUAL"), &v);
        assert!(w.device_allowed());
        assert_eq!(w.goal(), None);
    }

    #[test]
    fn an_unreachable_target_says_why_and_cannot_be_moved_to() {
        let mut w = Workflow::new(Pose::identity());
        let v = view(0.0, true);
        w.handle(&cmd("1", "CALIBRATION"), &v);
        w.handle(
            &message(
                "CLB_1",
                Body::Transform(frames::igtl_from_pose(&Pose::identity())),
            ),
            &v,
        );
        w.handle(&cmd("2", "TARGETING"), &v);
        w.handle(
            &message(
                "TGT_2",
                Body::Position {
                    p: [0.0; 3],
                    q: [0.0, 0.0, 0.0, 1.0],
                },
            ),
            &v,
        );
        assert!(w.plan_request.take().is_some());
        w.plan_done("ct", Err("no feasible needle path".into()));
        let s = statuses(&mut w);
        assert_eq!(
            s.last().map(|s| (s.1, s.2.as_str())),
            Some((4, "planner=ct; no feasible needle path"))
        );
        w.handle(&cmd("3", "MOVE_TO_TARGET"), &v);
        assert!(
            statuses(&mut w)
                .last()
                .is_some_and(|s| s.2.contains("unreachable"))
        );
        assert_eq!(w.goal(), None);
    }

    #[test]
    fn a_ct_session_targets_in_its_placement_until_slicer_calibrates() {
        let placement = Pose::from_parts(
            nalgebra::Translation3::new(0.1, 0.0, -0.2),
            kinematics::Rotation3::from_axis_angle(&Vector3::y_axis(), 0.2),
        );
        let mut w = Workflow::with_frames(Frames::placed(Pose::identity(), placement, true));
        let v = view(0.0, true);
        w.handle(&cmd("1", "TARGETING"), &v);
        assert_eq!(w.phase(), Phase::Targeting, "no CALIBRATION needed");
        assert!(statuses(&mut w)[0].2.contains("CT frame from the nominal"));
        w.handle(
            &message(
                "TGT_1",
                Body::Position {
                    p: [10.0, 20.0, 30.0],
                    q: [0.0, 0.0, 0.0, 1.0],
                },
            ),
            &v,
        );
        let req = w.plan_request.take().expect("a planning request");
        let expect = placement * nalgebra::Point3::new(0.01, 0.02, 0.03);
        assert!((req - expect.coords).norm() < 1e-9);
        // Slicer's calibration replaces the placement.
        w.handle(&cmd("2", "CALIBRATION"), &v);
        w.handle(
            &message(
                "CLB_2",
                Body::Transform(frames::igtl_from_pose(&Pose::identity())),
            ),
            &v,
        );
        assert_eq!(w.frames().calibration_source(), "calibration");
        assert!(w.target().is_none(), "a new calibration drops the target");
    }

    #[test]
    fn emergency_stops_and_refuses_everything_but_start_up() {
        let mut w = Workflow::new(Pose::identity());
        let v = view(0.0, true);
        w.handle(&cmd("1", "MANUAL"), &v);
        assert!(w.device_allowed());
        w.handle(&cmd("2", "EMERGENCY"), &v);
        assert_eq!(w.keys, [KeyAction::Stop]);
        assert!(!w.device_allowed());
        assert_eq!(statuses(&mut w).last().map(|s| s.1), Some(3));
        w.handle(&cmd("3", "MANUAL"), &v);
        assert_eq!(w.phase(), Phase::Emergency);
        assert_eq!(statuses(&mut w).last().map(|s| s.1), Some(3));
        w.keys.clear();
        w.handle(&cmd("4", "START_UP"), &v);
        assert_eq!(w.keys, [KeyAction::Arm]);
        assert_eq!(w.phase(), Phase::StartUp);
    }
}
