//! Starting and stopping the whole daemon (control loop + server), for the binary and
//! in-process for the host's simulation mode ([`start_sim`]).

use crate::clock::MockClock;
use crate::config::{Config, ConfigError};
use crate::control::Controller;
use crate::hal::Board;
use crate::mock::{MockBoard, MockHandle};
use crate::rt::{LoopEnd, LoopExit, LoopHandle, RtApplied, RtError, spawn_loop};
use crate::server::{ServerSetup, ServerShared, serve};
use crate::shared::{CommandSnapshot, LoopStatus, triple_buffer};
use kinematics::RobotModel;
use std::net::SocketAddr;
use std::sync::Arc;
use tokio::sync::watch;

/// Errors of starting the daemon.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// Invalid configuration or key.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The control loop could not start.
    #[error(transparent)]
    Rt(#[from] RtError),
    /// Binding the listen address failed.
    #[error("binding {addr}: {source}")]
    Bind {
        /// Address.
        addr: String,
        /// OS error.
        source: std::io::Error,
    },
    /// The server runtime could not start.
    #[error("starting the server runtime: {0}")]
    Runtime(std::io::Error),
    /// Calibrating the current sensors failed.
    #[error("calibrating current offsets: {0}")]
    Calibration(String),
}

/// A running daemon. Dropping it shuts it down too.
pub struct DaemonHandle<B> {
    addr: SocketAddr,
    shared: Arc<ServerShared>,
    shutdown: watch::Sender<bool>,
    server: Option<std::thread::JoinHandle<()>>,
    control: Option<LoopHandle<B>>,
    mock: Option<MockHandle>,
}

impl<B> DaemonHandle<B> {
    /// The bound address (useful with port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The latest status of the control loop.
    pub fn status(&self) -> LoopStatus {
        self.shared.status()
    }

    /// Server event counters (authentication failures, refused commands...).
    pub fn server(&self) -> &ServerShared {
        &self.shared
    }

    /// Fault injection / observation of the simulated board (sim mode only).
    pub fn mock(&self) -> Option<&MockHandle> {
        self.mock.as_ref()
    }

    /// Real-time measures in effect.
    pub fn rt(&self) -> RtApplied {
        self.control.as_ref().map(|c| c.rt).unwrap_or_default()
    }

    /// Waits up to `timeout` for the control loop to end on its own (a panic in the
    /// cycle, which has already cut the PWM); `None` while it runs.
    pub fn wait_loop_end(&self, timeout: std::time::Duration) -> Option<LoopEnd> {
        match &self.control {
            Some(c) => c.wait_end(timeout),
            None => {
                std::thread::sleep(timeout);
                None
            }
        }
    }

    /// Clean shutdown: stop the loop first (PWM zero, disable mask, Shutdown fault
    /// latched), then let every session send its final status and close, join every
    /// thread, and hand back the board (dropping it unmaps).
    pub fn shutdown(mut self) -> Option<LoopExit<B>> {
        self.stop_all()
    }

    fn stop_all(&mut self) -> Option<LoopExit<B>> {
        let exit = self.control.take().and_then(|c| c.stop());
        let _ = self.shutdown.send(true);
        if let Some(t) = self.server.take() {
            let _ = t.join();
        }
        exit
    }
}

impl<B> Drop for DaemonHandle<B> {
    fn drop(&mut self) {
        let _ = self.stop_all();
    }
}

/// The simulation side of a [`SimBoard`]: its fault-injection handle and the clock the
/// loop advances in lock-step.
pub struct SimParts {
    /// Fault injection / observation.
    pub handle: MockHandle,
    /// The plant's clock.
    pub clock: MockClock,
}

/// A simulated board for the daemon: its plant advances one control period per cycle.
pub fn sim_board(cfg: &Config) -> (SimBoard, SimParts) {
    sim_board_with_plant(cfg, Box::new(crate::mock::LumpedLoad))
}

/// A simulated board whose motors drive `plant`.
pub fn sim_board_with_plant(
    cfg: &Config,
    plant: Box<dyn crate::mock::Plant>,
) -> (SimBoard, SimParts) {
    let clock = MockClock::new(0);
    let board = MockBoard::with_plant(clock.clone(), cfg.mock.clone(), cfg.limit_wiring, plant);
    let handle = board.handle();
    (board, SimParts { handle, clock })
}

/// Starts the loop on `board` and the server on `cfg.server.bind`. Pass `sim` when
/// `board` is a [`SimBoard`] from [`sim_board`].
pub fn start<B: Board + Send + 'static>(
    cfg: &Config,
    key: Vec<u8>,
    mut board: B,
    sim: Option<SimParts>,
) -> Result<DaemonHandle<B>, DaemonError> {
    cfg.validate()?;
    if key.len() < protocol::auth::MIN_KEY_LEN {
        return Err(ConfigError::Key(format!(
            "{} bytes; at least {} required",
            key.len(),
            protocol::auth::MIN_KEY_LEN
        ))
        .into());
    }
    let std_listener =
        std::net::TcpListener::bind(&cfg.server.bind).map_err(|source| DaemonError::Bind {
            addr: cfg.server.bind.clone(),
            source,
        })?;
    let addr = std_listener
        .local_addr()
        .map_err(|source| DaemonError::Bind {
            addr: cfg.server.bind.clone(),
            source,
        })?;
    std_listener
        .set_nonblocking(true)
        .map_err(|source| DaemonError::Bind {
            addr: cfg.server.bind.clone(),
            source,
        })?;

    let mut ctl = Controller::new(cfg);
    ctl.calibrate_currents(&mut board)
        .map_err(|e| DaemonError::Calibration(e.to_string()))?;
    let (cmd_w, cmd_r) = triple_buffer(CommandSnapshot::default());
    let (st_w, st_r) = triple_buffer(LoopStatus::default());
    let (mock, plant_clock) = match sim {
        Some(p) => (Some(p.handle), Some(p.clock)),
        None => (None, None),
    };
    let control = spawn_loop(board, ctl, cfg.rt.clone(), cmd_r, st_w, plant_clock)?;

    let shared = ServerShared::new(
        ServerSetup {
            cfg: cfg.server.clone(),
            key,
            model: RobotModel::paper(),
            enabled_mask: cfg.control.enabled_mask,
            require_homing: cfg.control.require_homing,
            comm_timeout: std::time::Duration::from_secs_f64(cfg.control.comm_timeout_ms * 1e-3),
            setpoint_period_s: cfg.control.setpoint_period_ms * 1e-3,
            step_margin: cfg.control.step_margin,
        },
        cmd_w,
        st_r,
    );
    let (tx, rx) = watch::channel(false);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("hps-net")
        .enable_all()
        .build()
        .map_err(DaemonError::Runtime)?;
    let sh = shared.clone();
    let server = std::thread::Builder::new()
        .name("hps-server".into())
        .spawn(move || {
            rt.block_on(async move {
                match tokio::net::TcpListener::from_std(std_listener) {
                    Ok(l) => serve(sh, l, rx).await,
                    Err(e) => eprintln!("hps-controller: listener: {e}"),
                }
            });
            rt.shutdown_timeout(std::time::Duration::from_millis(200));
        })
        .map_err(DaemonError::Runtime)?;
    Ok(DaemonHandle {
        addr,
        shared,
        shutdown: tx,
        server: Some(server),
        control: Some(control),
        mock,
    })
}

/// The simulated board the daemon uses with `--fpga mock` and in [`start_sim`].
pub type SimBoard = MockBoard<MockClock>;

/// Starts the daemon in-process on the simulated board (1 kHz real-time loop, plant in
/// lock-step with the cycles), listening on
/// `bind` (e.g. "127.0.0.1:0"). The host's sim mode connects to
/// [`DaemonHandle::local_addr`] with [`protocol::client::Client`]. On a machine
/// without real-time scheduling start from [`Config::simulation`] (scheduling hiccups
/// would otherwise latch Watchdog / LoopOverrun faults).
pub fn start_sim(
    cfg: &Config,
    key: &[u8],
    bind: &str,
) -> Result<DaemonHandle<SimBoard>, DaemonError> {
    let mut cfg = cfg.clone();
    cfg.server.bind = bind.to_string();
    let (board, parts) = sim_board(&cfg);
    start(&cfg, key.to_vec(), board, Some(parts))
}
