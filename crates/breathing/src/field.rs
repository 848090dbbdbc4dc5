//! The chest's displacement for a breathing amplitude `s` (the trace's value), in the
//! CT's LPS frame (mm): the lungs move cranio-caudally most (inferiorly on inspiration,
//! -z), growing from the apex to the diaphragm's dome, antero-posteriorly less (the lower
//! lobes forward, -y), laterally least (outward); the chest wall's skin rises
//! antero-posteriorly by a few mm.
//!
//! `w(z)` = smoothstep of the height between the apex (0) and the dome (1):
//!
//! ```text
//! dz = -s (cc_apex + (cc_dome - cc_apex) w(z))
//! dy = -s ap_dome w(z)
//! dx = s lr_dome w(z) sign(x - midline_x)
//! skin: dy = -s skin_ap
//! ```
//!
//! Defaults: 15 mm cranio-caudal at the dome, 2 mm at the apex, 5 mm antero-posterior and
//! 2 mm lateral at the dome, 4 mm at the skin: the ranges the literature reports for
//! free breathing (lower-lobe nodules 10-20 mm cranio-caudal, up to 35 mm; a few mm in the
//! upper lobes). Limits: inhale and exhale follow the same path (no hysteresis); no
//! cardiac motion; the field is smooth, so it does not slide the lung along the chest
//! wall.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// The displacement field's parameters (mm, LPS).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionField {
    /// z of the lung apex (mm).
    pub apex_z: f64,
    /// z of the diaphragm's dome at end-expiration (mm).
    pub dome_z: f64,
    /// x of the midline (mm).
    pub midline_x: f64,
    /// Cranio-caudal motion at the apex for `s = 1` (mm).
    pub cc_apex_mm: f64,
    /// Cranio-caudal motion at the dome for `s = 1` (mm).
    pub cc_dome_mm: f64,
    /// Antero-posterior motion at the dome (mm).
    pub ap_dome_mm: f64,
    /// Lateral motion at the dome (mm).
    pub lr_dome_mm: f64,
    /// The chest wall's skin, antero-posterior (mm).
    pub skin_ap_mm: f64,
}

impl Default for MotionField {
    fn default() -> Self {
        Self {
            apex_z: 780.0,
            dome_z: 540.0,
            midline_x: 0.0,
            cc_apex_mm: 2.0,
            cc_dome_mm: 15.0,
            ap_dome_mm: 5.0,
            lr_dome_mm: 2.0,
            skin_ap_mm: 4.0,
        }
    }
}

impl MotionField {
    /// The weight `w(z)` in [0, 1]: 0 at and above the apex, 1 at and below the dome.
    pub fn weight(&self, z: f64) -> f64 {
        let span = self.apex_z - self.dome_z;
        let u = if span.abs() > 1e-9 {
            ((self.apex_z - z) / span).clamp(0.0, 1.0)
        } else {
            1.0
        };
        u * u * (3.0 - 2.0 * u)
    }

    /// The displacement (mm) of the lung tissue at `p` (LPS mm) for amplitude `s`.
    pub fn displacement(&self, p: &Vector3<f64>, s: f64) -> Vector3<f64> {
        let w = self.weight(p.z);
        let side = if p.x >= self.midline_x { 1.0 } else { -1.0 };
        Vector3::new(
            s * self.lr_dome_mm * w * side,
            -s * self.ap_dome_mm * w,
            -s * (self.cc_apex_mm + (self.cc_dome_mm - self.cc_apex_mm) * w),
        )
    }

    /// The displacement (mm) of the chest wall's skin for amplitude `s`.
    pub fn skin_displacement(&self, s: f64) -> Vector3<f64> {
        Vector3::new(0.0, -s * self.skin_ap_mm, 0.0)
    }

    /// Checks the values.
    pub fn check(&self) -> Result<(), String> {
        let v = [
            self.apex_z,
            self.dome_z,
            self.midline_x,
            self.cc_apex_mm,
            self.cc_dome_mm,
            self.ap_dome_mm,
            self.lr_dome_mm,
            self.skin_ap_mm,
        ];
        if v.iter().any(|x| !x.is_finite()) {
            return Err("breathing field: every value must be finite".into());
        }
        if self.apex_z <= self.dome_z {
            return Err(format!(
                "breathing field: the apex (z {} mm) must lie above the dome (z {} mm)",
                self.apex_z, self.dome_z
            ));
        }
        if v[3..].iter().any(|x| *x < 0.0 || *x > 60.0) {
            return Err("breathing field: amplitudes must lie in [0, 60] mm".into());
        }
        Ok(())
    }
}
