//! Whether the robot can place the needle on a straight path: the needle-task IK (q7
//! held) for the pre-insertion pose (tip `standoff` before the skin on the path's line),
//! preferably inside the joint limits less a headroom (the corrections of a procedure
//! re-aim the guide by a few degrees; a pose at a limit cannot follow them: a
//! configuration without the headroom is kept only when none with it is found, and says
//! so),
//! then the collision check of that configuration and of every millimetre of the
//! insertion to depth, in the scene (bore, table, patient; the needle may be inside the
//! skin and the lungs, nothing else may).

use collision::scene::Scene;
use kinematics::ik::{self, IkOptions, SolveOptions, Target};
use kinematics::{JointVector, Point3, Real, RobotModel, Vector3};
use serde::{Deserialize, Serialize};

/// Settings of [`needle_configuration`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ReachOptions {
    /// Tip distance before the skin at the pre-insertion pose (m). Default 0.01.
    pub standoff: Real,
    /// q7 at the pre-insertion pose (m). Default 0.002.
    pub q7_start: Real,
    /// Collision margin of the robot (m). Default 0.002.
    pub margin: Real,
    /// IK attempts from different seeds (each with 20 random restarts). Default 4.
    pub attempts: u64,
    /// Headroom kept to the limits of the prismatic joints q1, q2 at the pre-insertion
    /// pose (m). Default 0.01.
    pub headroom_m: Real,
    /// Headroom kept to the limits of the revolute joints (rad). Default 0.087 (5 deg).
    pub headroom_rad: Real,
}

impl Default for ReachOptions {
    fn default() -> Self {
        Self {
            standoff: 0.01,
            q7_start: 0.002,
            margin: 0.002,
            attempts: 4,
            headroom_m: 0.01,
            headroom_rad: 0.087,
        }
    }
}

/// Why the robot cannot place the needle.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ReachFailure {
    /// Deeper than q7's range allows.
    TooDeep,
    /// The IK found no configuration for the pre-insertion pose.
    OutOfReach,
    /// Every configuration found collides (before or during the insertion).
    Collides,
}

/// A configuration that places the needle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NeedleConfiguration {
    /// Pre-insertion configuration (tip `standoff` before the entry).
    pub q_pre: JointVector,
    /// q7 with the tip at the target.
    pub q7_target: Real,
    /// Whether `q_pre` keeps the headroom to the joint limits.
    pub headroom: bool,
}

impl NeedleConfiguration {
    /// The configuration with the tip at the target.
    pub fn q_target(&self) -> JointVector {
        let mut q = self.q_pre;
        q[6] = self.q7_target;
        q
    }
}

/// The model with its limits of q1..q6 drawn in by the headroom (q7 keeps its range: the
/// insertion's depth is checked on its own). A range narrower than twice the headroom
/// keeps its middle.
pub fn with_headroom(model: &RobotModel, o: &ReachOptions) -> RobotModel {
    let mut p = *model.params();
    for j in p.joints.iter_mut().take(6) {
        let h = match j.kind {
            kinematics::JointKind::Prismatic => o.headroom_m,
            kinematics::JointKind::Revolute => o.headroom_rad,
        }
        .max(0.0)
        .min(0.5 * (j.upper - j.lower));
        j.lower += h;
        j.upper -= h;
    }
    RobotModel::new(p).unwrap_or(*model)
}

/// The deepest insertion the model allows from the pre-insertion pose (m of tissue).
pub fn max_depth(model: &RobotModel, o: &ReachOptions) -> Real {
    model.joint(6).upper - o.q7_start - o.standoff
}

/// Finds a collision-free configuration that places the needle on the line `entry +
/// s * dir` (scene frame, m; `dir` unit, into the patient) with the tip `depth` beyond
/// the entry. See the module documentation.
pub fn needle_configuration(
    scene: &Scene,
    model: &RobotModel,
    entry: &Vector3,
    dir: &Vector3,
    depth: Real,
    o: &ReachOptions,
) -> Result<NeedleConfiguration, ReachFailure> {
    let q7_target = o.q7_start + o.standoff + depth;
    if q7_target > model.joint(6).upper {
        return Err(ReachFailure::TooDeep);
    }
    let shrunk = with_headroom(model, o);
    let inv = scene.base_pose().inverse();
    let pre = entry - dir * o.standoff;
    let t = Target::Needle {
        tip: inv * Point3::from(pre) - Point3::origin(),
        axis: inv.rotation * dir,
    };
    let mut reached = false;
    let mut fallback = None;
    for attempt in 0..o.attempts {
        let mut seed = JointVector::zeros();
        seed[6] = o.q7_start;
        let so = SolveOptions {
            ik: IkOptions {
                locked: 1 << 6,
                ..IkOptions::default()
            },
            seed: 0xB10C + attempt * 7919,
            max_restarts: 20,
            ..SolveOptions::default()
        };
        let Ok(sol) = ik::solve(model, &seed, &t, &so) else {
            continue;
        };
        reached = true;
        let free = |q: &JointVector| {
            if scene.check(q, o.margin).is_err() {
                return false;
            }
            let n = ((q7_target - o.q7_start) / 0.001).ceil() as usize;
            (0..=n).all(|i| {
                let mut q = *q;
                q[6] = (o.q7_start + i as Real * 0.001).min(q7_target);
                scene.check(&q, o.margin).is_ok()
            })
        };
        if !free(&sol.q) {
            continue;
        }
        let within = |q: &JointVector| {
            let (lo, hi) = (shrunk.lower_limits(), shrunk.upper_limits());
            (0..6).all(|i| q[i] >= lo[i] - 1e-9 && q[i] <= hi[i] + 1e-9)
        };
        if within(&sol.q) {
            return Ok(NeedleConfiguration {
                q_pre: sol.q,
                q7_target,
                headroom: true,
            });
        }
        // Near a limit: the same pose inside the headroom, from this solution.
        let inner = SolveOptions {
            max_restarts: 4,
            ..so
        };
        if let Ok(h) = ik::solve(&shrunk, &sol.q, &t, &inner)
            && free(&h.q)
        {
            return Ok(NeedleConfiguration {
                q_pre: h.q,
                q7_target,
                headroom: true,
            });
        }
        fallback.get_or_insert(sol.q);
    }
    if let Some(q_pre) = fallback {
        return Ok(NeedleConfiguration {
            q_pre,
            q7_target,
            headroom: false,
        });
    }
    Err(if reached {
        ReachFailure::Collides
    } else {
        ReachFailure::OutOfReach
    })
}
