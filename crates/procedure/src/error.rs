//! What can stop a procedure run.

use std::path::PathBuf;

/// What can stop a procedure run.
#[derive(Debug, thiserror::Error)]
pub enum ProcedureError {
    /// Reading a scan or a label map.
    #[error(transparent)]
    Import(#[from] imaging::ImportError),
    /// The DICOM node or the transfer.
    #[error("DICOM: {0}")]
    Dicom(#[from] dicom_node::NodeError),
    /// A folder or file.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The error.
        source: std::io::Error,
    },
    /// The node did not hand on the series sent.
    #[error("series {uid} was not handed on by the node: {detail}")]
    NotReceived {
        /// The series.
        uid: String,
        /// What the node reported instead.
        detail: String,
    },
    /// The target label is empty.
    #[error("{path}: no voxel with label {label}")]
    EmptyTarget {
        /// The label map.
        path: PathBuf,
        /// The label.
        label: u32,
    },
    /// Planning failed or found no path.
    #[error("planning: {0}")]
    Plan(String),
    /// The simulated robot (the twin) could not be built.
    #[error("the simulated robot: {0}")]
    Robot(String),
    /// No needle in the check scans of a checkpoint.
    #[error("seed {seed}: no needle found in two check scans at depth {depth_mm:.0} mm")]
    NoNeedle {
        /// The run's seed.
        seed: u64,
        /// The commanded depth (mm).
        depth_mm: f64,
    },
    /// The breathing patient: its settings, its trace, or a gate that did not open.
    #[error("breathing: {0}")]
    Breathing(String),
}

/// Results of this module.
pub type Result<T> = std::result::Result<T, ProcedureError>;
