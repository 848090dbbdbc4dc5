//! One host cycle as a pure step: the link/arming state machine, input, the loop law, the
//! setpoint and the mirror check, with no thread, no clock and no I/O of its own.
//!
//! [`HostCycle::step`] takes the session time and the instant of this cycle (both
//! injected by the caller, like the board's `Controller::step`), the link snapshot and the
//! input driver. It returns a [`CycleRecord`] (fixed size, `Copy`: what the recorder and
//! the status line need, and which [`Branch`] ran) and leaves the link commands and the
//! rare notes (log lines, faults, input events) in an [`Outbox`] whose buffers are reused
//! from cycle to cycle. `session::run` keeps only the deadlines, the overrun count and the
//! hand-off to the link and the recorder thread.

use crate::input::{InputEvent, InputGuard, InputReading, InputSource, KeyAction};
use crate::link::{LatencyHistogram, LinkCommand, LinkEvent, LinkState};
use kinematics::{JointVector, RobotModel, fk_tip, mixing};
use protocol::{FaultCode, State, Status};
use std::time::Instant;
use teleop_core::gate::SceneGate;
use teleop_core::teleop::{
    Constraint, ContactPair, CycleInput, CycleOutput, MotionStatus, Teleop, TeleopParams,
};

/// Where the board is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// The real daemon with its mock FPGA plant, in this process.
    Sim,
    /// A real board at an address.
    Robot,
    /// A real board, with the simulation following the measured joints and flagging
    /// divergence between command and measurement.
    Mirror,
}

impl Mode {
    /// `sim`, `robot` or `mirror`.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Sim => "sim",
            Mode::Robot => "robot",
            Mode::Mirror => "mirror",
        }
    }
}

/// What the loop shows an input driver (a scripted operator looks at it; devices ignore it).
#[derive(Clone, Debug)]
pub struct View {
    /// Session time (s).
    pub t: f64,
    /// Commanded configuration.
    pub q_cmd: JointVector,
    /// Measured configuration (from the board's encoders), once known.
    pub q_meas: Option<JointVector>,
    /// Whether the board is armed and the loop commanding.
    pub armed: bool,
    /// Status of the last cycle.
    pub status: MotionStatus,
    /// The constraint that bound the last cycle's motion.
    pub constraint: Constraint,
    /// Depth of the needle below the skin (m) at the commanded configuration.
    pub depth: Option<f64>,
    /// Current gamma.
    pub gamma: f64,
    /// The last board status (state, fault), once one arrived.
    pub board: Option<Status>,
}

impl View {
    /// The view of a loop at rest at `q` (commanded and measured there, idle, not in the
    /// tissue, no board status yet): what a driver sees before anything moved, e.g. to
    /// try a driver outside a session.
    pub fn at_rest(t: f64, q: JointVector, armed: bool, gamma: f64) -> Self {
        View {
            t,
            q_cmd: q,
            q_meas: Some(q),
            armed,
            status: MotionStatus::Idle,
            constraint: Constraint::None,
            depth: None,
            gamma,
            board: None,
        }
    }
}

/// Something that produces input for the loop: a device or a scripted operator.
pub trait Driver {
    /// The reading of this cycle, pushing any events.
    fn poll(
        &mut self,
        view: &View,
        events: &mut Vec<InputEvent>,
    ) -> Result<InputReading, crate::input::InputError>;
    /// Whether the driver has nothing more to do (ends the session).
    fn finished(&self, view: &View) -> bool;
    /// A name for messages.
    fn name(&self) -> String;
    /// A configuration to move to in joint space before (or instead of) teleoperating
    /// (pre-positioning, like dVRK's `move_jp`). The loop moves the command toward it
    /// with [`Teleop::joint_move`], checking every step with the collision gate, and holds
    /// if a step would collide.
    fn joint_goal(&mut self, _view: &View) -> Option<JointVector> {
        None
    }
}

/// Several sources (a device and the keyboard, or a script) as one [`Driver`]: their
/// events are merged; the reading is the first source's.
pub struct MultiDriver {
    sources: Vec<Box<dyn InputSource>>,
    end: Option<f64>,
}

impl MultiDriver {
    /// Merges `sources`; with `end`, the session stops at that time.
    pub fn new(sources: Vec<Box<dyn InputSource>>, end: Option<f64>) -> Self {
        Self { sources, end }
    }
}

impl Driver for MultiDriver {
    fn poll(
        &mut self,
        view: &View,
        events: &mut Vec<InputEvent>,
    ) -> Result<InputReading, crate::input::InputError> {
        let mut first = None;
        for s in &mut self.sources {
            let r = s.poll(view.t, events)?;
            first.get_or_insert(r);
        }
        Ok(first.unwrap_or(InputReading {
            connected: true,
            t: view.t,
            ..InputReading::default()
        }))
    }
    fn finished(&self, view: &View) -> bool {
        self.end.is_some_and(|e| view.t >= e)
    }
    fn name(&self) -> String {
        self.sources
            .iter()
            .map(|s| s.name().to_string())
            .collect::<Vec<_>>()
            .join(" + ")
    }
}

/// The arming state of the loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arming {
    /// Not commanding; the command follows the measured configuration.
    Disarmed,
    /// An arm request is on its way to the board, or the board acknowledged it and the
    /// loop waits for the first status to start the command at the measurement.
    Requested,
    /// The board acknowledged the arm at `since`; the loop commands.
    Armed {
        /// When the acknowledgement was seen (only a board status sent after it can
        /// disarm the loop).
        since: Instant,
    },
}

impl Arming {
    /// Whether the loop commands the board.
    pub fn armed(self) -> bool {
        matches!(self, Arming::Armed { .. })
    }
}

/// Which branch of the cycle produced the command (recorded, so a replay runs the same).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Branch {
    /// Not armed: the command follows the measured configuration (the law ran with motion
    /// disabled).
    Follow,
    /// Armed: the teleoperation law ([`Teleop::cycle`]) ran on the guarded input.
    Teleop,
    /// Armed: a joint-space move of the driver ([`Teleop::joint_move`]) ran.
    JointMove,
}

impl Branch {
    /// `follow`, `teleop` or `joint_move`.
    pub fn name(self) -> &'static str {
        match self {
            Branch::Follow => "follow",
            Branch::Teleop => "teleop",
            Branch::JointMove => "joint_move",
        }
    }

    /// The branch of a [`Branch::name`].
    pub fn from_name(s: &str) -> Option<Self> {
        [Branch::Follow, Branch::Teleop, Branch::JointMove]
            .into_iter()
            .find(|b| b.name() == s)
    }
}

/// A fresh board status seen in a cycle, with the measured joints.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoardSample {
    /// The status as received.
    pub status: Status,
    /// Measured joints (from the encoder counts).
    pub q: JointVector,
    /// Number of fresh statuses seen so far, this one included.
    pub index: u64,
}

/// What one cycle did: fixed size, no heap, so the loop hands it to the recorder thread
/// without allocating.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CycleRecord {
    /// Cycle index since the session start.
    pub k: u64,
    /// Session time (s).
    pub t: f64,
    /// Whether the loop commanded the board in this cycle.
    pub armed: bool,
    /// Which branch produced the command.
    pub branch: Branch,
    /// The driver's reading.
    pub reading: InputReading,
    /// The guarded input given to the law.
    pub input: CycleInput,
    /// The law's output (the commanded configuration, status, clearance, target).
    pub out: CycleOutput,
    /// Where the board side re-started the command before the law ran, while armed (an
    /// arm acknowledged: the command continues from the measured configuration; a
    /// setpoint refused: from the board's target). A replay re-seeds there too; the
    /// board's status is not in the inputs.
    pub reseed: Option<JointVector>,
    /// A board status that arrived since the previous cycle.
    pub board: Option<BoardSample>,
    /// The last known board state.
    pub board_state: Option<State>,
    /// The newest link latency sample of this cycle (s).
    pub latency: Option<f64>,
    /// Tip divergence between command and measurement (m), when armed and measured.
    pub divergence: Option<f64>,
    /// Compute time of the cycle (us), filled in by the session runner.
    pub compute_us: f64,
    /// Overruns so far, filled in by the session runner.
    pub overruns: u64,
    /// Records the recorder thread did not get so far (queue full), filled in by the
    /// session runner.
    pub dropped: u64,
}

/// A rare, variable-size item of a cycle (on the recorder thread's second queue).
#[derive(Clone, Debug, PartialEq)]
pub enum Note {
    /// A message for the operator (`/log`, info).
    Log(String),
    /// A board fault (`/faults`, and an error line on `/log`).
    Fault {
        /// Machine-readable code.
        code: String,
        /// Why, for a person.
        reason: String,
    },
    /// An input event (`/input/event`).
    Event(InputEvent),
}

/// The outputs of a cycle besides its record; the caller drains them every cycle.
#[derive(Debug, Default)]
pub struct Outbox {
    /// Commands for the link thread, in order.
    pub commands: Vec<LinkCommand>,
    /// Notes for the recorder thread, in order.
    pub notes: Vec<Note>,
}

/// The resolved settings of the cycle.
#[derive(Clone, Debug)]
pub struct CycleSettings {
    /// The robot model (host side: mixing, FK, IK).
    pub model: RobotModel,
    /// Loop law tuning.
    pub teleop: TeleopParams,
    /// Mode.
    pub mode: Mode,
    /// Arm the board as soon as the link is up (scripted sessions).
    pub auto_arm: bool,
    /// Mirror mode: tip divergence (m) between command and measurement that is flagged.
    pub divergence_threshold: f64,
    /// Joint speed of [`Driver::joint_goal`] moves: per joint, m/s or rad/s.
    pub joint_speed: JointVector,
    /// The board's address (for messages).
    pub address: String,
}

/// What the cycles measured over a session.
#[derive(Clone, Debug, Default)]
pub struct CycleSummary {
    /// Smallest clearance of any commanded configuration while armed (m) and its pair.
    pub min_clearance: Option<(f64, Option<ContactPair>)>,
    /// Faults and refusals seen, in order.
    pub faults: Vec<String>,
    /// Link latency (setpoint sent -> the board's ack), fixed-size.
    pub latency: LatencyHistogram,
    /// Commands the link dropped because its queue was full.
    pub dropped_commands: u64,
    /// Largest divergence between commanded and measured tip (m), while armed.
    pub max_divergence: f64,
}

/// The host state of a session: arming, the loop law, the input guard, the collision
/// gate and the last board status.
pub struct HostCycle {
    settings: CycleSettings,
    teleop: Teleop,
    gate: SceneGate,
    guard: InputGuard,
    arming: Arming,
    q_meas: Option<JointVector>,
    last_status: Option<Status>,
    last_fault: FaultCode,
    status: MotionStatus,
    constraint: Constraint,
    depth: Option<f64>,
    seq: u64,
    statuses_seen: u64,
    events: Vec<InputEvent>,
    summary: CycleSummary,
    reseeded: Option<JointVector>,
    arm_acked: Option<Instant>,
}

fn measured_joints(model: &RobotModel, s: &Status) -> JointVector {
    joints_of(model, &s.position)
}

/// The joints of the first seven axes' motor counts.
fn joints_of(model: &RobotModel, counts: &[i64; protocol::N_AXES]) -> JointVector {
    let mut c = [0i64; 7];
    c.copy_from_slice(&counts[..7]);
    mixing::joints_from_counts(model, &c)
}

/// The joints of the board's target (its last accepted setpoint, the reference of the
/// next step it accepts).
fn target_joints(model: &RobotModel, s: &Status) -> JointVector {
    joints_of(model, &s.target)
}

/// The fault reason a person reads.
pub fn describe_fault(s: &Status) -> String {
    let axis = if s.fault_axis == 0xFF {
        String::new()
    } else {
        format!(" on axis {}", s.fault_axis)
    };
    format!(
        "board fault {:?}{axis} (value {:.3})",
        s.fault, s.fault_value
    )
}

impl HostCycle {
    /// A disarmed host at the zero configuration (re-seeded from the first measurement).
    pub fn new(settings: CycleSettings, gate: SceneGate, guard: InputGuard) -> Self {
        let teleop = Teleop::new(settings.model, settings.teleop, JointVector::zeros());
        Self {
            settings,
            teleop,
            gate,
            guard,
            arming: Arming::Disarmed,
            q_meas: None,
            last_status: None,
            last_fault: FaultCode::None,
            status: MotionStatus::Idle,
            constraint: Constraint::None,
            depth: None,
            seq: 0,
            statuses_seen: 0,
            events: Vec::new(),
            summary: CycleSummary::default(),
            reseeded: None,
            arm_acked: None,
        }
    }

    /// The arming state.
    pub fn arming(&self) -> Arming {
        self.arming
    }

    /// The collision gate.
    pub fn gate(&self) -> &SceneGate {
        &self.gate
    }

    /// The commanded configuration.
    pub fn q_cmd(&self) -> JointVector {
        *self.teleop.q()
    }

    /// The last measured configuration.
    pub fn q_meas(&self) -> Option<JointVector> {
        self.q_meas
    }

    /// The last board status.
    pub fn last_status(&self) -> Option<Status> {
        self.last_status
    }

    /// Candidates the collision gate refused in the loop's steps so far.
    pub fn gate_refusals(&self) -> u64 {
        self.teleop.gate_refusals()
    }

    /// What the cycles measured so far.
    pub fn summary(&self) -> &CycleSummary {
        &self.summary
    }

    /// Takes a late board status (after the session, while disarming).
    pub fn observe_status(&mut self, s: Status) {
        self.q_meas = Some(measured_joints(&self.settings.model, &s));
        self.last_status = Some(s);
    }

    /// The view an input driver sees at time `t`.
    pub fn view(&self, t: f64) -> View {
        View {
            t,
            q_cmd: *self.teleop.q(),
            q_meas: self.q_meas,
            armed: self.arming.armed(),
            status: self.status,
            constraint: self.constraint,
            depth: self.depth,
            gamma: self.guard.gamma(),
            board: self.last_status,
        }
    }

    fn disarm(&mut self) {
        self.arming = Arming::Disarmed;
        self.arm_acked = None;
    }

    /// Re-starts the command at the measured `q` on an event of the board (recorded in the
    /// cycle's [`CycleRecord::reseed`]).
    fn restart_from(&mut self, q: &JointVector) {
        self.teleop.reseed(q);
        self.reseeded = Some(*self.teleop.q());
    }

    /// The board side: link events, the arming state machine, the board status.
    fn board(&mut self, now: Instant, link: &LinkState, out: &mut Outbox) -> Option<BoardSample> {
        let model = self.settings.model;
        self.reseeded = None;
        for ev in &link.events {
            match ev {
                LinkEvent::Connected(role) => {
                    out.notes.push(Note::Log(format!(
                        "link: connected to {} as {role:?}",
                        self.settings.address
                    )));
                    if self.settings.auto_arm && self.arming == Arming::Disarmed {
                        out.commands.push(LinkCommand::Arm);
                        self.arming = Arming::Requested;
                    }
                }
                LinkEvent::Disconnected(why) => {
                    if self.arming.armed() {
                        self.summary.faults.push(format!("link lost: {why}"));
                    }
                    self.disarm();
                    out.notes.push(Note::Log(format!("link: {why}")));
                }
                LinkEvent::Done(LinkCommand::Arm) => {
                    // Completed below, at the measurement (the first status if none
                    // arrived yet: a queued arm is acknowledged before any status).
                    self.arm_acked = Some(now);
                    out.notes.push(Note::Log("board armed".into()));
                }
                LinkEvent::Done(LinkCommand::Disarm) => {
                    self.disarm();
                    out.notes.push(Note::Log("board disarmed".into()));
                }
                LinkEvent::Done(_) => {}
                LinkEvent::Refused(cmd, why) => {
                    let m = format!("board refused {cmd}: {why}");
                    self.summary.faults.push(m.clone());
                    out.notes.push(Note::Log(m));
                    if matches!(cmd, LinkCommand::Arm) && self.arming == Arming::Requested {
                        self.arming = Arming::Disarmed;
                    }
                }
                LinkEvent::SetpointRefused { seq, reason } => {
                    let m = format!("{reason} (setpoint {seq})");
                    self.summary.faults.push(m.clone());
                    out.notes.push(Note::Log(m));
                    // The board holds its last accepted setpoint (a step or joint limit
                    // refusal) and measures the next step from it: continue from the
                    // board's target, so the next setpoints start there instead of
                    // stepping on from the refused one. Not from the measured position:
                    // in motion the robot lags its target, and a restart there would be
                    // a step back the board refuses again, cycle after cycle.
                    if self.arming.armed()
                        && let Some(qr) = link
                            .status
                            .as_ref()
                            .or(self.last_status.as_ref())
                            .map(|s| target_joints(&model, s))
                            .or(self.q_meas)
                    {
                        self.restart_from(&qr);
                    }
                }
            }
        }
        // The command starts where the board measures the robot, never at a configuration
        // no status confirmed: until one arrives the loop stays disarmed.
        if let (Some(since), Some(s)) = (self.arm_acked, &link.status) {
            self.restart_from(&measured_joints(&model, s));
            self.arming = Arming::Armed { since };
            self.arm_acked = None;
        }
        for &l in &link.latencies {
            self.summary.latency.record(l);
        }
        self.summary.dropped_commands = link.dropped_commands;
        let mut sample = None;
        if let Some(s) = link.status {
            let fresh = self.last_status.map(|o| o.board_time_ns) != Some(s.board_time_ns);
            let qm = measured_joints(&model, &s);
            self.q_meas = Some(qm);
            if s.state == State::Fault && s.fault != self.last_fault {
                let why = describe_fault(&s);
                self.summary.faults.push(why.clone());
                out.notes.push(Note::Log(why.clone()));
                out.notes.push(Note::Fault {
                    code: format!("{:?}", s.fault),
                    reason: why,
                });
            }
            self.last_fault = s.fault;
            // Only a status sent after the arm was acknowledged can disarm the loop.
            if let (Arming::Armed { since }, Some(at)) = (self.arming, link.status_at)
                && at > since
                && !matches!(s.state, State::Enabled | State::Active)
            {
                self.disarm();
            }
            if fresh {
                self.statuses_seen += 1;
                sample = Some(BoardSample {
                    status: s,
                    q: qm,
                    index: self.statuses_seen,
                });
            }
            self.last_status = Some(s);
        }
        if !self.arming.armed()
            && let Some(qm) = self.q_meas
        {
            // Follow the measurement while not commanding, so arming never jumps.
            self.teleop.reseed(&qm);
        }
        sample
    }

    /// One cycle at session time `t` (s) and instant `now`, on the link snapshot `link`,
    /// with input from `driver`. Commands and notes go to `out` (appended).
    pub fn step(
        &mut self,
        t: f64,
        now: Instant,
        link: &LinkState,
        driver: &mut dyn Driver,
        out: &mut Outbox,
    ) -> CycleRecord {
        let board = self.board(now, link, out);
        // --- Input ----------------------------------------------------------------
        let view = self.view(t);
        self.events.clear();
        let reading = match driver.poll(&view, &mut self.events) {
            Ok(r) => r,
            Err(e) => {
                out.notes.push(Note::Log(format!("input: {e}")));
                self.events.push(InputEvent::Disconnected {
                    reason: e.to_string(),
                });
                InputReading {
                    connected: false,
                    ..InputReading::default()
                }
            }
        };
        let g = self.guard.update(t, &reading, &self.events);
        out.notes
            .extend(self.events.iter().cloned().map(Note::Event));
        out.notes.extend(g.messages.into_iter().map(Note::Log));
        let mut insert_steps = 0;
        for a in &g.actions {
            match a {
                KeyAction::Arm => {
                    if self.last_status.is_some_and(|s| s.state == State::Fault) {
                        out.commands.push(LinkCommand::ResetFault);
                    }
                    out.commands.push(LinkCommand::Arm);
                    if !self.arming.armed() {
                        self.arming = Arming::Requested;
                    }
                }
                KeyAction::Disarm | KeyAction::Stop => {
                    out.commands.push(LinkCommand::Disarm);
                    self.disarm();
                }
                KeyAction::Insert => insert_steps += 1,
                KeyAction::Retract => insert_steps -= 1,
                _ => {}
            }
        }
        // --- The loop -------------------------------------------------------------
        let armed = self.arming.armed();
        let input = CycleInput {
            twist: g.twist,
            gamma: g.gamma,
            insert_steps,
            enabled: armed && g.inhibit.is_none(),
        };
        let goal = if armed {
            driver.joint_goal(&view)
        } else {
            None
        };
        let (branch, cyc) = match goal {
            Some(goal) => {
                let c = self
                    .teleop
                    .joint_move(&goal, &self.settings.joint_speed, &mut self.gate);
                if c.clearance.collides {
                    out.notes.push(Note::Log(format!(
                        "joint move held: {} would collide",
                        self.gate.pair_name(c.clearance.pair)
                    )));
                }
                (Branch::JointMove, c)
            }
            None => (
                if armed {
                    Branch::Teleop
                } else {
                    Branch::Follow
                },
                self.teleop.cycle(&input, &mut self.gate),
            ),
        };
        self.status = cyc.status;
        self.constraint = cyc.constraint;
        self.depth = cyc.clearance.needle_depth;
        let mut divergence = None;
        if armed {
            self.send_setpoint(&cyc.q, out);
            let c = cyc.clearance;
            if self
                .summary
                .min_clearance
                .is_none_or(|(d, _)| c.distance < d)
            {
                self.summary.min_clearance = Some((c.distance, c.pair));
            }
            if let Some(qm) = self.q_meas {
                let model = &self.settings.model;
                let d = (fk_tip(model, &cyc.q).translation.vector
                    - fk_tip(model, &qm).translation.vector)
                    .norm();
                if self.settings.mode == Mode::Mirror
                    && d > self.settings.divergence_threshold
                    && d > self.summary.max_divergence
                {
                    out.notes.push(Note::Log(format!(
                        "mirror: measured tip diverges from the command by {:.2} mm",
                        d * 1e3
                    )));
                }
                self.summary.max_divergence = self.summary.max_divergence.max(d);
                divergence = Some(d);
            }
        }
        CycleRecord {
            k: 0,
            t,
            armed,
            branch,
            reading,
            input,
            out: cyc,
            reseed: if armed { self.reseeded } else { None },
            board,
            board_state: self.last_status.map(|s| s.state),
            latency: link.latencies.last().copied(),
            divergence,
            compute_us: 0.0,
            overruns: 0,
            dropped: 0,
        }
    }

    fn send_setpoint(&mut self, q: &JointVector, out: &mut Outbox) {
        match mixing::counts_from_joints(&self.settings.model, q) {
            Ok(c) => {
                let mut counts = [0i64; protocol::N_AXES];
                counts[..7].copy_from_slice(&c);
                if let Some(s) = &self.last_status {
                    counts[7] = s.position[7];
                }
                self.seq += 1;
                out.commands.push(LinkCommand::Setpoints {
                    seq: self.seq,
                    counts,
                });
            }
            Err(e) => out.notes.push(Note::Log(format!("setpoint not sent: {e}"))),
        }
    }

    /// Whether the driver is done (at the end of a cycle at time `t`).
    pub fn finished(&self, t: f64, driver: &dyn Driver) -> bool {
        driver.finished(&self.view(t))
    }
}

#[cfg(test)]
mod tests;
