//! A teleoperation session: input -> guard -> 400 Hz loop -> collision gate -> link ->
//! board, recorded to MCAP.
//!
//! The loop runs on the calling thread with absolute deadlines (`t_k = t_0 + k dt`); the
//! network lives on the link thread ([`crate::link`]). Until the board reports that it is
//! armed, the loop follows the measured configuration, and on every (re-)arm it re-seeds
//! from the measured configuration, so the robot never jumps. A board fault disarms the
//! loop and is shown with its reason; arming again (the `arm` key) resets the fault first.

use crate::gate::SceneGate;
use crate::input::{InputEvent, InputGuard, InputReading, InputSource, KeyAction};
use crate::link::{Link, LinkCommand, LinkEvent, LinkOptions};
use crate::recording::{
    CollisionDistances, DistancePair, Fault, FoxPose, LogLevel, LoopTiming, Recorder,
    RecorderOptions, SessionInfo, Stream, TeleopCycle, Time,
};
use crate::teleop::{CycleInput, Gate, MotionStatus, Teleop, TeleopParams};
use kinematics::{JointVector, RobotModel, fk_tip, mixing};
use protocol::{FaultCode, State, Status};
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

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
    /// Depth of the needle below the skin (m) at the commanded configuration.
    pub depth: Option<f64>,
    /// Current gamma.
    pub gamma: f64,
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
    /// (pre-positioning, like dVRK's `move_jp`). The session moves the command toward it
    /// at `joint_speed`, checking every step with the collision gate, and holds if a step
    /// would collide.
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

/// Settings of a session.
pub struct SessionOptions {
    /// The robot model (host side: mixing, FK, IK).
    pub model: RobotModel,
    /// Loop law tuning.
    pub teleop: TeleopParams,
    /// The collision gate.
    pub gate: SceneGate,
    /// Link settings (address and key).
    pub link: LinkOptions,
    /// Mode.
    pub mode: Mode,
    /// Recording file (None: no recording).
    pub record: Option<PathBuf>,
    /// Recorder options.
    pub recorder: RecorderOptions,
    /// Arm the board as soon as the link is up (scripted sessions).
    pub auto_arm: bool,
    /// Stop after this long (s).
    pub max_duration: f64,
    /// Print a status line to stderr.
    pub print_status: bool,
    /// Mirror mode: tip divergence (m) between command and measurement that is flagged.
    pub divergence_threshold: f64,
    /// Set to stop the session from another thread (Ctrl-C).
    pub stop: Arc<AtomicBool>,
    /// Joint speed of [`Driver::joint_goal`] moves: per joint, m/s or rad/s.
    pub joint_speed: JointVector,
}

/// What a session measured.
#[derive(Clone, Debug, Default)]
pub struct SessionReport {
    /// Session duration (s).
    pub duration: f64,
    /// Loop cycles run.
    pub cycles: u64,
    /// Cycles that started late by more than one period.
    pub overruns: u64,
    /// Mean compute time of a cycle (us).
    pub mean_compute_us: f64,
    /// Largest compute time of a cycle (us).
    pub max_compute_us: f64,
    /// Smallest clearance of any commanded configuration while armed (m) and its pair.
    pub min_clearance: (f64, String),
    /// Faults and refusals seen, in order.
    pub faults: Vec<String>,
    /// Last commanded configuration.
    pub q_cmd: JointVector,
    /// Last measured configuration.
    pub q_meas: Option<JointVector>,
    /// Link latency samples (s): setpoint handed to the link -> board status reports it.
    pub latencies: Vec<f64>,
    /// Largest divergence between commanded and measured tip (m), armed and settled.
    pub max_divergence: f64,
    /// The recording, if any.
    pub recording: Option<PathBuf>,
    /// Final board state.
    pub board_state: Option<State>,
    /// Final board fault.
    pub board_fault: Option<FaultCode>,
}

fn percentile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    s[((s.len() - 1) as f64 * p).round() as usize]
}

impl SessionReport {
    /// Median link latency (s).
    pub fn latency_p50(&self) -> f64 {
        percentile(&self.latencies, 0.5)
    }
    /// 99th-percentile link latency (s).
    pub fn latency_p99(&self) -> f64 {
        percentile(&self.latencies, 0.99)
    }
}

fn measured_joints(model: &RobotModel, s: &Status) -> JointVector {
    let mut c = [0i64; 7];
    c.copy_from_slice(&s.position[..7]);
    mixing::joints_from_counts(model, &c)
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

/// Runs a session until the driver finishes, `max_duration` passes or `stop` is set.
pub fn run(
    mut opts: SessionOptions,
    driver: &mut dyn Driver,
    guard: &mut InputGuard,
) -> Result<SessionReport, crate::recording::RecordError> {
    let model = opts.model;
    let p = opts.teleop;
    let dt = p.dt;
    let link = Link::start(opts.link.clone());
    let mut rec = match &opts.record {
        Some(path) => Some(Recorder::create(path, &opts.recorder)?),
        None => None,
    };
    let mut report = SessionReport {
        min_clearance: (f64::INFINITY, String::new()),
        recording: opts.record.clone(),
        ..SessionReport::default()
    };
    let mut teleop = Teleop::new(model, p, JointVector::zeros());
    let mut armed = false;
    let mut armed_at: Option<Instant> = None;
    let mut arm_requested = false;
    let mut q_meas: Option<JointVector> = None;
    let mut last_status: Option<Status> = None;
    let mut last_fault = FaultCode::None;
    let mut status = MotionStatus::Idle;
    let mut depth = None;
    let mut events = Vec::new();
    let mut seq: u64 = 0;
    let mut session_recorded = false;
    let t0 = Instant::now();
    let wall0 = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let ns = |t: f64| wall0 + (t * 1e9) as u64;
    let mut compute_sum = 0.0;
    let mut last_print = -1.0;
    let mut statuses_seen = 0u64;
    let mut k: u64 = 0;
    let mut messages: Vec<String> = Vec::new();
    loop {
        let deadline = t0 + Duration::from_secs_f64(k as f64 * dt);
        let now = Instant::now();
        if deadline > now {
            std::thread::sleep(deadline - now);
        } else if now - deadline > Duration::from_secs_f64(dt) {
            report.overruns += 1;
        }
        let start = Instant::now();
        let t = k as f64 * dt;
        // --- Board side -----------------------------------------------------------
        let ls = link.poll();
        for ev in &ls.events {
            match ev {
                LinkEvent::Connected(role) => {
                    messages.push(format!(
                        "link: connected to {} as {role:?}",
                        opts.link.address
                    ));
                    if opts.auto_arm && !arm_requested {
                        link.send(LinkCommand::Arm);
                        arm_requested = true;
                    }
                }
                LinkEvent::Disconnected(why) => {
                    if armed {
                        report.faults.push(format!("link lost: {why}"));
                    }
                    armed = false;
                    arm_requested = false;
                    messages.push(format!("link: {why}"));
                }
                LinkEvent::Done(LinkCommand::Arm) => {
                    if let Some(s) = &ls.status {
                        let qm = measured_joints(&model, s);
                        teleop.reseed(&qm);
                    }
                    armed = true;
                    armed_at = Some(Instant::now());
                    messages.push("board armed".into());
                }
                LinkEvent::Done(LinkCommand::Disarm) => {
                    armed = false;
                    messages.push("board disarmed".into());
                }
                LinkEvent::Done(_) => {}
                LinkEvent::Refused(cmd, why) => {
                    let m = match cmd {
                        LinkCommand::Setpoints { .. } => why.clone(),
                        other => format!("board refused {other:?}: {why}"),
                    };
                    report.faults.push(m.clone());
                    messages.push(m);
                    if matches!(cmd, LinkCommand::Arm) {
                        arm_requested = false;
                    }
                }
            }
        }
        report.latencies.extend_from_slice(&ls.latencies);
        if let Some(s) = ls.status {
            let fresh = last_status.map(|o| o.board_time_ns) != Some(s.board_time_ns);
            let qm = measured_joints(&model, &s);
            q_meas = Some(qm);
            if s.state == State::Fault && s.fault != last_fault {
                let why = describe_fault(&s);
                report.faults.push(why.clone());
                messages.push(why.clone());
                if let Some(r) = rec.as_mut() {
                    r.record_fault(
                        ns(t),
                        &Fault {
                            timestamp: Time::from_ns(ns(t)),
                            source: "board".into(),
                            code: format!("{:?}", s.fault),
                            reason: why,
                            latched: true,
                        },
                    )?;
                }
            }
            last_fault = s.fault;
            // Only a status sent after the arm was acknowledged can disarm the loop.
            let after_arm = matches!((armed_at, ls.status_at), (Some(a), Some(st)) if st > a);
            if after_arm && !matches!(s.state, State::Enabled | State::Active) {
                armed = false;
            }
            if fresh {
                statuses_seen += 1;
                if let Some(r) = rec.as_mut() {
                    let mut c = [0i64; 7];
                    c.copy_from_slice(&s.position[..7]);
                    r.record_joints(ns(t), Stream::Measured, &qm)?;
                    r.record_motor_counts(ns(t), Stream::Measured, &c)?;
                    if statuses_seen.is_multiple_of(10) {
                        r.record_board_status(ns(t), &board_status_json(&s))?;
                    }
                }
            }
            last_status = Some(s);
        }
        if !armed && let Some(qm) = q_meas {
            // Follow the measurement while not commanding, so arming never jumps.
            teleop.reseed(&qm);
        }
        // --- Input ----------------------------------------------------------------
        let view = View {
            t,
            q_cmd: *teleop.q(),
            q_meas,
            armed,
            status,
            depth,
            gamma: guard.gamma(),
        };
        events.clear();
        let reading = match driver.poll(&view, &mut events) {
            Ok(r) => r,
            Err(e) => {
                messages.push(format!("input: {e}"));
                events.push(InputEvent::Disconnected {
                    reason: e.to_string(),
                });
                InputReading {
                    connected: false,
                    ..InputReading::default()
                }
            }
        };
        let out = guard.update(t, &reading, &events);
        messages.extend(out.messages.iter().cloned());
        let mut insert_steps = 0;
        for a in &out.actions {
            match a {
                KeyAction::Arm => {
                    if last_status.is_some_and(|s| s.state == State::Fault) {
                        link.send(LinkCommand::ResetFault);
                    }
                    link.send(LinkCommand::Arm);
                    arm_requested = true;
                }
                KeyAction::Disarm | KeyAction::Stop => {
                    link.send(LinkCommand::Disarm);
                    armed = false;
                }
                KeyAction::Insert => insert_steps += 1,
                KeyAction::Retract => insert_steps -= 1,
                _ => {}
            }
        }
        // --- The loop -------------------------------------------------------------
        let cin = CycleInput {
            twist: out.twist,
            gamma: out.gamma,
            insert_steps,
            enabled: armed && out.inhibit.is_none(),
        };
        let goal = if armed {
            driver.joint_goal(&view)
        } else {
            None
        };
        let cyc = match goal {
            Some(g) => {
                let here = *teleop.q();
                let step = JointVector::from_fn(|i, _| {
                    (g[i] - here[i]).clamp(-opts.joint_speed[i] * dt, opts.joint_speed[i] * dt)
                });
                let next = model.clamp(&(here + step));
                let c = opts.gate.clearance(&next);
                let q = if c.collides { here } else { next };
                if c.collides {
                    messages.push(format!("joint move held: {} would collide", c.pair));
                }
                teleop.reseed(&q);
                crate::teleop::CycleOutput {
                    q,
                    status: if c.collides {
                        MotionStatus::HaltForCollision
                    } else {
                        MotionStatus::Following
                    },
                    scale: 1.0,
                    clearance: c,
                    condition: crate::teleop::condition_number(&model, &q),
                    target: *teleop.target(),
                }
            }
            None => teleop.cycle(&cin, &mut opts.gate),
        };
        status = cyc.status;
        depth = cyc.clearance.needle_depth;
        if armed {
            match mixing::counts_from_joints(&model, &cyc.q) {
                Ok(c) => {
                    let mut counts = [0i64; protocol::N_AXES];
                    counts[..7].copy_from_slice(&c);
                    if let Some(s) = &last_status {
                        counts[7] = s.position[7];
                    }
                    seq += 1;
                    link.send(LinkCommand::Setpoints { seq, counts });
                }
                Err(e) => messages.push(format!("setpoint not sent: {e}")),
            }
            if cyc.clearance.distance < report.min_clearance.0 {
                report.min_clearance = (cyc.clearance.distance, cyc.clearance.pair.clone());
            }
            if let Some(qm) = q_meas {
                let d = (fk_tip(&model, &cyc.q).translation.vector
                    - fk_tip(&model, &qm).translation.vector)
                    .norm();
                if opts.mode == Mode::Mirror
                    && d > opts.divergence_threshold
                    && d > report.max_divergence
                {
                    messages.push(format!(
                        "mirror: measured tip diverges from the command by {:.2} mm",
                        d * 1e3
                    ));
                }
                report.max_divergence = report.max_divergence.max(d);
            }
        }
        // --- Recording ------------------------------------------------------------
        let compute = start.elapsed().as_secs_f64() * 1e6;
        compute_sum += compute;
        report.max_compute_us = report.max_compute_us.max(compute);
        if let Some(r) = rec.as_mut() {
            let tn = ns(t);
            if !session_recorded && armed {
                r.record_session(
                    tn,
                    &SessionInfo {
                        timestamp: Time::from_ns(tn),
                        mode: opts.mode.name().into(),
                        start_q: teleop.q().as_slice().try_into().unwrap_or([0.0; 7]),
                        rate_hz: 1.0 / dt,
                        margin_m: opts.gate.margin(),
                        base_pose: FoxPose::from_pose(opts.gate.scene().base_pose()),
                    },
                )?;
                session_recorded = true;
            }
            if k == 0 {
                r.record_scene(
                    tn,
                    &crate::scene_view::static_scene(opts.gate.scene(), Time::from_ns(tn)),
                )?;
            }
            if k.is_multiple_of(40) {
                r.write(
                    crate::recording::topic::TF,
                    tn,
                    &crate::scene_view::base_transform(opts.gate.scene(), Time::from_ns(tn)),
                )?;
            }
            if k.is_multiple_of(20) {
                r.record_scene(
                    tn,
                    &crate::scene_view::robot_scene(opts.gate.scene(), &cyc.q, Time::from_ns(tn)),
                )?;
            }
            r.record_input(tn, &reading)?;
            for ev in &events {
                r.record_input_event(tn, ev)?;
            }
            if session_recorded {
                r.record_cycle(
                    tn,
                    &TeleopCycle {
                        timestamp: Time::from_ns(tn),
                        cycle: k,
                        twist: cin.twist,
                        gamma: cin.gamma,
                        insert_steps: cin.insert_steps,
                        enabled: cin.enabled,
                        status: cyc.status.label().into(),
                        scale: cyc.scale,
                    },
                )?;
            }
            r.record_target_pose(tn, &cyc.target)?;
            r.record_joints(tn, Stream::Commanded, &cyc.q)?;
            if let Ok(c) = mixing::counts_from_joints(&model, &cyc.q) {
                r.record_motor_counts(tn, Stream::Commanded, &c)?;
            }
            r.record_tip_pose(tn, &fk_tip(&model, &cyc.q))?;
            if k.is_multiple_of(4) {
                r.record_collision(
                    tn,
                    &CollisionDistances {
                        timestamp: Time::from_ns(tn),
                        pairs: vec![DistancePair {
                            a: cyc.clearance.pair.split(" - ").next().unwrap_or("").into(),
                            b: cyc.clearance.pair.split(" - ").nth(1).unwrap_or("").into(),
                            distance_m: cyc.clearance.distance,
                        }],
                        min_distance_m: cyc.clearance.distance,
                        scale: cyc.scale,
                    },
                )?;
            }
            r.record_loop_timing(
                tn,
                &LoopTiming {
                    timestamp: Time::from_ns(tn),
                    iteration: k,
                    period_us: dt * 1e6,
                    compute_us: compute,
                    overruns: report.overruns,
                },
            )?;
            for m in &messages {
                r.record_log(tn, LogLevel::Info, "ctbot", m)?;
            }
        }
        for m in messages.drain(..) {
            if opts.print_status {
                eprintln!("\r\x1b[2K[{t:7.2} s] {m}");
            }
        }
        if opts.print_status && t - last_print >= 0.25 {
            last_print = t;
            let tip = opts.gate.scene().base_pose() * fk_tip(&model, &cyc.q);
            let lat = percentile(&ls.latencies, 0.5);
            let board = last_status.map_or("no board".to_string(), |s| format!("{:?}", s.state));
            eprint!(
                "\r\x1b[2K{} | {} | {} | gamma {:.1} | tip ({:7.1} {:7.1} {:7.1}) mm | depth {} | clearance {:5.1} mm ({}) | {}{}",
                opts.mode.name(),
                if armed { "ARMED" } else { "disarmed" },
                board,
                guard.gamma(),
                tip.translation.vector.x * 1e3,
                tip.translation.vector.y * 1e3,
                tip.translation.vector.z * 1e3,
                depth.map_or("-".to_string(), |d| format!("{:.1} mm", d * 1e3)),
                cyc.clearance.distance * 1e3,
                cyc.clearance.pair,
                cyc.status.label(),
                if lat.is_finite() {
                    format!(" | link {:.1} ms", lat * 1e3)
                } else {
                    String::new()
                }
            );
            let _ = std::io::stderr().flush();
        }
        k += 1;
        let view = View {
            t,
            q_cmd: *teleop.q(),
            q_meas,
            armed,
            status,
            depth,
            gamma: guard.gamma(),
        };
        if driver.finished(&view) || t >= opts.max_duration || opts.stop.load(Ordering::Relaxed) {
            break;
        }
    }
    if opts.print_status {
        eprintln!();
    }
    link.send(LinkCommand::Disarm);
    // Give the disarm a moment to reach the board, then read the final state.
    let until = Instant::now() + Duration::from_millis(300);
    while Instant::now() < until {
        std::thread::sleep(Duration::from_millis(10));
        let ls = link.poll();
        if let Some(s) = ls.status {
            last_status = Some(s);
            q_meas = Some(measured_joints(&model, &s));
        }
    }
    link.shutdown();
    report.cycles = k;
    report.duration = t0.elapsed().as_secs_f64();
    report.mean_compute_us = compute_sum / k.max(1) as f64;
    report.q_cmd = *teleop.q();
    report.q_meas = q_meas;
    report.board_state = last_status.map(|s| s.state);
    report.board_fault = last_status.map(|s| s.fault);
    if let Some(r) = rec {
        report.recording = Some(r.finish()?);
    }
    Ok(report)
}

/// The board status as JSON for `/board/status`.
pub fn board_status_json(s: &Status) -> serde_json::Value {
    serde_json::json!({
        "board_time_ns": s.board_time_ns,
        "state": format!("{:?}", s.state),
        "fault": format!("{:?}", s.fault),
        "fault_axis": s.fault_axis,
        "fault_value": s.fault_value,
        "homed_mask": s.homed_mask,
        "limit_switches": s.limit_switches,
        "estop": s.estop,
        "outputs_enabled": s.outputs_enabled,
        "encoder_resets": s.encoder_resets,
        "position": s.position,
        "setpoint": s.setpoint,
        "pwm": s.pwm,
        "current": s.current,
        "timing": format!("{:?}", s.timing),
    })
}
