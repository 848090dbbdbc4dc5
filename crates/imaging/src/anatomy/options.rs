//! The settings of the thoracic structures.

use serde::{Deserialize, Serialize};

/// Vessel diameter (mm) per mm of the scale of the strongest vesselness response (the
/// phantom's calibration: a cylinder of diameter d peaks near sigma = d / 2.8).
pub const DIAMETER_PER_SIGMA: f64 = 2.8;

/// Settings of [`super::thoracic_structures`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnatomyOptions {
    /// Whether the structures are found at all. Default true.
    pub enabled: bool,
    /// Airway lumen threshold (HU). Default -950.
    pub airway_hu: f32,
    /// How far from the skin the chest wall ends the mediastinum forward (mm). Default 10.
    pub chest_wall_mm: f64,
    /// Soft tissue this close to the airways is mediastinum (mm). Default 15.
    pub peritracheal_mm: f64,
    /// Vesselness scales (mm). Default [0.6, 1.0, 1.6, 2.5].
    pub vessel_scales_mm: Vec<f64>,
    /// Vesselness threshold (0..1). Default 0.15.
    pub vessel_threshold: f32,
    /// Darkest voxel that may be vessel (HU). Default -650.
    pub vessel_min_hu: f32,
    /// Frangi's structure constant (HU, after sigma^2 scaling). Default 60.
    pub vessel_c: f32,
    /// Fissure scale (mm). Default 1.0.
    pub fissure_sigma_mm: f64,
    /// Plate-ness threshold (0..1). Default 0.35.
    pub fissure_threshold: f32,
    /// Smallest fissure sheet (ml). Default 0.5.
    pub fissure_min_ml: f64,
    /// Emphysema threshold (HU). Default -950.
    pub emphysema_hu: f32,
    /// Smallest bulla (ml). Default 1.
    pub bulla_min_ml: f64,
    /// Width of the parasternal ITA corridor from the sternal edge (mm). Default 20.
    pub ita_width_mm: f64,
    /// Height of the intercostal bundle under each rib (mm). Default 4.
    pub intercostal_mm: f64,
}

impl Default for AnatomyOptions {
    fn default() -> Self {
        Self {
            enabled: true,
            airway_hu: -950.0,
            chest_wall_mm: 10.0,
            peritracheal_mm: 15.0,
            vessel_scales_mm: vec![0.6, 1.0, 1.6, 2.5],
            vessel_threshold: 0.15,
            vessel_min_hu: -650.0,
            vessel_c: 60.0,
            fissure_sigma_mm: 1.0,
            fissure_threshold: 0.35,
            fissure_min_ml: 0.5,
            emphysema_hu: -950.0,
            bulla_min_ml: 1.0,
            ita_width_mm: 20.0,
            intercostal_mm: 4.0,
        }
    }
}
