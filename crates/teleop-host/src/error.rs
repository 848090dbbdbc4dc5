//! The host's error type: why a job (scene, board, session, plan, replay) failed.

use crate::recording::RecordError;
use collision::scene::SceneError;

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
    /// The configuration does not resolve.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// A replay input is inconsistent.
    #[error("replay: {0}")]
    Replay(String),
    /// The CT patient could not be built (the message names the file).
    #[error("CT patient {path}: {message}")]
    Ct {
        /// The scan or label map.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// A server of the session (OpenIGTLink, live view) did not start.
    #[error("{0}")]
    Serve(String),
}
