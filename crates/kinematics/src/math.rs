//! The types every crate of the project speaks. One place says what a real number, a
//! joint vector, a pose and a Jacobian are.

/// The real number type of all kinematics (f64).
pub type Real = f64;

/// Number of joints of the robot (q1..q7).
pub const N_JOINTS: usize = 7;
/// Number of frames computed by forward kinematics: frames 1..7 of the joints and the
/// needle tip (frame 8).
pub const N_FRAMES: usize = 8;

/// A 3-vector (metres, or a direction).
pub type Vector3 = nalgebra::Vector3<Real>;
/// A 3-D point in metres.
pub type Point3 = nalgebra::Point3<Real>;
/// A 3x3 matrix.
pub type Matrix3 = nalgebra::Matrix3<Real>;
/// A rotation, stored as an orthonormal 3x3 matrix.
pub type Rotation3 = nalgebra::Rotation3<Real>;
/// A rigid transform (rotation matrix + translation in metres). `a * b` composes, and
/// `pose * point` maps a point of the child frame into the parent frame.
pub type Pose = nalgebra::IsometryMatrix3<Real>;
/// A vector over the seven joints: q1, q2 (m), q3..q6 (rad), q7 (m).
pub type JointVector = nalgebra::SVector<Real, N_JOINTS>;
/// A vector over the seven actuators (gearbox output shaft angles in rad, or their rates
/// or torques).
pub type ActuatorVector = nalgebra::SVector<Real, N_JOINTS>;
/// A 6-vector twist or wrench: `[linear (3); angular (3)]`.
pub type Vector6 = nalgebra::SVector<Real, 6>;
/// The geometric Jacobian: rows `[linear velocity (3); angular velocity (3)]` in the base
/// frame, one column per joint.
pub type Jacobian = nalgebra::SMatrix<Real, 6, N_JOINTS>;
/// A 7x7 matrix (mixing matrix and its inverse).
pub type Matrix7 = nalgebra::SMatrix<Real, N_JOINTS, N_JOINTS>;
/// Motor encoder counts (x4 quadrature edges). The board's 32-bit registers are extended
/// to 64 bits by the controller, so counts never wrap.
pub type Counts = i64;
/// Encoder counts of the seven actuators.
pub type CountVector = [Counts; N_JOINTS];

/// The rotation vector (axis * angle, angle in [0, pi]) of `r`, robust everywhere:
/// the angle comes from `atan2(|skew part|, trace part)`, so it is exact for small angles
/// and never NaN for slightly non-orthonormal input; near pi the axis is taken from the
/// symmetric part. (nalgebra's `scaled_axis` uses `acos` and returns zero when the
/// trace rounds above 3.)
pub fn rotation_vector(r: &Matrix3) -> Vector3 {
    let v = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    ) * 0.5;
    let s = v.norm();
    let c = 0.5 * (r[(0, 0)] + r[(1, 1)] + r[(2, 2)] - 1.0);
    let angle = libm::atan2(s, c);
    if c > -0.9 {
        // sin(angle) is not small relative to the rounding of v.
        if s < 1e-300 {
            return Vector3::zeros();
        }
        return v * (angle / s);
    }
    // Near pi: R + R^T = 2 cos(a) I + 2 (1 - cos(a)) n n^T; take the largest diagonal.
    let one_minus_c = 1.0 - c;
    let mut k = 0;
    for i in 1..3 {
        if r[(i, i)] > r[(k, k)] {
            k = i;
        }
    }
    let mut n = Vector3::zeros();
    n[k] = libm::sqrt(((r[(k, k)] - c) / one_minus_c).max(0.0));
    for i in 0..3 {
        if i != k {
            n[i] = (r[(i, k)] + r[(k, i)]) / (2.0 * one_minus_c * n[k]);
        }
    }
    let n = n.normalize();
    // Orient the axis so that sin(angle) n matches the skew part.
    let n = if n.dot(&v) < 0.0 { -n } else { n };
    n * angle
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_vector_is_exact_at_small_angles_and_near_pi() {
        let axis = nalgebra::Unit::new_normalize(Vector3::new(0.3, -0.5, 0.8));
        for angle in [
            0.0,
            1e-9,
            1e-5,
            0.3,
            2.0,
            3.1,
            core::f64::consts::PI - 1e-7,
            core::f64::consts::PI,
        ] {
            let r = Rotation3::from_axis_angle(&axis, angle);
            let v = rotation_vector(r.matrix());
            assert!(
                (v.norm() - angle).abs() < 1e-12,
                "angle {angle}: {}",
                v.norm()
            );
            if angle > 1e-6 && angle < core::f64::consts::PI {
                assert!(
                    (v / v.norm() - axis.into_inner()).norm() < 1e-6,
                    "axis at {angle}"
                );
            }
            // The result turns back into the same rotation.
            let back = Rotation3::from_scaled_axis(v);
            assert!(
                (back.matrix() - r.matrix()).norm() < 1e-9,
                "round trip at {angle}"
            );
        }
        // Slightly non-orthonormal input never gives NaN.
        let mut m = Matrix3::identity();
        m[(0, 0)] = 1.0 + 1e-15;
        assert!(rotation_vector(&m).iter().all(|x| x.is_finite()));
    }
}

/// The rigid transform `b ~ R a + t` of paired points in the least-squares sense
/// (Horn/Umeyama: SVD of the cross-covariance, no reflection); `None` for no points or
/// when the SVD does not converge. Shared by the robot-to-CT registration and the
/// kinematic calibration's tracker frame.
pub fn rigid_fit(a: &[Vector3], b: &[Vector3]) -> Option<(Rotation3, Vector3)> {
    if a.is_empty() || a.len() != b.len() {
        return None;
    }
    let n = a.len() as Real;
    let ca = a.iter().fold(Vector3::zeros(), |s, p| s + p) / n;
    let cb = b.iter().fold(Vector3::zeros(), |s, p| s + p) / n;
    let mut h = Matrix3::zeros();
    for (p, q) in a.iter().zip(b) {
        h += (q - cb) * (p - ca).transpose();
    }
    let svd = nalgebra::linalg::SVD::try_new(h, true, true, 1e-15, 200)?;
    let (u, vt) = (svd.u?, svd.v_t?);
    let d = (u * vt).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt;
    let rot = Rotation3::from_matrix_unchecked(r);
    Some((rot, cb - rot * ca))
}

#[cfg(test)]
mod rigid_fit_tests {
    use super::*;

    #[test]
    fn rigid_fit_recovers_a_transform() {
        let r = Rotation3::from_euler_angles(0.3, -0.7, 1.9);
        let t = Vector3::new(0.1, -2.0, 0.5);
        let a = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.2),
            Vector3::new(0.0, 1.0, -0.3),
            Vector3::new(0.4, 0.2, 1.0),
        ];
        let b = a.map(|p| r * p + t);
        let (fr, ft) = rigid_fit(&a, &b).expect("fit");
        assert!((fr.matrix() - r.matrix()).amax() < 1e-12);
        assert!((ft - t).norm() < 1e-12);
        assert!(rigid_fit(&[], &[]).is_none());
    }
}
