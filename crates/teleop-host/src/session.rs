//! A teleoperation session: input -> guard -> 400 Hz loop -> collision gate -> link ->
//! board, recorded to MCAP.
//!
//! The loop runs on the calling thread with absolute deadlines (`t_k = t_0 + k dt`); the
//! network lives on the link thread ([`crate::link`]), the recording and the status line
//! on the recorder thread ([`crate::logger`]), and the host state in
//! [`crate::cycle::HostCycle`], whose step this runner calls. Until the board reports that it is
//! armed, the loop follows the measured configuration, and on every (re-)arm it re-seeds
//! from the measured configuration, so the robot never jumps. A board fault disarms the
//! loop and is shown with its reason; arming again (the `arm` key) resets the fault first.

use crate::cycle::{CycleSettings, HostCycle, Outbox};
pub use crate::cycle::{Driver, Mode, MultiDriver, View, describe_fault};
use crate::input::InputGuard;
use crate::link::{LatencyHistogram, Link, LinkCommand, LinkOptions};
use crate::logger::{Logger, LoggerOptions};
use crate::recording::RecorderOptions;
use kinematics::{JointVector, RobotModel};
use protocol::{FaultCode, State};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use teleop_core::gate::SceneGate;
use teleop_core::teleop::TeleopParams;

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
    /// The CT scan's placement, recorded on `/ct/registration` (CT sessions only).
    pub ct_registration: Option<crate::recording::CtRegistration>,
    /// A live Foxglove view that gets every message a recording would (with or without
    /// `record`).
    pub live: Option<Arc<live::LiveServer>>,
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
    /// Smallest clearance of any commanded configuration while armed (m) and its pair
    /// (`"part - other"`); `None` when the loop never commanded.
    pub min_clearance: Option<(f64, String)>,
    /// Faults and refusals seen, in order.
    pub faults: Vec<String>,
    /// Last commanded configuration.
    pub q_cmd: JointVector,
    /// Last measured configuration.
    pub q_meas: Option<JointVector>,
    /// Link latency: setpoint sent -> the board's ack (fixed-bucket histogram).
    pub latency: LatencyHistogram,
    /// Commands the link dropped because its queue was full.
    pub dropped_commands: u64,
    /// Largest divergence between commanded and measured tip (m), armed and settled.
    pub max_divergence: f64,
    /// The recording, if any.
    pub recording: Option<PathBuf>,
    /// Final board state.
    pub board_state: Option<State>,
    /// Final board fault.
    pub board_fault: Option<FaultCode>,
    /// Cycle records and notes the recorder thread did not get (its queue was full).
    pub dropped_records: u64,
    /// Steps of the loop whose configuration the collision gate refused.
    pub gate_refusals: u64,
}

impl SessionReport {
    /// Median link latency (s); `None` without samples.
    pub fn latency_p50(&self) -> Option<f64> {
        self.latency.quantile(0.5)
    }
    /// 99th-percentile link latency (s); `None` without samples.
    pub fn latency_p99(&self) -> Option<f64> {
        self.latency.quantile(0.99)
    }

    /// `p50 X ms, p99 Y ms` for a person, or "none (no setpoint acknowledged)".
    pub fn latency_text(&self) -> String {
        match (self.latency_p50(), self.latency_p99()) {
            (Some(a), Some(b)) => format!("p50 {:.2} ms, p99 {:.2} ms", a * 1e3, b * 1e3),
            _ => "none (no setpoint acknowledged)".into(),
        }
    }

    /// The report as JSON (`--json`): SI units, `null` where nothing was measured.
    pub fn to_json(&self) -> serde_json::Value {
        let l = &self.latency;
        serde_json::json!({
            "duration_s": self.duration,
            "cycles": self.cycles,
            "overruns": self.overruns,
            "compute_us": {"mean": self.mean_compute_us, "max": self.max_compute_us},
            "link_latency_s": {
                "acks": l.count(),
                "p50": l.quantile(0.5),
                "p99": l.quantile(0.99),
                "max": l.max(),
            },
            "min_clearance": self.min_clearance.as_ref().map(|(d, pair)| {
                serde_json::json!({"m": d, "pair": pair})
            }),
            "faults": self.faults,
            "q_cmd": self.q_cmd.as_slice(),
            "q_meas": self.q_meas.as_ref().map(|q| q.as_slice().to_vec()),
            "max_divergence_m": self.max_divergence,
            "recording": self.recording,
            "board_state": self.board_state.map(|s| s.to_string()),
            "board_fault": self.board_fault.map(|f| f.to_string()),
            "dropped_records": self.dropped_records,
            "dropped_commands": self.dropped_commands,
            "gate_refusals": self.gate_refusals,
        })
    }

    /// `X mm (pair)` for a person, or "none (the loop never commanded)".
    pub fn clearance_text(&self) -> String {
        match &self.min_clearance {
            Some((d, pair)) => format!("{} mm ({pair})", crate::logger::mm(*d)),
            None => "none (the loop never commanded)".into(),
        }
    }
}

/// Runs a session until the driver finishes, `max_duration` passes or `stop` is set (or
/// the recorder fails).
///
/// The loop here keeps only the absolute deadlines (`t_k = t_0 + k dt`), the overrun
/// count and the hand-off: the link snapshot into [`HostCycle::step`], its commands to
/// the link thread, its record and notes to the recorder thread ([`Logger`]).
pub fn run(
    opts: SessionOptions,
    driver: &mut dyn Driver,
    guard: InputGuard,
) -> Result<SessionReport, crate::recording::RecordError> {
    let dt = opts.teleop.dt;
    let wall0_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let mut logger = Logger::start(LoggerOptions {
        record: opts.record.clone(),
        recorder: opts.recorder.clone(),
        print_status: opts.print_status,
        model: opts.model,
        gate: opts.gate.clone(),
        mode: opts.mode,
        dt,
        wall0_ns,
        ct_registration: opts.ct_registration.clone(),
        live: opts.live.clone(),
    })?;
    let mut link = Link::start(opts.link.clone());
    let mut ls = Link::state_buffer();
    let mut host = HostCycle::new(
        CycleSettings {
            model: opts.model,
            teleop: opts.teleop,
            mode: opts.mode,
            auto_arm: opts.auto_arm,
            divergence_threshold: opts.divergence_threshold,
            joint_speed: opts.joint_speed,
            address: opts.link.address.clone(),
        },
        opts.gate,
        guard,
    );
    let mut outbox = Outbox::default();
    let mut report = SessionReport::default();
    let mut compute_sum = 0.0;
    let t0 = Instant::now();
    let mut k: u64 = 0;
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
        link.poll_into(&mut ls);
        // Taken after the poll: every status in the snapshot arrived before it.
        let polled = Instant::now();
        let mut rec = host.step(t, polled, &ls, driver, &mut outbox);
        for c in outbox.commands.drain(..) {
            link.send(c);
        }
        let compute = start.elapsed().as_secs_f64() * 1e6;
        compute_sum += compute;
        report.max_compute_us = report.max_compute_us.max(compute);
        rec.k = k;
        rec.compute_us = compute;
        rec.overruns = report.overruns;
        logger.push(rec, &mut outbox.notes);
        k += 1;
        if host.finished(t, driver)
            || t >= opts.max_duration
            || opts.stop.load(Ordering::Relaxed)
            || logger.failed()
        {
            break;
        }
    }
    link.send(LinkCommand::Disarm);
    // Give the disarm a moment to reach the board, then read the final state.
    let until = Instant::now() + Duration::from_millis(300);
    while Instant::now() < until {
        std::thread::sleep(Duration::from_millis(10));
        link.poll_into(&mut ls);
        if let Some(s) = ls.status {
            host.observe_status(s);
        }
    }
    link.shutdown();
    report.dropped_records = logger.dropped();
    report.recording = logger.finish()?;
    let summary = host.summary();
    report.cycles = k;
    report.duration = t0.elapsed().as_secs_f64();
    report.mean_compute_us = compute_sum / k.max(1) as f64;
    report.min_clearance = summary
        .min_clearance
        .map(|(d, pair)| (d, host.gate().pair_name(pair)));
    report.faults = summary.faults.clone();
    report.latency = summary.latency.clone();
    report.dropped_commands = summary.dropped_commands;
    report.max_divergence = summary.max_divergence;
    report.gate_refusals = host.gate_refusals();
    report.q_cmd = host.q_cmd();
    report.q_meas = host.q_meas();
    report.board_state = host.last_status().map(|s| s.state);
    report.board_fault = host.last_status().map(|s| s.fault);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_session_without_samples_reads_none_not_inf_or_nan() {
        let r = SessionReport::default();
        assert_eq!(r.latency_text(), "none (no setpoint acknowledged)");
        assert_eq!(r.clearance_text(), "none (the loop never commanded)");
        let mut latency = LatencyHistogram::new();
        for l in [0.004, 0.002, 0.003] {
            latency.record(l);
        }
        let r = SessionReport {
            latency,
            min_clearance: Some((-0.0, "needle - ribs".into())),
            ..SessionReport::default()
        };
        // The midpoint of 3 ms's bucket [2.944, 3.008) ms; the largest sample caps the top.
        assert_eq!(r.latency_text(), "p50 2.98 ms, p99 4.00 ms");
        assert_eq!(r.clearance_text(), "0.0 mm (needle - ribs)");
    }
}
