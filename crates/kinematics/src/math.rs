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
