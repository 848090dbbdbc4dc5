//! The host's side of a recorded procedure again, on its kept check scans.

use crate::error::{ProcedureError, Result};
use crate::host::Host;
use crate::record::ProcedureRecord;
use imaging::load_ct;
use imaging::needle::{NeedleOptions, NeedlePrior, locate_needle};
use indicatif::ProgressBar;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What a replay of a procedure found.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ReplayReport {
    /// Checkpoints replayed.
    pub checkpoints: usize,
    /// Largest distance between a recorded and a replayed tip (mm).
    pub max_tip_difference_mm: f64,
    /// Checkpoints whose replayed decision differs from the recorded one (indices).
    pub decisions_differing: Vec<usize>,
    /// Checkpoints whose replayed depth differs from the recorded one (indices).
    pub depths_differing: Vec<usize>,
}

/// Replays a procedure from its record and its check scans as the host's node stored
/// them (`scans/<SeriesInstanceUID>/`): the host's side again (localisation, target,
/// deviation, decision) on the same scans, with the differences to the record.
pub fn replay(rec: &ProcedureRecord, scans: &Path) -> Result<ReplayReport> {
    let mut host = Host::new(
        rec.plan,
        Vector3::from(rec.planned_target_lps_mm),
        rec.target_radius_mm,
        rec.policy.clone(),
    );
    let prior = NeedlePrior {
        entry_lps_mm: rec.plan.entry,
        target_lps_mm: rec.planned_target_lps_mm,
    };
    let mut report = ReplayReport {
        checkpoints: 0,
        max_tip_difference_mm: 0.0,
        decisions_differing: Vec::new(),
        depths_differing: Vec::new(),
    };
    for (i, c) in rec.checkpoints.iter().enumerate() {
        let depth = host.next_depths()[0];
        if (depth - c.commanded_depth_mm).abs() > 1e-6 {
            report.depths_differing.push(i);
        }
        host.depth_mm = c.commanded_depth_mm;
        let dir = scans.join(&c.scan.series_uid);
        let scan = load_ct(&dir, None, &ProgressBar::hidden())?;
        let det = locate_needle(&scan, Some(&prior), &NeedleOptions::default());
        if !det.found {
            return Err(ProcedureError::NoNeedle {
                seed: rec.seed,
                depth_mm: c.commanded_depth_mm,
            });
        }
        let v = |a: Option<[f64; 3]>| a.map(Vector3::from).unwrap_or_default();
        let det = if c.breath_shift_mm.is_some() {
            host.refer_back(&det, &v(c.tip_shift_mm), &v(c.skin_shift_mm))
        } else {
            det
        };
        host.relocate_target_moved(&scan, &v(c.breath_shift_mm));
        let dev = host.deviation(&det);
        let (decision, _) = host.decide(&det, &dev);
        let d = (Vector3::from(det.tip_lps_mm) - Vector3::from(c.detection.tip_lps_mm)).norm();
        report.max_tip_difference_mm = report.max_tip_difference_mm.max(d);
        if decision != c.decision {
            report.decisions_differing.push(i);
        }
        report.checkpoints += 1;
    }
    Ok(report)
}
