//! The recorder thread: the loop hands each [`CycleRecord`] (fixed size, `Copy`) and the
//! rare [`Note`]s to this thread through two bounded, preallocated queues and never waits
//! on them; the thread does the decimation, the JSON encoding, the chunk compression, the
//! flushing and the status line.
//!
//! A full queue never blocks the loop: the record is dropped and counted
//! ([`Logger::dropped`]); the count travels in the next record, is written on
//! `/loop/timing` (`dropped_records`) and logged once per change on `/log`.
//!
//! Rates: every cycle `/input/reading`, `/teleop/cycle` (once armed), the target and tip
//! poses with their transforms, the commanded joints and counts and `/loop/timing`; a
//! fresh board status gives the measured joints and counts (every tenth also
//! `/board/status`); `/collision/distances` every 4th cycle, the robot's `/scene` every
//! 20th, the `bore -> base` transform every 40th. `/session/info` is written at the first
//! armed cycle, with its commanded configuration as the start of a replay.

use crate::cycle::{Branch, CycleRecord, Mode, Note};
use crate::recording::{
    CollisionDistances, DistancePair, Fault, FoxPose, LogLevel, LoopTiming, RecordError, Recorder,
    RecorderOptions, SessionInfo, Stream, TeleopCycle, Time, topic,
};
use crate::scene_view;
use kinematics::{RobotModel, fk_tip, mixing};
use protocol::Status;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;
use std::time::Duration;
use teleop_core::gate::SceneGate;
use teleop_core::teleop::Constraint;

/// Capacity of the cycle queue: two seconds of the 400 Hz loop.
pub const CYCLE_QUEUE: usize = 800;
/// Capacity of the note queue.
pub const NOTE_QUEUE: usize = 1024;

/// What the recorder thread needs to know about the session.
#[derive(Clone)]
pub struct LoggerOptions {
    /// Recording file (None: no file; the thread streams to `live` if set, and prints).
    pub record: Option<PathBuf>,
    /// Recorder options.
    pub recorder: RecorderOptions,
    /// Print the status line and the operator messages to stderr.
    pub print_status: bool,
    /// The robot model (FK and counts of the recorded configurations).
    pub model: RobotModel,
    /// The collision gate (scene geometry, names of the clearance pairs, margin).
    pub gate: SceneGate,
    /// Mode.
    pub mode: Mode,
    /// Loop period (s).
    pub dt: f64,
    /// UNIX time (ns) of session time 0: recordings carry wall time.
    pub wall0_ns: u64,
    /// The CT scan's placement, recorded with the static scene (CT sessions only).
    pub ct_registration: Option<crate::recording::CtRegistration>,
    /// A live Foxglove view that gets every recorded message (with or without a file).
    pub live: Option<Arc<live::LiveServer>>,
}

/// The loop's end of the recorder thread.
pub struct Logger {
    cycles: Option<SyncSender<CycleRecord>>,
    notes: Option<SyncSender<Note>>,
    dropped: u64,
    dropped_notes: u64,
    failed: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<Option<PathBuf>, RecordError>>>,
}

impl Logger {
    /// Creates the recording (if any) and starts the thread.
    pub fn start(opts: LoggerOptions) -> Result<Self, RecordError> {
        let recorder = match (&opts.record, &opts.live) {
            (Some(p), live) => {
                let mut r = Recorder::create(p, &opts.recorder)?;
                r.set_live(live.clone());
                Some(r)
            }
            // Live without a file: the same messages, to the view only.
            (None, Some(live)) => Some(Recorder::live_only(Some(live.clone()))),
            (None, None) => None,
        };
        let (ctx, crx) = sync_channel(CYCLE_QUEUE);
        let (ntx, nrx) = sync_channel(NOTE_QUEUE);
        let failed = Arc::new(AtomicBool::new(false));
        let f = failed.clone();
        let thread = std::thread::Builder::new()
            .name("ctbot-recorder".into())
            .spawn(move || {
                let mut w = Worker::new(opts, recorder);
                let r = w.run(&crx, &nrx);
                if r.is_err() {
                    f.store(true, Ordering::Relaxed);
                }
                r
            })
            .map_err(|source| RecordError::Io {
                path: "recorder thread".into(),
                source,
            })?;
        Ok(Self {
            cycles: Some(ctx),
            notes: Some(ntx),
            dropped: 0,
            dropped_notes: 0,
            failed,
            thread: Some(thread),
        })
    }

    /// Hands one cycle to the thread without waiting: the notes first (drained from
    /// `notes`), then the record, which carries the drop count so far.
    pub fn push(&mut self, mut rec: CycleRecord, notes: &mut Vec<Note>) {
        if let Some(tx) = &self.notes {
            for n in notes.drain(..) {
                if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) = tx.try_send(n) {
                    self.dropped_notes += 1;
                }
            }
        }
        notes.clear();
        rec.dropped = self.dropped + self.dropped_notes;
        if let Some(tx) = &self.cycles
            && tx.try_send(rec).is_err()
        {
            self.dropped += 1;
        }
    }

    /// Cycle records and notes the thread did not get (queue full).
    pub fn dropped(&self) -> u64 {
        self.dropped + self.dropped_notes
    }

    /// Whether the thread stopped on an error (the session should end).
    pub fn failed(&self) -> bool {
        self.failed.load(Ordering::Relaxed)
    }

    /// Closes the queues, lets the thread write what is queued, finish and close the file;
    /// returns the recording's path.
    pub fn finish(mut self) -> Result<Option<PathBuf>, RecordError> {
        self.cycles = None;
        self.notes = None;
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(RecordError::Io {
                path: "recorder thread".into(),
                source: std::io::Error::other("the recorder thread panicked"),
            }),
            None => Ok(None),
        }
    }
}

impl Drop for Logger {
    fn drop(&mut self) {
        self.cycles = None;
        self.notes = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The recorder thread's state: decimation counters and the presentation of the status
/// line.
struct Worker {
    opts: LoggerOptions,
    rec: Option<Recorder>,
    session_recorded: bool,
    last_print: f64,
    last_dropped: u64,
    t: f64,
    /// How the status line is drawn (decided once, from whether stderr is a terminal).
    style: StatusStyle,
}

/// How the status line reaches the operator.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StatusStyle {
    /// A terminal: one line redrawn in place (`\r` and an erase-line escape) every 0.25 s.
    Terminal,
    /// A file, a pipe or a log: a plain line appended every second, no escape codes.
    Plain,
}

impl StatusStyle {
    /// The style for standard error as it is now: [`StatusStyle::Terminal`] only when it
    /// is a terminal.
    pub fn for_stderr() -> Self {
        use std::io::IsTerminal;
        if std::io::stderr().is_terminal() {
            Self::Terminal
        } else {
            Self::Plain
        }
    }

    /// Seconds of session time between two status lines.
    pub fn period(self) -> f64 {
        match self {
            Self::Terminal => 0.25,
            Self::Plain => 1.0,
        }
    }

    /// The text to write for one status line (or one message, which on a terminal first
    /// erases the status line it replaces).
    pub fn frame(self, line: &str, message: bool) -> String {
        match (self, message) {
            (Self::Terminal, false) => format!("\r\x1b[2K{line}"),
            (Self::Terminal, true) => format!("\r\x1b[2K{line}\n"),
            (Self::Plain, _) => format!("{line}\n"),
        }
    }
}

impl Worker {
    fn new(opts: LoggerOptions, rec: Option<Recorder>) -> Self {
        Self {
            opts,
            rec,
            session_recorded: false,
            last_print: -1.0,
            last_dropped: 0,
            t: 0.0,
            style: StatusStyle::for_stderr(),
        }
    }

    fn ns(&self, t: f64) -> u64 {
        self.opts.wall0_ns + (t * 1e9) as u64
    }

    fn run(
        &mut self,
        cycles: &Receiver<CycleRecord>,
        notes: &Receiver<Note>,
    ) -> Result<Option<PathBuf>, RecordError> {
        loop {
            match cycles.recv_timeout(Duration::from_millis(100)) {
                Ok(c) => {
                    // The loop queues a cycle's notes before its record.
                    self.t = c.t;
                    while let Ok(n) = notes.try_recv() {
                        self.note(n)?;
                    }
                    self.cycle(&c)?;
                }
                Err(RecvTimeoutError::Timeout) => {
                    while let Ok(n) = notes.try_recv() {
                        self.note(n)?;
                    }
                }
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        while let Ok(n) = notes.try_recv() {
            self.note(n)?;
        }
        if self.opts.print_status && self.style == StatusStyle::Terminal {
            eprintln!();
        }
        match self.rec.take() {
            Some(r) => r.finish(),
            None => Ok(None),
        }
    }

    fn note(&mut self, n: Note) -> Result<(), RecordError> {
        let tn = self.ns(self.t);
        match n {
            Note::Log(m) => {
                if self.opts.print_status {
                    eprint!(
                        "{}",
                        self.style.frame(&format!("[{:7.2} s] {m}", self.t), true)
                    );
                }
                if let Some(r) = self.rec.as_mut() {
                    r.record_log(tn, LogLevel::Info, "ctbot", &m)?;
                }
            }
            Note::Fault { code, reason } => {
                if let Some(r) = self.rec.as_mut() {
                    r.record_fault(
                        tn,
                        &Fault {
                            timestamp: Time::from_ns(tn),
                            source: "board".into(),
                            code,
                            reason,
                            latched: true,
                        },
                    )?;
                }
            }
            Note::Event(ev) => {
                if let Some(r) = self.rec.as_mut() {
                    r.record_input_event(tn, &ev)?;
                }
            }
        }
        Ok(())
    }

    fn cycle(&mut self, c: &CycleRecord) -> Result<(), RecordError> {
        self.t = c.t;
        if c.dropped > self.last_dropped {
            let m = format!("recorder behind: {} loop records dropped so far", c.dropped);
            self.last_dropped = c.dropped;
            self.note(Note::Log(m))?;
        }
        if self.rec.is_some() {
            self.record(c)?;
        }
        if self.opts.print_status && c.t - self.last_print >= self.style.period() {
            self.last_print = c.t;
            eprint!("{}", self.style.frame(&status_line(&self.opts, c), false));
            let _ = std::io::stderr().flush();
        }
        Ok(())
    }

    fn record(&mut self, c: &CycleRecord) -> Result<(), RecordError> {
        let tn = self.ns(c.t);
        let ts = Time::from_ns(tn);
        let model = self.opts.model;
        let scene = self.opts.gate.scene();
        let Some(r) = self.rec.as_mut() else {
            return Ok(());
        };
        let k = c.k;
        if let Some(b) = &c.board {
            let mut counts = [0i64; 7];
            counts.copy_from_slice(&b.status.position[..7]);
            r.record_joints(tn, Stream::Measured, &b.q)?;
            r.record_motor_counts(tn, Stream::Measured, &counts)?;
            if b.index.is_multiple_of(10) {
                r.record_board_status(tn, &board_status_json(&b.status))?;
            }
        }
        if !self.session_recorded && c.armed {
            r.record_session(
                tn,
                &SessionInfo {
                    timestamp: ts,
                    mode: self.opts.mode.name().into(),
                    start_q: c.out.q.as_slice().try_into().unwrap_or([0.0; 7]),
                    rate_hz: 1.0 / self.opts.dt,
                    margin_m: self.opts.gate.margin(),
                    base_pose: FoxPose::from_pose(scene.base_pose()),
                },
            )?;
            self.session_recorded = true;
        }
        if k == 0 {
            r.record_scene(tn, &scene_view::static_scene(scene, ts))?;
            if let Some(reg) = &self.opts.ct_registration {
                r.record_ct_registration(
                    tn,
                    &crate::recording::CtRegistration {
                        timestamp: ts,
                        ..reg.clone()
                    },
                )?;
            }
        }
        if k.is_multiple_of(40) {
            r.write(topic::TF, tn, &scene_view::base_transform(scene, ts))?;
        }
        if k.is_multiple_of(20) {
            r.record_scene(tn, &scene_view::robot_scene(scene, &c.out.q, ts))?;
        }
        r.record_input(tn, &c.reading)?;
        if self.session_recorded {
            r.record_cycle(
                tn,
                &TeleopCycle {
                    timestamp: ts,
                    cycle: k,
                    twist: c.input.twist,
                    gamma: c.input.gamma,
                    insert_steps: c.input.insert_steps,
                    enabled: c.input.enabled,
                    branch: c.branch.name().into(),
                    status: c.out.status.label().into(),
                    constraint: c.out.constraint.display(scene).to_string(),
                    scale: c.out.scale,
                    reseed_q: c.reseed.map(|q| q.into()),
                },
            )?;
        }
        r.record_target_pose(tn, &c.out.target)?;
        r.record_joints(tn, Stream::Commanded, &c.out.q)?;
        if let Ok(counts) = mixing::counts_from_joints(&model, &c.out.q) {
            r.record_motor_counts(tn, Stream::Commanded, &counts)?;
        }
        r.record_tip_pose(tn, &fk_tip(&model, &c.out.q))?;
        if k.is_multiple_of(4) {
            let cl = c.out.clearance;
            let pairs = match cl.pair {
                Some(p) => vec![DistancePair {
                    a: p.part_name().into(),
                    b: p.other_name(scene).into(),
                    distance_m: cl.distance,
                }],
                None => Vec::new(),
            };
            r.record_collision(
                tn,
                &CollisionDistances {
                    timestamp: ts,
                    pairs,
                    min_distance_m: cl.distance,
                    scale: c.out.scale,
                },
            )?;
        }
        r.record_loop_timing(
            tn,
            &LoopTiming {
                timestamp: ts,
                iteration: k,
                period_us: self.opts.dt * 1e6,
                compute_us: c.compute_us,
                overruns: c.overruns,
                dropped_records: c.dropped,
            },
        )
    }
}

/// Millimetres for a person: one decimal, "none" for a non-finite value, never `-0.0`.
pub fn mm(v: f64) -> String {
    if !v.is_finite() {
        return "none".into();
    }
    let r = (v * 1e4).round() / 10.0;
    format!("{:.1}", if r == 0.0 { 0.0 } else { r })
}

/// The status line of a cycle: mode, arming, board state, gamma, tip (scene frame),
/// needle depth, clearance with its pair, motion status, link latency.
pub fn status_line(opts: &LoggerOptions, c: &CycleRecord) -> String {
    let scene = opts.gate.scene();
    let tip = scene.base_pose() * fk_tip(&opts.model, &c.out.q);
    let p = tip.translation.vector;
    let board = c
        .board_state
        .map_or("no board".to_string(), |s| format!("{s:?}"));
    let clearance = match c.out.clearance.pair {
        Some(_) => format!(
            "{} mm ({})",
            mm(c.out.clearance.distance),
            opts.gate.pair_name(c.out.clearance.pair)
        ),
        None => "none".into(),
    };
    format!(
        "{} | {} | {} | gamma {:.1} | tip ({} {} {}) mm | depth {} | clearance {} | {}{}{}{}",
        opts.mode.name(),
        if c.armed { "ARMED" } else { "disarmed" },
        board,
        c.input.gamma,
        mm(p.x),
        mm(p.y),
        mm(p.z),
        c.out
            .clearance
            .needle_depth
            .map_or("-".to_string(), |d| format!("{} mm", mm(d))),
        clearance,
        c.out.status.label(),
        match c.out.constraint {
            Constraint::None => String::new(),
            k => format!(" ({})", k.display(scene)),
        },
        if c.branch == Branch::JointMove {
            " (joint move)"
        } else {
            ""
        },
        c.latency
            .map_or(String::new(), |l| format!(" | link {:.1} ms", l * 1e3)),
    )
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

#[cfg(test)]
mod tests {
    use super::mm;

    #[test]
    fn millimetres_never_show_inf_nan_or_negative_zero() {
        assert_eq!(mm(f64::INFINITY), "none");
        assert_eq!(mm(f64::NAN), "none");
        assert_eq!(mm(-0.00001), "0.0");
        assert_eq!(mm(-0.0), "0.0");
        assert_eq!(mm(0.0123), "12.3");
        assert_eq!(mm(-0.0123), "-12.3");
    }
}
