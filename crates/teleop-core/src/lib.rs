//! The teleoperation step of the CT-bore needle robot, pure: the operator's twist and
//! insertion steps in, the configuration to command out, through the motion solver (the
//! paper's damped-least-squares law or the constrained QP), the collision gate, the
//! insertion-axis lock, the command frames and the pivot. No I/O, no threads, no clock
//! (the period is a parameter), no allocation per cycle: the cycle is a function of
//! (state, input) -> (state, output), like the board's `Controller::step`. The host's
//! 400 Hz loop and the Python module both run it.
//!
//! Modules:
//! - [`teleop`]: the loop state [`teleop::Teleop`] and its cycle (Cartesian and
//!   joint-space);
//! - [`qp`]: the constrained step (clarabel) with collision velocity dampers;
//! - [`motion`]: what a cycle knows of the world (the gate's clearance) and why it held;
//! - [`gate`]: the collision scene as the loop's gate;
//! - [`command`]: the frames a device's twist is expressed in, and the pivot.
//!
//! See `docs/TELEOP.md`.

pub mod command;
pub mod gate;
pub mod motion;
pub mod qp;
pub mod teleop;
