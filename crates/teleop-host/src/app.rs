//! The host's jobs, shared by the `ctbot` CLI and the system tests: build the scene,
//! start the simulated board, run a session, the demo and a replay.

use crate::config::Config;
use crate::cycle::Branch;
use crate::demo::{BiopsyPlan, Pilot, PilotReport, PlanOptions, RUL_TARGET, plan_biopsy};
pub use crate::error::AppError;
use crate::input::guard::{DeadmanSource, InputGuard};
use crate::link::LinkOptions;
use crate::recording::{JointState, SessionInfo, TeleopCycle, read_recording, topic};
pub use crate::serve::{DEFAULT_LIVE_ADDRESS, Serve, run_session, start_live, stream_recording};
use crate::session::{Mode, SessionOptions, SessionReport};
use crate::settings::Settings;
pub use crate::setup::{
    SessionScene, build_scene, build_session, build_session_scene, link_key, model, random_key,
    settings, start_sim_board,
};
use crate::slicer::Planner;
use collision::scene::{Scene, SceneError};
use kinematics::{JointVector, RobotModel, Vector3};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use teleop_core::gate::SceneGate;
use teleop_core::teleop::{CycleInput, Teleop};

/// What one session asks for besides the configuration.
pub struct SessionRun {
    /// Where the board is.
    pub mode: Mode,
    /// Recording file (None: no recording).
    pub record: Option<PathBuf>,
    /// Arm the board as soon as the link is up (scripted sessions).
    pub auto_arm: bool,
    /// Stop after this long (s).
    pub max_duration: f64,
    /// Print the status line to stderr.
    pub print_status: bool,
    /// Set to stop the session from another thread (Ctrl-C).
    pub stop: Arc<AtomicBool>,
}

/// Session options from the resolved settings, the scene, the link and the run.
pub fn session_options(
    settings: &Settings,
    scene: Arc<Scene>,
    link: LinkOptions,
    run: SessionRun,
) -> SessionOptions {
    SessionOptions {
        model: settings.model,
        teleop: settings.teleop,
        gate: SceneGate::new(scene, settings.margin),
        link,
        mode: run.mode,
        record: run.record,
        recorder: settings.recorder.clone(),
        auto_arm: run.auto_arm,
        max_duration: run.max_duration,
        print_status: run.print_status,
        divergence_threshold: settings.divergence_threshold,
        stop: run.stop,
        joint_speed: settings.joint_speed,
        ct_registration: None,
        live: None,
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
    run_demo_serving(cfg, record, print_status, stop, &Serve::default())
}

/// [`run_demo`] with the servers of `serve` (Slicer can watch, stop and take over).
pub fn run_demo_serving(
    cfg: &Config,
    record: Option<PathBuf>,
    print_status: bool,
    stop: Arc<AtomicBool>,
    serve: &Serve,
) -> Result<DemoOutcome, AppError> {
    let t0 = std::time::Instant::now();
    let settings = settings(cfg)?;
    let (scene, plan) = phantom_biopsy(cfg, &settings.model)?;
    fly(
        &settings,
        Planner::phantom(scene),
        plan,
        DemoRun {
            record,
            print_status,
            stop,
            ct_registration: None,
            serve: serve.clone(),
            t0,
        },
    )
}

/// The demo's scene (the configuration's, by default the MIRD phantom) and its plan to
/// the right-upper-lobe target; also the benches' starting point.
pub fn phantom_biopsy(
    cfg: &Config,
    model: &RobotModel,
) -> Result<(Arc<Scene>, BiopsyPlan), AppError> {
    let scene = build_scene(cfg)?;
    let plan = plan_biopsy(
        &scene,
        model,
        &Vector3::from(RUL_TARGET),
        &PlanOptions::default(),
    )
    .map_err(AppError::Plan)?;
    Ok((scene, plan))
}

/// How a planned demo session runs.
pub struct DemoRun {
    /// Recording file (None: no recording).
    pub record: Option<PathBuf>,
    /// Print the status line to stderr.
    pub print_status: bool,
    /// Set to stop the session from another thread (Ctrl-C).
    pub stop: Arc<AtomicBool>,
    /// The CT scan's placement, recorded in CT sessions.
    pub ct_registration: Option<crate::recording::CtRegistration>,
    /// The servers of the session (Slicer, the live view).
    pub serve: Serve,
    /// When the set-up (scene, planning) started.
    pub t0: std::time::Instant,
}

/// Runs the scripted operator on `plan` in the planner's scene: starts the real daemon
/// with its mock FPGA, pre-positions, aligns, inserts, retracts and records (Slicer's
/// TARGETING, if served, plans with `planner`).
pub fn fly(
    settings: &Settings,
    planner: Planner,
    plan: BiopsyPlan,
    run: DemoRun,
) -> Result<DemoOutcome, AppError> {
    let scene = planner.scene().clone();
    let model = settings.model;
    let mut gcfg = settings.guard.clone();
    gcfg.deadman = DeadmanSource::Key;
    let mut pilot = Pilot::new(model, &scene, plan.clone(), gcfg.scale, gcfg.deadzone)
        .map_err(AppError::Plan)?
        .roll_free(
            settings.teleop.solver == teleop_core::qp::Solver::Qp
                && settings.teleop.qp.task == teleop_core::qp::QpTask::Needle,
        );
    let setup_s = run.t0.elapsed().as_secs_f64();
    let key = random_key()?;
    let board = start_sim_board(&key)?;
    let link = settings.link_options(board.local_addr().to_string(), key);
    let mut opts = session_options(
        settings,
        scene.clone(),
        link,
        SessionRun {
            mode: Mode::Sim,
            record: run.record,
            auto_arm: true,
            max_duration: 120.0,
            print_status: run.print_status,
            stop: run.stop,
        },
    );
    opts.ct_registration = run.ct_registration;
    let session = run_session(opts, &mut pilot, InputGuard::new(gcfg), planner, &run.serve)?;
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
    /// The cycle (`/teleop/cycle` index) where the largest difference was first seen;
    /// `None` when every cycle matched exactly.
    pub worst_cycle: Option<u64>,
    /// Cycles of the law that re-started from the measured configuration first, as the
    /// session did (`reseed_q`: an arm acknowledged, a setpoint refused).
    pub reseeds: usize,
    /// Cycles missing from the recording (the recorder dropped them, queue full); the
    /// replay re-starts at the recorded command after each gap.
    pub missing: u64,
    /// The replayed commanded configurations.
    pub q: Vec<JointVector>,
}

/// Replays a recording: the recorded loop inputs (`/teleop/cycle`) drive the loop from
/// the recorded start configuration (`/session/info`) on the configured scene, and the
/// commanded joints are compared with the recorded ones (`/joints/commanded`).
/// Each cycle runs the branch it ran in the session (`branch`): the law for `teleop`
/// (re-started first at `reseed_q` where the session re-started it from a measurement);
/// `follow` and `joint_move` cycles take the recorded command as they were.
pub fn replay(cfg: &Config, path: &Path) -> Result<ReplayOutcome, AppError> {
    let data = read_recording(path)?;
    let info = data
        .decode::<SessionInfo>(topic::SESSION)?
        .into_iter()
        .next()
        .map(|(_, m)| m)
        .ok_or_else(|| {
            AppError::Replay(format!(
                "{}: no /session/info message (not a ctbot session recording)",
                path.display()
            ))
        })?;
    let settings = settings(cfg)?;
    let model = settings.model;
    let scene = build_scene(cfg)?;
    let mut gate = SceneGate::new(scene, info.margin_m);
    let start = JointVector::from_column_slice(&info.start_q);
    let recorded: std::collections::BTreeMap<u64, JointVector> = data
        .decode::<JointState>(topic::JOINTS_COMMANDED)?
        .into_iter()
        .filter(|(_, m)| m.q.len() == 7)
        .map(|(t, m)| (t, JointVector::from_column_slice(&m.q)))
        .collect();
    let mut teleop = Teleop::new(model, settings.teleop, start);
    let mut out = Vec::new();
    let mut max_diff: f64 = 0.0;
    let mut worst_cycle = None;
    let mut reseeds = 0;
    let mut missing = 0;
    let mut previous: Option<u64> = None;
    // After a gap: the recorded command of the first cycle after it (the second one then
    // also gives the velocity the QP's acceleration limits start from).
    let mut resync: Option<Option<JointVector>> = None;
    let dt = settings.teleop.dt;
    for (t, c) in data.decode::<TeleopCycle>(topic::TELEOP_CYCLE)? {
        let rec_q = recorded.get(&t).copied();
        // Cycles the recorder dropped (queue full) leave a gap: the law cannot run across
        // it, so the replay re-starts at the recorded commands of the two cycles after it
        // (the position, then the velocity).
        let skipped = previous.map_or(0, |p| c.cycle.saturating_sub(p + 1));
        missing += skipped;
        if skipped > 0 {
            resync = Some(None);
        }
        previous = Some(c.cycle);
        let input = CycleInput {
            twist: c.twist,
            gamma: c.gamma,
            insert_steps: c.insert_steps,
            enabled: c.enabled,
        };
        let branch = Branch::from_name(&c.branch).ok_or_else(|| {
            AppError::Replay(format!("cycle {}: unknown branch {:?}", c.cycle, c.branch))
        })?;
        let q = match branch {
            Branch::Teleop if let (Some(first), Some(r)) = (resync, rec_q) => {
                match first {
                    None => {
                        teleop.reseed(&r);
                        resync = Some(Some(r));
                    }
                    Some(q0) => {
                        teleop.reseed_moving(&r, &((r - q0) / dt));
                        resync = None;
                    }
                }
                r
            }
            Branch::Teleop => {
                if let Some(r) = &c.reseed_q {
                    teleop.reseed(&JointVector::from_column_slice(r));
                    reseeds += 1;
                }
                teleop.cycle(&input, &mut gate).q
            }
            // Not the law: the command followed the measurement or a joint-space move;
            // take it from the recording as the session did.
            Branch::Follow | Branch::JointMove => {
                if let Some(r) = rec_q {
                    teleop.reseed(&r);
                }
                *teleop.q()
            }
        };
        if let Some(r) = rec_q {
            let d = (r - q).amax();
            if d > max_diff {
                max_diff = d;
                worst_cycle = Some(c.cycle);
            }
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
        worst_cycle,
        reseeds,
        missing,
        q: out,
    })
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
