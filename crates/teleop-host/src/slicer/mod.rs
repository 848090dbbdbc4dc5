//! 3D Slicer over OpenIGTLink: the server of `--igtl`, the ProstateBRP-style workflow
//! ([`workflow`]) and the pose stream, as a [`Driver`] around the session's own input.
//!
//! [`SlicerDriver`] is what the loop polls. Each cycle it takes the messages the server
//! thread ([`igtl::Server`]) decoded (never waiting: bounded queues), runs them through
//! the [`Workflow`], and turns its decisions into the loop's ordinary inputs: key actions
//! (arm, stop) for the input guard and a joint-space goal for the collision-gated joint
//! move. The session's own input (SpaceMouse, keyboard, script, the demo's operator)
//! drives before any command and in `MANUAL`; in the other phases its motion and
//! insertion are withheld (its stop, arm and disarm keys always pass). Nothing from Slicer
//! reaches the board except through `HostCycle::step`: the guard, the law with its
//! insertion lock, the gate and the mirror check apply as for the SpaceMouse.
//!
//! Stream: every [`SlicerOptions::stream_period_s`] (50 Hz) the needle tip (frame 8) as
//! TRANSFORM `NeedleTip` and the needle base (frame 6, the needle guide, which q7 does not
//! move) as TRANSFORM `NeedleBase`, from the measured joints (the commanded ones before
//! the first board status), in the CT frame once calibrated; and the robot state as
//! STATUS `ROBOT` when it changes and every [`SlicerOptions::status_period_s`]. The
//! timestamps are the wall-clock instant the loop handed the message over.

pub mod frames;
pub mod image;
pub mod planner;
pub mod workflow;

use crate::cycle::{Driver, View};
use crate::input::{InputError, InputEvent, InputReading, KeyAction};
use igtl::{
    Body, DeviceName, Event, Message, Server, ServerOptions, StatusCode, Target, Timestamp,
};
use kinematics::{JointVector, RobotModel, fk_frame6, fk_tip};
pub use planner::{Planned, Planner};
use protocol::{FaultCode, State};
use std::sync::mpsc::{Receiver, TryRecvError};
use teleop_core::teleop::Constraint;
pub use workflow::{Phase, Targeted, Workflow};

/// The OpenIGTLink port by convention, on loopback.
pub const DEFAULT_ADDRESS: &str = "127.0.0.1:18944";

/// Shortest period (s) of the `ROBOT` status sent because the binding constraint changed.
const CONSTRAINT_PERIOD_S: f64 = 0.1;

/// Messages taken from the server per cycle (the rest wait for the next cycles).
const MESSAGES_PER_CYCLE: usize = 32;

/// Settings of the Slicer connection.
#[derive(Clone, Debug)]
pub struct SlicerOptions {
    /// Address to listen on.
    pub address: String,
    /// Period of the pose stream (s).
    pub stream_period_s: f64,
    /// Period of the `ROBOT` status when nothing changes (s).
    pub status_period_s: f64,
    /// The server's queues and limits.
    pub server: ServerOptions,
}

impl SlicerOptions {
    /// The defaults at `address` (50 Hz stream, status every 0.5 s).
    pub fn new(address: &str) -> Self {
        Self {
            address: address.to_string(),
            stream_period_s: 0.02,
            status_period_s: 0.5,
            server: ServerOptions::default(),
        }
    }
}

/// What the Slicer connection counted over a session.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SlicerStats {
    /// Messages taken from clients.
    pub received: u64,
    /// The server's counters.
    pub server: igtl::Stats,
}

/// The session's input with Slicer's workflow around it (see the module documentation).
pub struct SlicerDriver<'a> {
    inner: &'a mut dyn Driver,
    server: Server,
    workflow: Workflow,
    model: RobotModel,
    planner: Planner,
    opts: SlicerOptions,
    planning: Option<Receiver<Result<Planned, String>>>,
    image: Result<Message, String>,
    last_stream: f64,
    last_status: f64,
    last_state: Option<(Phase, bool, Option<State>, FaultCode)>,
    last_constraint: Constraint,
    received: u64,
}

fn now_stamp() -> Timestamp {
    Timestamp::from_nanos(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0),
    )
}

impl<'a> SlicerDriver<'a> {
    /// Starts the server at `opts.address` around `inner`; TARGETING plans with
    /// `planner` (on a CT session its placement of the scan is the CT frame until
    /// Slicer sends a calibration).
    pub fn start(
        inner: &'a mut dyn Driver,
        planner: Planner,
        model: RobotModel,
        opts: SlicerOptions,
    ) -> std::io::Result<Self> {
        let image = match planner.scan() {
            Some(p) => image::volume_message(&p.volume),
            None => Err("the session's patient is not a scan".into()),
        };
        let mut so = opts.server.clone();
        if let Ok(m) = &image {
            // A client may hold the whole scan unsent besides its stream.
            so.max_pending_bytes += image::wire_size(m);
        }
        let server = Server::start(opts.address.as_str(), so)?;
        let base = *planner.scene().base_pose();
        let frames = match planner.ct_placement() {
            Some((robot_from_ct, nominal)) => frames::Frames::placed(base, robot_from_ct, nominal),
            None => frames::Frames::new(base),
        };
        Ok(Self {
            inner,
            server,
            workflow: Workflow::with_frames(frames),
            model,
            planner,
            opts,
            planning: None,
            image,
            last_stream: f64::NEG_INFINITY,
            last_status: f64::NEG_INFINITY,
            last_state: None,
            last_constraint: Constraint::None,
            received: 0,
        })
    }

    /// The address the server listens on.
    pub fn local_addr(&self) -> std::net::SocketAddr {
        self.server.local_addr()
    }

    /// The workflow.
    pub fn workflow(&self) -> &Workflow {
        &self.workflow
    }

    /// The counters.
    pub fn stats(&self) -> SlicerStats {
        SlicerStats {
            received: self.received,
            server: self.server.stats(),
        }
    }

    fn send(&self, mut m: Message, stamp: Timestamp) {
        m.timestamp = stamp;
        self.server.send(Target::All, m);
    }

    /// Answers a GET_IMAGE for `device` (the scan's name or empty) to client `to`: the
    /// scan (its voxels are shared, not copied), or a STATUS saying why not.
    fn answer_image(&self, to: igtl::ClientId, device: &DeviceName) {
        let name = device.as_str();
        let mut m = match &self.image {
            Ok(img) if name.is_empty() || name == image::IMAGE_DEVICE => img.clone(),
            Ok(_) => Message {
                device: DeviceName::new(&name),
                timestamp: Timestamp::default(),
                body: Body::status(
                    StatusCode::NotFound,
                    "NO_IMAGE",
                    format!("no image {name:?}: the scan is {:?}", image::IMAGE_DEVICE),
                ),
            },
            Err(why) => Message {
                device: DeviceName::new(&name),
                timestamp: Timestamp::default(),
                body: Body::status(StatusCode::NotFound, "NO_IMAGE", why.clone()),
            },
        };
        m.timestamp = now_stamp();
        self.server.send(Target::Client(to), m);
    }

    fn plan(&mut self) {
        let name = self.planner.name();
        if let Some(rx) = &self.planning {
            match rx.try_recv() {
                Ok(r) => {
                    self.workflow.plan_done(name, r);
                    self.planning = None;
                }
                Err(TryRecvError::Empty) => {}
                Err(TryRecvError::Disconnected) => {
                    self.workflow
                        .plan_done(name, Err("the planner failed".into()));
                    self.planning = None;
                }
            }
        }
        if let Some(target) = self.workflow.plan_request.take() {
            let (tx, rx) = std::sync::mpsc::sync_channel(1);
            let (planner, model) = (self.planner.clone(), self.model);
            let spawned = std::thread::Builder::new()
                .name("slicer-planner".into())
                .spawn(move || {
                    let _ = tx.send(planner.plan(&model, &target));
                });
            match spawned {
                Ok(_) => self.planning = Some(rx),
                Err(e) => self
                    .workflow
                    .plan_done(name, Err(format!("could not start the planner: {e}"))),
            }
        }
    }

    fn robot_status(&self, v: &View) -> Message {
        let phase = self.workflow.phase();
        let board = v.board.map(|s| s.state);
        let fault = v.board.map(|s| s.fault).unwrap_or(FaultCode::None);
        let code = if board == Some(State::Fault) {
            StatusCode::HardwareFailure
        } else if phase == Phase::Emergency {
            StatusCode::Panic
        } else if !v.armed {
            StatusCode::NotReady
        } else if phase == Phase::Manual {
            StatusCode::ManualMode
        } else {
            StatusCode::Ok
        };
        Message {
            device: DeviceName::new("ROBOT"),
            timestamp: Timestamp::default(),
            body: Body::status(
                code,
                phase.name(),
                format!(
                    "phase={}; armed={}; board={}; fault={fault:?}; frame={}; ct_from={}; planner={}; motion={:?}; constraint={}",
                    phase.name(),
                    v.armed,
                    board
                        .map(|b| format!("{b:?}"))
                        .unwrap_or_else(|| "unknown".into()),
                    self.workflow.frames().streamed_frame(),
                    self.workflow.frames().calibration_source(),
                    self.planner.name(),
                    v.status,
                    v.constraint.display(self.planner.scene()),
                ),
            ),
        }
    }

    fn stream(&mut self, v: &View, stamp: Timestamp) {
        if v.t - self.last_stream >= self.opts.stream_period_s - 1e-9 {
            self.last_stream = v.t;
            let q = v.q_meas.unwrap_or(v.q_cmd);
            let f = self.workflow.frames();
            for (name, pose) in [
                ("NeedleTip", fk_tip(&self.model, &q)),
                ("NeedleBase", fk_frame6(&self.model, &q)),
            ] {
                let m = Message {
                    device: DeviceName::new(name),
                    timestamp: stamp,
                    body: Body::Transform(frames::igtl_from_pose(&f.streamed(&pose))),
                };
                self.server.send(Target::All, m);
            }
        }
        let state = (
            self.workflow.phase(),
            v.armed,
            v.board.map(|s| s.state),
            v.board.map(|s| s.fault).unwrap_or(FaultCode::None),
        );
        // A new binding constraint is told too, at most every CONSTRAINT_PERIOD_S.
        let constraint =
            v.constraint != self.last_constraint && v.t - self.last_status >= CONSTRAINT_PERIOD_S;
        if self.last_state != Some(state)
            || constraint
            || v.t - self.last_status >= self.opts.status_period_s
        {
            self.last_state = Some(state);
            self.last_constraint = v.constraint;
            self.last_status = v.t;
            self.send(self.robot_status(v), stamp);
        }
    }
}

fn withheld(e: &InputEvent) -> bool {
    matches!(
        e,
        InputEvent::KeyDown(KeyAction::Insert | KeyAction::Retract)
            | InputEvent::KeyUp(KeyAction::Insert | KeyAction::Retract)
    )
}

impl Driver for SlicerDriver<'_> {
    fn poll(
        &mut self,
        view: &View,
        events: &mut Vec<InputEvent>,
    ) -> Result<InputReading, InputError> {
        for _ in 0..MESSAGES_PER_CYCLE {
            match self.server.try_recv() {
                Some(Event::Message(id, m)) => {
                    self.received += 1;
                    if m.body == Body::GetImage {
                        self.answer_image(id, &m.device);
                    } else {
                        self.workflow.handle(&m, view);
                    }
                }
                // A new client gets the robot state at once.
                Some(Event::Connected(..)) => self.last_state = None,
                Some(Event::Dropped(..)) => {}
                None => break,
            }
        }
        self.plan();
        let divergence = view.q_meas.map(|m| {
            (fk_tip(&self.model, &view.q_cmd).translation.vector
                - fk_tip(&self.model, &m).translation.vector)
                .norm()
        });
        self.workflow.tick(view, divergence);
        let start = events.len();
        let mut reading = self.inner.poll(view, events)?;
        if !self.workflow.device_allowed() {
            reading.axes = [0.0; 6];
            let mut k = start;
            while k < events.len() {
                if withheld(&events[k]) {
                    events.remove(k);
                    continue;
                }
                if let InputEvent::Motion { axes, .. } = &mut events[k] {
                    *axes = [0.0; 6];
                }
                k += 1;
            }
        }
        for k in self.workflow.keys.drain(..) {
            events.push(InputEvent::KeyDown(k));
            events.push(InputEvent::KeyUp(k));
        }
        let stamp = now_stamp();
        for m in std::mem::take(&mut self.workflow.replies) {
            self.send(m, stamp);
        }
        if std::mem::take(&mut self.workflow.send_image)
            && let Ok(img) = &self.image
        {
            self.send(img.clone(), stamp);
        }
        self.stream(view, stamp);
        Ok(reading)
    }

    fn finished(&self, view: &View) -> bool {
        self.inner.finished(view)
    }

    fn name(&self) -> String {
        format!("{} + 3D Slicer (OpenIGTLink)", self.inner.name())
    }

    fn joint_goal(&mut self, view: &View) -> Option<JointVector> {
        match self.workflow.goal() {
            Some(g) => Some(g),
            None if self.workflow.device_allowed() => self.inner.joint_goal(view),
            None => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use collision::PatientConfig;
    use collision::scene::{Scene, SceneConfig};
    use std::io::{Read, Write};
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    /// An operator who pushes the puck, inserts and has a joint goal every cycle.
    struct Pushy;

    impl Driver for Pushy {
        fn poll(&mut self, v: &View, ev: &mut Vec<InputEvent>) -> Result<InputReading, InputError> {
            ev.push(InputEvent::Motion {
                axes: [0.5; 6],
                period_ms: Some(3),
            });
            ev.push(InputEvent::KeyDown(KeyAction::Insert));
            ev.push(InputEvent::KeyDown(KeyAction::Deadman));
            Ok(InputReading {
                axes: [0.5; 6],
                buttons: 0,
                t: v.t,
                connected: true,
            })
        }
        fn finished(&self, _: &View) -> bool {
            false
        }
        fn name(&self) -> String {
            "pushy".into()
        }
        fn joint_goal(&mut self, _: &View) -> Option<JointVector> {
            Some(JointVector::repeat(0.01))
        }
    }

    fn view(t: f64) -> View {
        View::at_rest(t, JointVector::zeros(), true, 0.5)
    }

    #[test]
    fn slicer_commands_become_loop_inputs_and_withhold_the_operators_motion() {
        let cfg = SceneConfig {
            patient: PatientConfig::None,
            ..SceneConfig::default()
        };
        let scene = Arc::new(Scene::new(&cfg).expect("scene"));
        let model = RobotModel::new(kinematics::ModelParams::default()).expect("model");
        let mut inner = Pushy;
        let mut d = SlicerDriver::start(
            &mut inner,
            Planner::phantom(scene),
            model,
            SlicerOptions::new("127.0.0.1:0"),
        )
        .expect("server");
        // Before any command the operator drives.
        let mut ev = Vec::new();
        let r = d.poll(&view(0.0), &mut ev).expect("poll");
        assert_eq!(r.axes, [0.5; 6]);
        assert!(ev.contains(&InputEvent::KeyDown(KeyAction::Insert)));
        assert_eq!(d.joint_goal(&view(0.0)), Some(JointVector::repeat(0.01)));
        // Slicer sends EMERGENCY.
        let mut c = std::net::TcpStream::connect(d.local_addr()).expect("connect");
        let mut b = Vec::new();
        igtl::codec::encode(
            &Message {
                device: DeviceName::new("CMD_1"),
                timestamp: Timestamp::default(),
                body: Body::string("EMERGENCY"),
            },
            &mut b,
        );
        // A phantom session has no scan to send.
        igtl::codec::encode(
            &Message {
                device: DeviceName::new("CT"),
                timestamp: Timestamp::default(),
                body: Body::GetImage,
            },
            &mut b,
        );
        c.write_all(&b).expect("send");
        let until = Instant::now() + Duration::from_secs(10);
        let mut k = 1;
        let mut injected = Vec::new();
        while d.workflow().phase() != Phase::Emergency {
            assert!(Instant::now() < until, "the command never arrived");
            std::thread::sleep(Duration::from_millis(2));
            injected.clear();
            d.poll(&view(k as f64 * 0.0025), &mut injected)
                .expect("poll");
            k += 1;
        }
        // The stop key went to the guard in that cycle.
        assert!(injected.contains(&InputEvent::KeyDown(KeyAction::Stop)));
        // From now on the operator's motion, insertion and joint goal are withheld; the
        // deadman and stop keys pass.
        let mut ev = Vec::new();
        let r = d.poll(&view(1.0), &mut ev).expect("poll");
        assert_eq!(r.axes, [0.0; 6]);
        assert!(
            ev.iter()
                .all(|e| !matches!(e, InputEvent::KeyDown(KeyAction::Insert)))
        );
        assert!(ev.contains(&InputEvent::Motion {
            axes: [0.0; 6],
            period_ms: Some(3)
        }));
        assert!(ev.contains(&InputEvent::KeyDown(KeyAction::Deadman)));
        assert_eq!(d.joint_goal(&view(1.0)), None);
        // Slicer got the acknowledgement, the STATUS and the stream.
        c.set_read_timeout(Some(Duration::from_secs(10)))
            .expect("timeout");
        let mut got = Vec::new();
        let mut buf = Vec::new();
        let mut tmp = [0u8; 4096];
        let until = Instant::now() + Duration::from_secs(10);
        while !(got.contains(&"ACK_1".to_string())
            && got.contains(&"EMERGENCY".to_string())
            && got.contains(&"NeedleTip".to_string())
            && got.contains(&"CT".to_string()))
        {
            assert!(Instant::now() < until, "got only {got:?}");
            d.poll(&view(k as f64 * 0.0025), &mut Vec::new())
                .expect("poll");
            k += 1;
            c.set_nonblocking(true).expect("nonblocking");
            if let Ok(n) = c.read(&mut tmp) {
                buf.extend_from_slice(&tmp[..n]);
            }
            let mut pos = 0;
            while let Ok(Some((m, used))) = igtl::codec::decode(&buf[pos..]) {
                pos += used;
                if m.device.as_str() == "CT" {
                    assert!(
                        matches!(&m.body, Body::Status { code: 4, message, .. } if message.contains("not a scan")),
                        "{m:?}"
                    );
                }
                got.push(m.device.as_str().into_owned());
            }
            buf.drain(..pos);
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}
