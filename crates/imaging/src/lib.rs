//! From a CT scan to a planned needle path.
//!
//! - [`volume`]: the volume type on a grid in patient coordinates (LPS, mm).
//! - [`io`]: DICOM series, NRRD and NIfTI import (and writers used for test data).
pub mod io;
pub mod volume;

pub use io::{ImportError, load_ct, load_labels};
pub use volume::{Grid, Mask, Volume};
pub mod morph;
pub mod synth;
