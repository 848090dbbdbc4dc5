//! What the loop knows of the world in a cycle and why it slowed or held: the gate's
//! clearance of a configuration, the gate itself, and the motion status (shared by the
//! DLS law in [`crate::teleop`] and the QP step in [`crate::qp`]).

use collision::scene::Scene;
use kinematics::{JointVector, Real};

pub use collision::ContactPair;

/// What the collision scene says about one configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Clearance {
    /// Smallest distance (m) between a robot part and anything it must not touch (the
    /// needle inside the patient's skin does not count); negative when penetrating.
    pub distance: Real,
    /// Whether the configuration violates the margin (collision).
    pub collides: bool,
    /// The closest (or colliding) pair; `None` when the gate knows no pair (nothing in
    /// range).
    pub pair: Option<ContactPair>,
    /// Depth of the needle tip below the skin (m), when it is inside the patient.
    pub needle_depth: Option<Real>,
}

/// The collision scene as the loop sees it.
pub trait Gate {
    /// Clearance of configuration `q`.
    fn clearance(&mut self, q: &JointVector) -> Clearance;

    /// The collision scene behind the gate, for the QP's near pairs (none by default: the
    /// QP then has no dampers and relies on the gate alone).
    fn collision_scene(&self) -> Option<&Scene> {
        None
    }
}

/// Why the loop slowed or held the motion in a cycle (MoveIt Servo's status codes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MotionStatus {
    /// Following the input freely.
    Following,
    /// No motion requested (or motion inhibited by the input guard).
    Idle,
    /// Slowed because an obstacle is near.
    DecelerateForCollision,
    /// The candidate would collide: the previous command is held.
    HaltForCollision,
    /// Slowed near a singularity.
    DecelerateForSingularity,
    /// Stopped at a singularity (moving away is allowed).
    HaltForSingularity,
    /// A joint is held at its limit.
    JointBound,
    /// The needle is in the patient: only motion along its axis is allowed.
    InsertionLocked,
}

impl MotionStatus {
    /// A short upper-case label for the status line.
    pub fn label(self) -> &'static str {
        match self {
            MotionStatus::Following => "FOLLOWING",
            MotionStatus::Idle => "IDLE",
            MotionStatus::DecelerateForCollision => "DECELERATE_FOR_COLLISION",
            MotionStatus::HaltForCollision => "HALT_FOR_COLLISION",
            MotionStatus::DecelerateForSingularity => "DECELERATE_FOR_SINGULARITY",
            MotionStatus::HaltForSingularity => "HALT_FOR_SINGULARITY",
            MotionStatus::JointBound => "JOINT_BOUND",
            MotionStatus::InsertionLocked => "INSERTION_LOCKED",
        }
    }
}
