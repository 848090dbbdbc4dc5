//! What every reader hands on: the error type and a segment before it meets the CT grid.

use crate::io::ImportError;
use crate::volume::Grid;
use nalgebra::Vector3;
use std::path::{Path, PathBuf};

/// Why a structure could not be loaded. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    /// The file could not be read as a volume.
    #[error(transparent)]
    Import(#[from] ImportError),
    /// No segment of that name.
    #[error("{path}: no segment named {asked:?}; the file has: {available}")]
    UnknownSegment {
        /// The file.
        path: PathBuf,
        /// The name asked for.
        asked: String,
        /// The names the file has.
        available: String,
    },
    /// A SEG or RTSTRUCT on another frame of reference than the CT.
    #[error(
        "{path}: frame of reference {file} is not the CT's ({ct}): the segmentation was made on another scan (or another registration of it); export it on this CT"
    )]
    FrameOfReference {
        /// The file.
        path: PathBuf,
        /// Its FrameOfReferenceUID.
        file: String,
        /// The CT's.
        ct: String,
    },
    /// A segment without a voxel inside the CT.
    #[error("{path}: segment {name:?} has no voxel inside the CT")]
    Empty {
        /// The file.
        path: PathBuf,
        /// The segment.
        name: String,
    },
    /// Several segments where one is needed (a target).
    #[error("{path}: {count} segments ({names}); name the target's, e.g. {path}:NAME")]
    Ambiguous {
        /// The file.
        path: PathBuf,
        /// How many.
        count: usize,
        /// Their names.
        names: String,
    },
    /// Malformed content.
    #[error("{path}: {message}")]
    Malformed {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// An occupancy on the source's own grid (255 = fully inside).
pub(super) struct Occupancy {
    pub(super) grid: Grid,
    pub(super) data: Vec<u8>,
}

/// A segment as read, before it meets the CT grid.
pub(super) enum Source {
    Grid(Occupancy),
    /// Closed planar contours (LPS mm) of an RTSTRUCT ROI.
    Contours(Vec<Vec<Vector3<f64>>>),
}

pub(super) fn malformed(path: &Path, m: impl Into<String>) -> LabelError {
    LabelError::Malformed {
        path: path.to_path_buf(),
        message: m.into(),
    }
}

/// Refuses a file on another frame of reference than the CT (when both carry one).
pub(super) fn check_frame(
    path: &Path,
    file: Option<String>,
    ct: Option<&str>,
) -> Result<(), LabelError> {
    match (file, ct) {
        (Some(f), Some(c)) if f != c => Err(LabelError::FrameOfReference {
            path: path.to_path_buf(),
            file: f,
            ct: c.to_string(),
        }),
        _ => Ok(()),
    }
}
