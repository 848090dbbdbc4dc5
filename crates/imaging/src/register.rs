//! Rigid robot-to-CT registration from paired points.
//!
//! At the bedside the needle tip touches fiducials on the patient or the frame; the tip
//! position comes from FK of the measured joints (robot base frame, m), and the same
//! fiducials are picked in the image (LPS, mm). The rigid transform
//!
//! ```text
//! p_base [m] = R * p_LPS [mm] / 1000 + t        p_LPS = 1000 * R^T (p_base - t)
//! ```
//!
//! minimises the sum of squared residuals (Horn / Umeyama without scale: SVD of the
//! cross-covariance, `R = U diag(1, 1, det(U V^T)) V^T`, which excludes reflections).
//! Reported: the fiducial registration error (FRE, RMS of the residuals), the
//! leave-one-out target registration error estimate (each point predicted by the
//! registration of the others; RMS) and outliers (leave-one-out error above
//! `outlier_factor` times the median and above `outlier_min_mm`).

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// A rigid transform LPS (mm) -> robot base (m) with its quality.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Registration {
    /// Rotation base <- LPS (row-major 3x3).
    pub rotation: [[f64; 3]; 3],
    /// Translation (m).
    pub translation: [f64; 3],
    /// Fiducial registration error (RMS, mm).
    pub fre_mm: f64,
    /// Residual per point (mm).
    pub residuals_mm: Vec<f64>,
    /// Leave-one-out error per point (mm).
    pub loo_errors_mm: Vec<f64>,
    /// Leave-one-out target registration error estimate (RMS, mm); `None` with 3 points.
    pub tre_loo_mm: Option<f64>,
    /// Indices of suspected outliers.
    pub outliers: Vec<usize>,
}

/// Settings of [`register_points`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RegisterOptions {
    /// Smallest spread of the image points off their best-fit line (mm) (the second
    /// singular value of the centred points over sqrt(n)). Default 5.
    pub min_spread_mm: f64,
    /// Outlier: leave-one-out error above this times the median. Default 3.
    pub outlier_factor: f64,
    /// Outlier: and above this (mm). Default 2.
    pub outlier_min_mm: f64,
}

impl Default for RegisterOptions {
    fn default() -> Self {
        Self {
            min_spread_mm: 5.0,
            outlier_factor: 3.0,
            outlier_min_mm: 2.0,
        }
    }
}

/// Why a point set cannot be registered.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RegistrationError {
    /// Fewer than three pairs.
    #[error("registration needs at least 3 point pairs, got {0}")]
    TooFewPoints(usize),
    /// The two lists differ in length.
    #[error("{robot} robot points but {image} image points")]
    CountMismatch {
        /// Robot points.
        robot: usize,
        /// Image points.
        image: usize,
    },
    /// A coordinate is NaN or infinite.
    #[error("point {0} has a non-finite coordinate")]
    NonFinite(usize),
    /// The points are (nearly) collinear: the rotation about their line is undetermined.
    #[error(
        "the fiducials are collinear (spread {spread_mm:.2} mm off their line, at least {min_mm} mm needed)"
    )]
    Collinear {
        /// The spread found (mm).
        spread_mm: f64,
        /// The required spread (mm).
        min_mm: f64,
    },
    /// The SVD did not converge.
    #[error("the SVD of the cross-covariance did not converge")]
    Svd,
    /// Some fiducials disagree with the others ([`register_fiducials`]).
    #[error(
        "fiducials {indices:?} (0-based, in file order) look wrong (leave-one-out errors {loo:?} mm): re-pick or re-touch them",
        loo = rounded(loo_errors_mm)
    )]
    Outliers {
        /// The outliers (0-based, in the order given).
        indices: Vec<usize>,
        /// Every fiducial's leave-one-out error (mm).
        loo_errors_mm: Vec<f64>,
    },
}

fn rounded(v: &[f64]) -> Vec<f64> {
    v.iter().map(|e| (e * 100.0).round() / 100.0).collect()
}

impl Registration {
    /// The rotation as a matrix.
    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|r, c| self.rotation[r][c])
    }

    /// Maps an LPS point (mm) to the robot base frame (m).
    pub fn to_base(&self, p_lps_mm: &Vector3<f64>) -> Vector3<f64> {
        self.rotation_matrix() * (p_lps_mm * 1e-3) + Vector3::from(self.translation)
    }
}

fn fit(
    base_m: &[Vector3<f64>],
    lps_mm: &[Vector3<f64>],
) -> Result<(Rotation3<f64>, Vector3<f64>), RegistrationError> {
    let a: Vec<Vector3<f64>> = lps_mm.iter().map(|p| p * 1e-3).collect();
    kinematics::math::rigid_fit(&a, base_m).ok_or(RegistrationError::Svd)
}

/// Registers image points (LPS mm) to robot points (base frame m), pair by pair.
pub fn register_points(
    base_m: &[Vector3<f64>],
    lps_mm: &[Vector3<f64>],
    o: &RegisterOptions,
) -> Result<Registration, RegistrationError> {
    if base_m.len() != lps_mm.len() {
        return Err(RegistrationError::CountMismatch {
            robot: base_m.len(),
            image: lps_mm.len(),
        });
    }
    let n = base_m.len();
    if n < 3 {
        return Err(RegistrationError::TooFewPoints(n));
    }
    for i in 0..n {
        if !(base_m[i].iter().all(|v| v.is_finite()) && lps_mm[i].iter().all(|v| v.is_finite())) {
            return Err(RegistrationError::NonFinite(i));
        }
    }
    let c = lps_mm.iter().sum::<Vector3<f64>>() / n as f64;
    let mut cov = Matrix3::zeros();
    for p in lps_mm {
        cov += (p - c) * (p - c).transpose();
    }
    let mut ev = cov.symmetric_eigenvalues().as_slice().to_vec();
    ev.sort_by(f64::total_cmp);
    let spread = (ev[1].max(0.0) / n as f64).sqrt();
    if spread < o.min_spread_mm {
        return Err(RegistrationError::Collinear {
            spread_mm: spread,
            min_mm: o.min_spread_mm,
        });
    }
    let (rot, t) = fit(base_m, lps_mm)?;
    let residuals_mm: Vec<f64> = (0..n)
        .map(|i| (rot * (lps_mm[i] * 1e-3) + t - base_m[i]).norm() * 1e3)
        .collect();
    let fre_mm = (residuals_mm.iter().map(|r| r * r).sum::<f64>() / n as f64).sqrt();
    let mut loo_errors_mm = Vec::with_capacity(n);
    for i in 0..n {
        let keep = |v: &[Vector3<f64>]| -> Vec<Vector3<f64>> {
            v.iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, p)| *p)
                .collect()
        };
        let (bi, li) = (keep(base_m), keep(lps_mm));
        let e = match fit(&bi, &li) {
            Ok((r, tt)) => (r * (lps_mm[i] * 1e-3) + tt - base_m[i]).norm() * 1e3,
            Err(_) => f64::INFINITY,
        };
        loo_errors_mm.push(e);
    }
    let tre_loo_mm =
        (n > 3).then(|| (loo_errors_mm.iter().map(|r| r * r).sum::<f64>() / n as f64).sqrt());
    let mut sorted = loo_errors_mm.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[n / 2];
    let outliers = if n > 3 {
        (0..n)
            .filter(|&i| {
                loo_errors_mm[i] > o.outlier_factor * median && loo_errors_mm[i] > o.outlier_min_mm
            })
            .collect()
    } else {
        Vec::new()
    };
    let m = rot.matrix();
    Ok(Registration {
        rotation: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])),
        translation: [t.x, t.y, t.z],
        fre_mm,
        residuals_mm,
        loo_errors_mm,
        tre_loo_mm,
        outliers,
    })
}

/// [`register_points`] with the default options, refused with
/// [`RegistrationError::Outliers`] when a fiducial is an outlier: the registration a
/// session may use (`ctbot register`, `ctbot plan --registration`).
pub fn register_fiducials(
    base_m: &[Vector3<f64>],
    lps_mm: &[Vector3<f64>],
) -> Result<Registration, RegistrationError> {
    let r = register_points(base_m, lps_mm, &RegisterOptions::default())?;
    if r.outliers.is_empty() {
        Ok(r)
    } else {
        Err(RegistrationError::Outliers {
            indices: r.outliers,
            loo_errors_mm: r.loo_errors_mm,
        })
    }
}
