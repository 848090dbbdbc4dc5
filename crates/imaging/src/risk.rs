//! The planner's structures and its risk model.
//!
//! Every structure the needle must keep away from is a [`RiskStructure`]: a mask on the
//! CT grid, a clearance and a [`Rule`]. The needle's *tube* (its radius plus the
//! structure's clearance) may not meet a hard structure; a fissure may be crossed only
//! when no path avoids every fissure (the plan is then flagged); soft structures are
//! reported (their distance) and priced in the risk score.
//!
//! Default rules of the automatic structures ([`crate::anatomy`]) and of the files the
//! user gives (clearances in mm, configurable in [`StructureRules`]):
//!
//! | structure | rule | clearance |
//! |---|---|---|
//! | mediastinum (heart, great vessels, esophagus) | hard | 3 |
//! | airways (trachea, bronchi) | hard | 3 |
//! | vessels >= 3 mm | hard | 2 |
//! | vessels 1.5-3 mm | soft (distance, risk) | - |
//! | fissures | hard unless the only way (flagged) | 1 |
//! | bullae | hard | 2 |
//! | emphysema | soft (length of path within 10 mm) | - |
//! | ITA corridor | hard | 0 (the corridor is its own margin) |
//! | intercostal bundles | hard | 0 (the band is its own margin) |
//! | spinal canal | hard | 5 |
//! | scapulae, sternum | bone (the planner's bone clearance) | - |
//! | a user's organ at risk | hard | 2 (per organ in the config) |
//!
//! **Risk score** ([`RiskScore`]): two indices in [0, 1], each `1 - exp(-sum of
//! weighted factors)`, a ranking aid, not a calibrated probability. The factors are
//! those the CT-guided lung biopsy literature associates with each complication (e.g.
//! the meta-analysis of Heerink et al., Eur Radiol 2017, and the reviews it pools);
//! the weights are this project's, chosen so that one typical bad factor (2 cm more
//! aerated lung, a second pleural puncture, 30 deg off perpendicular, emphysema along 1
//! cm of the path) weighs about the same:
//! - pneumothorax: `0.05 / cm` of aerated lung traversed, `0.5` per pleural puncture
//!   beyond the first, `0.5` per fissure crossed, `0.02 / deg` of incidence beyond 10
//!   deg from perpendicular to the pleura, `0.05 / mm` of path within 10 mm of
//!   emphysema;
//! - haemorrhage: `0.05 / cm` of aerated lung traversed, `0.3 x max(0, 5 - d)` for the
//!   distance `d` (mm) of the path to a 1.5-3 mm vessel, `0.3 x max(0, 5 - d)` for a >= 3
//!   mm vessel beyond its clearance.

use crate::volume::Mask;
use serde::{Deserialize, Serialize};

/// What a structure means to a path.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    /// The tube may not meet it.
    Hard,
    /// Hard, unless no path avoids every fissure (then flagged).
    Fissure,
    /// Reported and priced, never refused.
    Soft,
}

/// A structure the planner checks.
#[derive(Clone, Debug)]
pub struct RiskStructure {
    /// Its name (the anatomy's, or the segment's from a file).
    pub name: String,
    /// Its voxels on the CT grid.
    pub mask: Mask,
    /// Distance the needle's surface keeps from it (mm).
    pub clearance_mm: f64,
    /// What it means to a path.
    pub rule: Rule,
    /// Whether it was found in the CT (the anatomy) rather than given as a file.
    pub automatic: bool,
}

/// Rules of the automatic structures (`[plan.structures]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StructureRules {
    /// Mediastinum clearance (mm). Default 3.
    pub mediastinum_mm: f64,
    /// Airway clearance (mm). Default 3.
    pub airways_mm: f64,
    /// Clearance of vessels of 3 mm or more (mm). Default 2.
    pub vessels_mm: f64,
    /// Fissure clearance (mm). Default 1.
    pub fissures_mm: f64,
    /// Bulla clearance (mm). Default 2.
    pub bullae_mm: f64,
    /// Spinal canal clearance (mm). Default 5.
    pub spinal_canal_mm: f64,
    /// Default clearance of a user's organ at risk (mm). Default 2.
    pub organ_at_risk_mm: f64,
}

impl Default for StructureRules {
    fn default() -> Self {
        Self {
            mediastinum_mm: 3.0,
            airways_mm: 3.0,
            vessels_mm: 2.0,
            fissures_mm: 1.0,
            bullae_mm: 2.0,
            spinal_canal_mm: 5.0,
            organ_at_risk_mm: 2.0,
        }
    }
}

/// The risk factors of one path and the two indices built from them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RiskScore {
    /// Pneumothorax index (0..1, higher is worse).
    pub pneumothorax: f64,
    /// Haemorrhage index (0..1, higher is worse).
    pub haemorrhage: f64,
}

/// The factors the indices are built from.
#[derive(Clone, Copy, Debug, Default)]
pub struct RiskFactors {
    /// Aerated lung traversed (mm).
    pub lung_mm: f64,
    /// Pleural punctures.
    pub pleural_crossings: usize,
    /// Fissures crossed.
    pub fissures_crossed: usize,
    /// Angle between the needle and the pleural normal where it enters the lung (deg;
    /// 0 = perpendicular).
    pub pleural_incidence_deg: f64,
    /// Path length within 10 mm of emphysema (mm).
    pub emphysema_mm: f64,
    /// Distance between the needle's surface and the nearest 1.5-3 mm vessel (mm).
    pub small_vessel_mm: f64,
    /// Distance between the needle's surface and the nearest >= 3 mm vessel beyond its
    /// clearance (mm).
    pub large_vessel_mm: f64,
}

impl RiskScore {
    /// The indices of `f` (see the module documentation).
    pub fn of(f: &RiskFactors) -> RiskScore {
        let idx = |s: f64| 1.0 - (-s).exp();
        let ptx = 0.05 * f.lung_mm / 10.0
            + 0.5 * f.pleural_crossings.saturating_sub(1) as f64
            + 0.5 * f.fissures_crossed as f64
            + 0.02 * (f.pleural_incidence_deg - 10.0).max(0.0)
            + 0.05 * f.emphysema_mm;
        let bleed = 0.05 * f.lung_mm / 10.0
            + 0.3 * (5.0 - f.small_vessel_mm).max(0.0)
            + 0.3 * (5.0 - f.large_vessel_mm).max(0.0);
        RiskScore {
            pneumothorax: idx(ptx),
            haemorrhage: idx(bleed),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_indices_grow_with_their_factors() {
        let base = RiskFactors {
            lung_mm: 20.0,
            pleural_crossings: 1,
            small_vessel_mm: 10.0,
            large_vessel_mm: 10.0,
            ..RiskFactors::default()
        };
        let r0 = RiskScore::of(&base);
        let worse = [
            RiskFactors {
                lung_mm: 60.0,
                ..base
            },
            RiskFactors {
                pleural_crossings: 2,
                ..base
            },
            RiskFactors {
                pleural_incidence_deg: 50.0,
                ..base
            },
            RiskFactors {
                emphysema_mm: 10.0,
                ..base
            },
        ];
        for w in worse {
            assert!(RiskScore::of(&w).pneumothorax > r0.pneumothorax);
        }
        let near = RiskFactors {
            small_vessel_mm: 1.0,
            ..base
        };
        assert!(RiskScore::of(&near).haemorrhage > r0.haemorrhage);
        assert!(r0.pneumothorax > 0.0 && r0.pneumothorax < 1.0);
    }
}
