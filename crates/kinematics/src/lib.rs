//! Kinematics of the open-source 7-axis CT-bore needle robot.
//!
//! `no_std`, no `alloc`, panic-free on the hot path. This crate is shared by the
//! board daemon (`hps-controller`, ARM Cortex-A9) and the host (`teleop-host`), so both
//! speak the same units and the same model:
//!
//! - [`model`]: the robot as data (modified-DH rows, joint limits, mixing matrix, drive
//!   trains). [`model::ModelParams::PAPER`] is the paper's robot; a model can be built at
//!   run time from any validated [`model::ModelParams`].
//! - [`fk`]: forward kinematics (all eight frames in one pass, or the tip only).
//! - [`mod@jacobian`]: the analytic geometric Jacobian (6 x 7, base frame).
//! - [`mixing`]: actuator <-> joint mapping (`q = M m`) for positions, velocities and
//!   efforts, and encoder counts <-> actuator angle <-> joint units.
//! - [`ik`]: damped-least-squares inverse kinematics (pose and needle tasks), a single
//!   teleoperation step and a full solve with typed failures.
//!
//! All lengths are metres, angles radians, unless a name says otherwise.
#![no_std]
#![forbid(unsafe_code)]

pub mod fk;
pub mod ik;
pub mod jacobian;
pub mod math;
pub mod mixing;
pub mod model;
pub mod rng;
pub mod urdf;

pub use fk::{fk_all, fk_frame6, fk_tip};
pub use ik::{IkError, IkOptions, IkSolution, IkStep, SolveOptions, Target, TaskFrame};
pub use jacobian::{JacobianPoint, jacobian, jacobian_at_point};
pub use math::*;
pub use model::{DhRow, Drive, Joint, JointKind, ModelError, ModelParams, RobotModel};
