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
    /// An obstacle blocks part of the command: the rest is executed (the QP step slides
    /// along the obstacle).
    SlideAlongObstacle,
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
            MotionStatus::SlideAlongObstacle => "SLIDE_ALONG_OBSTACLE",
            MotionStatus::DecelerateForSingularity => "DECELERATE_FOR_SINGULARITY",
            MotionStatus::HaltForSingularity => "HALT_FOR_SINGULARITY",
            MotionStatus::JointBound => "JOINT_BOUND",
            MotionStatus::InsertionLocked => "INSERTION_LOCKED",
        }
    }
}

/// A joint this close to a limit (m or rad) is at it: a solver's step stops a hair inside.
const AT_LIMIT: Real = 1e-9;

/// The first joint of `q` at one of its limits, if any.
pub fn joint_at_limit(model: &kinematics::RobotModel, q: &JointVector) -> Option<usize> {
    (0..7).find(|&i| {
        let j = model.joint(i);
        q[i] <= j.lower + AT_LIMIT || q[i] >= j.upper - AT_LIMIT
    })
}

/// The constraint that bound a cycle's motion: what dropped (part of) the command.
/// `Copy`, no allocation; [`Constraint::display`] names it for a person.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Constraint {
    /// Nothing bound the motion (the command was executed, or there was none).
    #[default]
    None,
    /// A collision damper: the pair's approach speed is at its bound.
    Obstacle(ContactPair),
    /// A joint at its position limit (index 0..6).
    JointLimit(u8),
    /// A joint at its acceleration limit.
    JointAcceleration(u8),
    /// A joint at its speed limit.
    JointSpeed(u8),
    /// A motor at its speed limit (index 0..6), through the mixing.
    MotorSpeed(u8),
    /// The insertion lock in tissue removed the lateral part of the command.
    InsertionLock,
    /// The DLS step slowed or held near a singularity.
    Singularity,
    /// No motion satisfies the constraints: the command holds.
    Infeasible,
}

impl Constraint {
    /// Which of two tight constraints to report (the larger).
    pub fn rank(self) -> u8 {
        match self {
            Constraint::None => 0,
            Constraint::JointSpeed(_) | Constraint::MotorSpeed(_) => 1,
            Constraint::JointAcceleration(_) => 2,
            Constraint::InsertionLock => 3,
            Constraint::Singularity => 4,
            Constraint::JointLimit(_) => 5,
            Constraint::Obstacle(_) => 6,
            Constraint::Infeasible => 7,
        }
    }

    /// The constraint as text: `none`, `obstacle link 5 - bore`, `joint limit q6`,
    /// `acceleration q2`, `speed q1`, `motor speed m1`, `insertion lock`, `singularity`, `infeasible`.
    pub fn display(self, scene: &Scene) -> ConstraintDisplay<'_> {
        ConstraintDisplay {
            constraint: self,
            scene,
        }
    }
}

/// [`Constraint`] with the scene that names its pair.
pub struct ConstraintDisplay<'s> {
    constraint: Constraint,
    scene: &'s Scene,
}

impl core::fmt::Display for ConstraintDisplay<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self.constraint {
            Constraint::None => f.write_str("none"),
            Constraint::Obstacle(p) => write!(f, "obstacle {}", p.display(self.scene)),
            Constraint::JointLimit(i) => write!(f, "joint limit q{}", i + 1),
            Constraint::JointAcceleration(i) => write!(f, "acceleration q{}", i + 1),
            Constraint::JointSpeed(i) => write!(f, "speed q{}", i + 1),
            Constraint::MotorSpeed(i) => write!(f, "motor speed m{}", i + 1),
            Constraint::InsertionLock => f.write_str("insertion lock"),
            Constraint::Singularity => f.write_str("singularity"),
            Constraint::Infeasible => f.write_str("infeasible"),
        }
    }
}
