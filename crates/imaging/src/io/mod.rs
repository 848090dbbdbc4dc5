//! Reading CT volumes and label maps: DICOM series ([`dicom`]), NRRD ([`nrrd`]) and
//! NIfTI-1 ([`nifti`]), all into one [`Volume`] in LPS mm.

pub mod dicom;
pub mod nifti;
pub mod nrrd;

use crate::volume::Volume;
use indicatif::ProgressBar;
use std::path::{Path, PathBuf};

/// Why a volume could not be imported. Every variant names the file (or folder) at
/// fault; nothing is guessed and no partial volume is returned.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The file or folder could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The path is neither a folder (DICOM series) nor an `.nrrd`/`.nhdr`/`.nii`/`.nii.gz` file.
    #[error(
        "{path}: unknown volume format (expected a DICOM folder, .nrrd, .nhdr, .nii or .nii.gz)"
    )]
    UnknownFormat {
        /// The path.
        path: PathBuf,
    },
    /// A DICOM file could not be parsed.
    #[error("{path}: not a readable DICOM file: {message}")]
    Dicom {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// A required DICOM attribute is absent or malformed.
    #[error("{path}: attribute {attribute} is missing or malformed")]
    MissingAttribute {
        /// The file.
        path: PathBuf,
        /// The attribute's keyword.
        attribute: &'static str,
    },
    /// The folder holds no DICOM image.
    #[error("{path}: no DICOM image files in this folder")]
    NoImages {
        /// The folder.
        path: PathBuf,
    },
    /// The requested series is not in the folder.
    #[error("{path}: no series with SeriesInstanceUID {uid} (found: {available})")]
    SeriesNotFound {
        /// The folder.
        path: PathBuf,
        /// The requested UID.
        uid: String,
        /// The UIDs present with their slice counts.
        available: String,
    },
    /// The series is not a CT.
    #[error("{path}: modality {modality} is not CT")]
    NotCt {
        /// The first file of the series.
        path: PathBuf,
        /// The file's Modality.
        modality: String,
    },
    /// The pixel data is compressed with a transfer syntax this build does not decode.
    #[error(
        "{path}: transfer syntax {uid} is not supported (uncompressed little/big endian only); decompress the series first, e.g. with `gdcmconv --raw`"
    )]
    UnsupportedTransferSyntax {
        /// The file.
        path: PathBuf,
        /// The transfer syntax UID.
        uid: String,
    },
    /// Slices of the series differ in rows/columns, pixel spacing or orientation.
    #[error("{path}: {what} {found} differs from the series' {expected}")]
    MixedSlices {
        /// The odd file.
        path: PathBuf,
        /// What differs (size, pixel spacing, orientation).
        what: &'static str,
        /// The value of the first slice.
        expected: String,
        /// The value in this file.
        found: String,
    },
    /// Two slices at the same position.
    #[error("{path}: same slice position as {other}")]
    DuplicateSlice {
        /// One file.
        path: PathBuf,
        /// The other file.
        other: PathBuf,
    },
    /// A gap of a whole number of slices in the series.
    #[error(
        "{path}: {missing} slice(s) missing before this file (gap {gap_mm:.3} mm, spacing {spacing_mm:.3} mm)"
    )]
    MissingSlices {
        /// The file after the gap.
        path: PathBuf,
        /// Number of missing slices.
        missing: usize,
        /// The gap (mm).
        gap_mm: f64,
        /// The series' slice spacing (mm).
        spacing_mm: f64,
    },
    /// Slice spacing that is not constant.
    #[error(
        "{path}: slice spacing {found_mm:.3} mm before this file, the series' is {expected_mm:.3} mm"
    )]
    UnevenSpacing {
        /// The file after the odd gap.
        path: PathBuf,
        /// The series' spacing (mm).
        expected_mm: f64,
        /// The spacing found (mm).
        found_mm: f64,
    },
    /// The slice positions do not move along the slice normal (a tilted gantry).
    #[error(
        "{path}: gantry tilt of {angle_deg:.2} deg (slices shift off their normal); resample the series to an untilted grid first"
    )]
    GantryTilt {
        /// The last file of the series.
        path: PathBuf,
        /// The angle between the slice normal and the slice stacking direction (deg).
        angle_deg: f64,
    },
    /// Pixel decoding failed.
    #[error("{path}: cannot decode the pixel data: {message}")]
    Pixels {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// A malformed NRRD or NIfTI file, or one that is not a 3D scalar volume.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// Reads a CT: a DICOM folder (the series with the most slices unless `series` names
/// one), an `.nrrd`/`.nhdr` or a `.nii`/`.nii.gz` file. Values are HU.
pub fn load_ct(
    path: &Path,
    series: Option<&str>,
    progress: &ProgressBar,
) -> Result<Volume, ImportError> {
    load_ct_frame(path, series, progress).map(|(v, _)| v)
}

/// [`load_ct`] with the scan's DICOM FrameOfReferenceUID (`None` for NRRD and NIfTI,
/// which carry none): what a DICOM SEG or RTSTRUCT must refer to.
pub fn load_ct_frame(
    path: &Path,
    series: Option<&str>,
    progress: &ProgressBar,
) -> Result<(Volume, Option<String>), ImportError> {
    let name = path.to_string_lossy().to_ascii_lowercase();
    if path.is_dir() {
        dicom::read_series(path, series, progress).map(|s| (s.volume, s.frame_of_reference))
    } else if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
        nrrd::read_nrrd(path).map(|v| (v, None))
    } else if name.ends_with(".nii") || name.ends_with(".nii.gz") {
        nifti::read_nifti(path).map(|v| (v, None))
    } else if !path.exists() {
        Err(ImportError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or folder"),
        })
    } else {
        Err(ImportError::UnknownFormat {
            path: path.to_path_buf(),
        })
    }
}

/// Reads a label map (`.nrrd`, `.nhdr`, `.nii`, `.nii.gz`; integer labels, 0 = none).
pub fn load_labels(path: &Path) -> Result<Volume, ImportError> {
    let name = path.to_string_lossy().to_ascii_lowercase();
    if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
        nrrd::read_nrrd(path)
    } else if name.ends_with(".nii") || name.ends_with(".nii.gz") {
        nifti::read_nifti(path)
    } else {
        Err(ImportError::UnknownFormat {
            path: path.to_path_buf(),
        })
    }
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ImportError + '_ {
    move |source| ImportError::Io {
        path: path.to_path_buf(),
        source,
    }
}
