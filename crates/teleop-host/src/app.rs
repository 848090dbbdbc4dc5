//! The host's jobs, shared by the `ctbot` CLI and the system tests: build the scene,
//! start the simulated board, run a session, the demo and a replay.

use crate::config::Config;
use crate::demo::{BiopsyPlan, Pilot, PilotReport, PlanOptions, RUL_TARGET, plan_biopsy};
use crate::gate::SceneGate;
use crate::input::guard::{DeadmanSource, InputGuard};
use crate::link::LinkOptions;
use crate::recording::{RecordError, RecorderOptions, read_recording};
use crate::session::{self, Mode, SessionOptions, SessionReport};
use crate::teleop::{CycleInput, Teleop, TeleopParams};
use collision::scene::{Scene, SceneError};
use hps_controller::daemon::{DaemonHandle, SimBoard, start_sim};
use kinematics::{JointVector, RobotModel, Vector3};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

/// Why a job failed.
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// The robot model in the configuration was refused.
    #[error("robot model: {0}")]
    Model(kinematics::ModelError),
    /// The scene could not be built.
    #[error("scene: {0}")]
    Scene(#[from] SceneError),
    /// The simulated board did not start.
    #[error("simulated board: {0}")]
    Board(String),
    /// No feasible plan.
    #[error("planning: {0}")]
    Plan(String),
    /// Recording or reading a recording failed.
    #[error(transparent)]
    Record(#[from] RecordError),
    /// The link key is missing or malformed.
    #[error("{0}")]
    Key(String),
    /// A replay input is inconsistent.
    #[error("replay: {0}")]
    Replay(String),
}

/// The robot model of a configuration.
pub fn model(cfg: &Config) -> Result<RobotModel, AppError> {
    RobotModel::new(cfg.robot).map_err(AppError::Model)
}

/// Builds the collision scene of a configuration (1-2 s for the MIRD phantom).
pub fn build_scene(cfg: &Config) -> Result<Arc<Scene>, AppError> {
    let mut sc = cfg.scene.clone();
    sc.robot.model = cfg.robot;
    Ok(Arc::new(Scene::new(&sc)?))
}

/// The loop tuning of a configuration.
pub fn teleop_params(cfg: &Config) -> TeleopParams {
    TeleopParams {
        max_speed: cfg.limits.cartesian_speed_max_m_s,
        max_angular_speed: cfg.limits.angular_speed_max_rad_s,
        insertion_step: cfg.limits.insertion_step_m,
        decelerate_condition: cfg.limits.singularity.decelerate_condition,
        halt_condition: cfg.limits.singularity.halt_condition,
        ..TeleopParams::default()
    }
}

/// A random pre-shared key for a simulated board (the OS CSPRNG; an error, never a
/// predictable key, when it fails).
pub fn random_key() -> Result<Vec<u8>, AppError> {
    protocol::random::bytes::<32>()
        .map(|k| k.to_vec())
        .map_err(|e| AppError::Key(e.to_string()))
}

/// Starts the real board daemon with its mock FPGA plant on a loopback port.
pub fn start_sim_board(key: &[u8]) -> Result<DaemonHandle<SimBoard>, AppError> {
    start_sim(
        &hps_controller::config::Config::simulation(),
        key,
        "127.0.0.1:0",
    )
    .map_err(|e| AppError::Board(e.to_string()))
}

/// Link options of a configuration for `address`.
pub fn link_options(cfg: &Config, address: String, key: Vec<u8>) -> LinkOptions {
    LinkOptions {
        address,
        key,
        heartbeat: Duration::from_millis(cfg.link.heartbeat_ms.max(1)),
        timeout: Duration::from_millis(cfg.link.timeout_ms.max(100).max(1000)),
        reconnect_initial: Duration::from_millis(cfg.link.reconnect_initial_ms.max(1)),
        reconnect_max: Duration::from_millis(cfg.link.reconnect_max_ms.max(1)),
        status_rate_hz: 250,
    }
}

/// Session options of a configuration.
#[allow(clippy::too_many_arguments)]
pub fn session_options(
    cfg: &Config,
    model: RobotModel,
    scene: Arc<Scene>,
    link: LinkOptions,
    mode: Mode,
    record: Option<PathBuf>,
    auto_arm: bool,
    max_duration: f64,
    print_status: bool,
    stop: Arc<AtomicBool>,
) -> SessionOptions {
    SessionOptions {
        model,
        teleop: teleop_params(cfg),
        gate: SceneGate::new(scene, 0.002),
        link,
        mode,
        record,
        recorder: RecorderOptions {
            flush_period_s: cfg.recording.flush_period_s,
            compression: cfg.recording.compression,
        },
        auto_arm,
        max_duration,
        print_status,
        divergence_threshold: 0.002,
        stop,
        joint_speed: JointVector::from_column_slice(&[0.01, 0.01, 0.1, 0.1, 0.1, 0.1, 0.01]),
    }
}

/// A recording file name in `dir` with the local time.
pub fn recording_path(dir: &Path, prefix: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    dir.join(format!("{prefix}-{secs}.mcap"))
}

/// Result of the demo.
#[derive(Debug)]
pub struct DemoOutcome {
    /// The plan.
    pub plan: BiopsyPlan,
    /// The operator's measurements.
    pub pilot: PilotReport,
    /// The session's measurements.
    pub session: SessionReport,
    /// Seconds spent building the scene and planning.
    pub setup_s: f64,
}

/// Runs the scripted simulated biopsy: plan on the configured scene, start the real
/// daemon with its mock FPGA, pre-position, align, insert, retract, record.
pub fn run_demo(
    cfg: &Config,
    record: Option<PathBuf>,
    print_status: bool,
    stop: Arc<AtomicBool>,
) -> Result<DemoOutcome, AppError> {
    let t0 = std::time::Instant::now();
    let model = model(cfg)?;
    let scene = build_scene(cfg)?;
    let plan = plan_biopsy(
        &scene,
        &model,
        &Vector3::from(RUL_TARGET),
        &PlanOptions::default(),
    )
    .map_err(AppError::Plan)?;
    let mut gcfg = cfg.guard_config();
    gcfg.deadman = DeadmanSource::Key;
    let mut pilot = Pilot::new(model, &scene, plan.clone(), gcfg.scale, gcfg.deadzone)
        .map_err(AppError::Plan)?;
    let setup_s = t0.elapsed().as_secs_f64();
    let key = random_key()?;
    let board = start_sim_board(&key)?;
    let link = link_options(cfg, board.local_addr().to_string(), key);
    let opts = session_options(
        cfg,
        model,
        scene,
        link,
        Mode::Sim,
        record,
        true,
        120.0,
        print_status,
        stop,
    );
    let mut guard = InputGuard::new(gcfg);
    let session = session::run(opts, &mut pilot, &mut guard)?;
    drop(board);
    Ok(DemoOutcome {
        plan,
        pilot: pilot.report.clone(),
        session,
        setup_s,
    })
}

/// Result of a replay.
#[derive(Debug)]
pub struct ReplayOutcome {
    /// Cycles replayed.
    pub cycles: usize,
    /// Largest difference between replayed and recorded commanded joints (m or rad).
    pub max_difference: f64,
    /// The replayed commanded configurations.
    pub q: Vec<JointVector>,
}

/// Replays a recording: the recorded loop inputs (`/teleop/cycle`) drive the loop from
/// the recorded start configuration (`/session/info`) on the configured scene, and the
/// commanded joints are compared with the recorded ones (`/joints/commanded`).
/// Joint-space pre-positioning cycles (status recorded while the commanded configuration
/// moved without input) are taken from the recording as they were.
pub fn replay(cfg: &Config, path: &Path) -> Result<ReplayOutcome, AppError> {
    let data = read_recording(path)?;
    let info = data
        .messages(crate::recording::topic::SESSION)
        .first()
        .ok_or_else(|| {
            AppError::Replay(format!(
                "{}: no /session/info message (not a ctbot session recording)",
                path.display()
            ))
        })?;
    let model = model(cfg)?;
    let scene = build_scene(cfg)?;
    let mut gate = SceneGate::new(scene, info.1["margin_m"].as_f64().unwrap_or(0.002));
    let start: Vec<f64> = serde_json::from_value(info.1["start_q"].clone())
        .map_err(|e| AppError::Replay(format!("start_q: {e}")))?;
    let start = JointVector::from_column_slice(&start);
    let recorded: std::collections::BTreeMap<u64, JointVector> = data
        .messages(crate::recording::topic::JOINTS_COMMANDED)
        .iter()
        .filter_map(|(t, v)| {
            let q: Vec<f64> = serde_json::from_value(v["q"].clone()).ok()?;
            (q.len() == 7).then(|| (*t, JointVector::from_column_slice(&q)))
        })
        .collect();
    let mut teleop = Teleop::new(model, teleop_params(cfg), start);
    let mut out = Vec::new();
    let mut max_diff: f64 = 0.0;
    for (t, v) in data.messages(crate::recording::topic::TELEOP_CYCLE) {
        let c: crate::recording::TeleopCycle = serde_json::from_value(v.clone())
            .map_err(|e| AppError::Replay(format!("cycle: {e}")))?;
        let rec_q = recorded.get(t).copied();
        let input = CycleInput {
            twist: c.twist,
            gamma: c.gamma,
            insert_steps: c.insert_steps,
            enabled: c.enabled,
        };
        let q = if c.enabled || c.insert_steps != 0 {
            teleop.cycle(&input, &mut gate).q
        } else {
            // No operator input: the command moved only by a joint-space move (or not at
            // all); follow the recording as the session did.
            if let Some(r) = rec_q {
                teleop.reseed(&r);
            }
            *teleop.q()
        };
        if let Some(r) = rec_q {
            max_diff = max_diff.max((r - q).amax());
        }
        out.push(q);
    }
    if out.is_empty() {
        return Err(AppError::Replay(format!(
            "{}: no /teleop/cycle messages",
            path.display()
        )));
    }
    Ok(ReplayOutcome {
        cycles: out.len(),
        max_difference: max_diff,
        q: out,
    })
}

/// The pre-shared key of the link: `link.key` (hex) or the hex file `link.key_file`.
pub fn link_key(cfg: &Config) -> Result<Vec<u8>, AppError> {
    let text = if !cfg.link.key.is_empty() {
        cfg.link.key.clone()
    } else if !cfg.link.key_file.is_empty() {
        std::fs::read_to_string(&cfg.link.key_file)
            .map_err(|e| AppError::Key(format!("link.key_file {}: {e}", cfg.link.key_file)))?
    } else {
        return Err(AppError::Key(
            "set link.key or link.key_file (hex) to talk to a board".into(),
        ));
    };
    let mut buf = [0u8; 64];
    let n = protocol::auth::parse_hex_key(&text, &mut buf).ok_or_else(|| {
        AppError::Key("link key: expected an even number of hex digits (at most 128)".into())
    })?;
    if n < 16 {
        return Err(AppError::Key(format!(
            "link key: {n} bytes is too short (at least 16)"
        )));
    }
    Ok(buf[..n].to_vec())
}

/// The robot of a configuration as URDF: the kinematic chain with its limits and the
/// collision geometry of the scene's robot parts.
pub fn urdf(cfg: &Config) -> Result<String, AppError> {
    model(cfg)?;
    let mut g = cfg.scene.robot.clone();
    g.model = cfg.robot;
    collision::robot::robot_urdf(&g, "ctbot", true)
        .map_err(|e| AppError::Scene(SceneError::from(e)))
}
