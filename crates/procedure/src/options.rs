//! What a procedure run is set up with: the scanner, the error sources, the host's rules,
//! the steps' durations and the breathing patient.

use crate::breath::BreathingOptions;
use crate::host::Policy;
use crate::scanner::ScannerSettings;
use crate::sim::ErrorModel;
use serde::{Deserialize, Serialize};

/// Durations of the procedure's steps (s), for its modelled time.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Timing {
    /// Aligning the guide to the planned line.
    pub align_s: f64,
    /// Insertion speed (mm/s).
    pub insert_mm_per_s: f64,
    /// Retraction speed (mm/s).
    pub retract_mm_per_s: f64,
    /// A check scan: table move, breath hold, scan, reconstruction, transfer.
    pub scan_s: f64,
    /// The operator's review of each decision.
    pub review_s: f64,
    /// A re-aim of the guide.
    pub reaim_s: f64,
}

impl Default for Timing {
    fn default() -> Self {
        Self {
            align_s: 30.0,
            insert_mm_per_s: 2.0,
            retract_mm_per_s: 5.0,
            scan_s: 25.0,
            review_s: 10.0,
            reaim_s: 5.0,
        }
    }
}

/// Everything a procedure run is set up with.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Options {
    /// The scanner.
    pub scanner: ScannerSettings,
    /// The error sources.
    pub errors: ErrorModel,
    /// The host's rules.
    pub policy: Policy,
    /// Step durations.
    pub timing: Timing,
    /// Margin of a check scan beyond the needle's expected extent in z (mm).
    pub scan_margin_mm: f64,
    /// A breathing patient (none: the patient holds still).
    #[serde(default)]
    pub breathing: Option<BreathingOptions>,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            scanner: ScannerSettings::default(),
            errors: ErrorModel::default(),
            policy: Policy::default(),
            timing: Timing::default(),
            scan_margin_mm: 8.0,
            breathing: None,
        }
    }
}
