//! What a procedure run records (`procedure.json`, `runs.json`): its scans, checkpoints
//! and outcome.

use crate::breath::BreathingRecord;
use crate::host::{Decision, Deviation, Line, Policy};
use imaging::needle::NeedleDetection;
use imaging::volume::Volume;
use serde::{Deserialize, Serialize};

/// Effective dose per DLP for the chest (mSv per mGy cm).
pub const CHEST_MSV_PER_MGY_CM: f64 = 0.014;

/// A scan's geometry and dose.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ScanRecord {
    /// SeriesInstanceUID.
    pub series_uid: String,
    /// Slices.
    pub slices: usize,
    /// z of the first and last slice centre (mm).
    pub z_range_mm: [f64; 2],
    /// Slice thickness (mm).
    pub slice_mm: f64,
    /// Scan length (cm): slices x thickness.
    pub length_cm: f64,
    /// CTDIvol (mGy).
    pub ctdi_mgy: f64,
    /// DLP (mGy cm).
    pub dlp_mgy_cm: f64,
    /// Seconds from the first C-STORE to the series handed on by the node.
    pub transfer_s: f64,
}

impl ScanRecord {
    /// The record of series `uid` scanning `vol` at CTDIvol `ctdi` (mGy), received in
    /// `transfer_s` seconds.
    pub fn of(uid: &str, vol: &Volume, ctdi: f64, transfer_s: f64) -> Self {
        let g = &vol.grid;
        let length_cm = g.dims[2] as f64 * g.spacing[2] / 10.0;
        Self {
            series_uid: uid.into(),
            slices: g.dims[2],
            z_range_mm: [
                g.origin.z,
                g.origin.z + g.spacing[2] * (g.dims[2] - 1) as f64,
            ],
            slice_mm: g.spacing[2],
            length_cm,
            ctdi_mgy: ctdi,
            dlp_mgy_cm: ctdi * length_cm,
            transfer_s,
        }
    }
}

/// One check scan and what followed it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Checkpoint {
    /// Depth commanded when the scan was taken (mm).
    pub commanded_depth_mm: f64,
    /// Whether this was the confirmation at the final depth.
    pub confirmation: bool,
    /// The scan.
    pub scan: ScanRecord,
    /// The needle found.
    pub detection: NeedleDetection,
    /// The target as found in this scan (LPS mm).
    pub target_lps_mm: [f64; 3],
    /// The deviation.
    pub deviation: Deviation,
    /// What the host did.
    pub decision: Decision,
    /// Truth (simulator): the tip's distance from the target when scanned (mm).
    pub true_tip_to_target_mm: f64,
    /// Truth (simulator): the found tip's distance from the real tip (mm).
    pub true_localisation_error_mm: f64,
    /// With tracking on a breathing patient: the target's predicted displacement at the
    /// scan (LPS mm) the host took off the target found (the detection and target above
    /// are referred back to end-expiration).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub breath_shift_mm: Option<[f64; 3]>,
    /// With tracking: the displacement taken off the tip found (the target's in the
    /// lung, the skin hole's in the chest wall; LPS mm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tip_shift_mm: Option<[f64; 3]>,
    /// With tracking: the skin hole's predicted displacement at the scan (LPS mm), taken
    /// off the skin hole found.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skin_shift_mm: Option<[f64; 3]>,
}

/// The result of one procedure (`procedure.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ProcedureRecord {
    /// The run's seed.
    pub seed: u64,
    /// Whether corrections were made.
    pub correction: bool,
    /// Whether the loop accepted a confirmation within [`crate::run::MAX_CHECK_SCANS`] check scans
    /// (otherwise it stopped there, the needle where it was).
    #[serde(default = "yes")]
    pub converged: bool,
    /// Truth: the final tip's distance from the (displaced) target centre (mm).
    pub tip_to_target_mm: f64,
    /// Check scans taken (intermediate and confirmation; the planning scan not counted).
    pub check_scans: usize,
    /// Dose-length product of the planning and the check scans (mGy cm).
    pub dlp_mgy_cm: f64,
    /// Effective dose (mSv): DLP x 0.014 (chest).
    pub effective_dose_msv: f64,
    /// Modelled procedure time from alignment to the accepted confirmation (s).
    pub duration_s: f64,
    /// Computer time of the run (s): rendering, transfer, localisation, decisions.
    pub compute_s: f64,
    /// Re-insertions made.
    pub reinsertions: usize,
    /// Re-aims made.
    pub adjustments: usize,
    /// Guide moves the robot could only make up to a joint limit (the planned pose is at
    /// the edge of its reach).
    #[serde(default)]
    pub moves_at_limit: usize,
    /// The planned line.
    pub plan: Line,
    /// Planned target (LPS mm).
    pub planned_target_lps_mm: [f64; 3],
    /// Planned depth (mm).
    pub planned_depth_mm: f64,
    /// Nodule radius the host searched with (mm).
    pub target_radius_mm: f64,
    /// The host's rules.
    pub policy: Policy,
    /// Every checkpoint.
    pub checkpoints: Vec<Checkpoint>,
    /// With breathing: the share of the run's time the gate was open.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gated_duty_cycle: Option<f64>,
    /// With breathing: time waited for the gate (s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_waited_s: Option<f64>,
    /// With breathing: the largest lateral force of the moving lung on the needle (N).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_lateral_force_n: Option<f64>,
    /// With breathing: the target's cranio-caudal peak-to-peak during the run (mm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_motion_mm: Option<f64>,
    /// With breathing: the rest (model, events, compliant hold).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub breathing: Option<BreathingRecord>,
}

fn yes() -> bool {
    true
}
