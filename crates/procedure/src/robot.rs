//! The simulated robot that places the needle guide: the calibrated twin (its DH errors,
//! gearbox backlash, cable pretension, Stribeck and capstan friction, gravity sag through
//! the compliant transmission, the tube's bending, encoder quantisation at the motors),
//! commanded as the host commands the real one: the nominal model's IK for the guide line,
//! the motors sent there, the joints settling where the mechanics put them.
//!
//! The guide is placed unloaded (the needle at the skin, or held in its hole while the
//! guide turns); the insertion load's effect on the depth stays a drawn shortfall
//! ([`ErrorModel::depth_shortfall_mm`](crate::sim::ErrorModel)).

use experiments::bench::{Bench, ErrorSources, MoveTiming, TrackerNoise};
use imaging::Placement;
use kinematics::ik::{IkError, IkOptions, SolveOptions, Target, solve};
use kinematics::{JointVector, Point3, Pose, RobotModel};
use nalgebra::Vector3;
use twin::TwinParams;

/// Where the robot stands: the scan's placement in the scene, the robot's base in the
/// scene and the planner's pre-insertion configuration.
#[derive(Clone, Debug)]
pub struct RobotFrame {
    /// LPS (mm) <-> scene (m).
    pub placement: Placement,
    /// The robot's base in the scene.
    pub base: Pose,
    /// The planner's pre-insertion configuration (tip `standoff` before the entry).
    pub q_pre: JointVector,
    /// Tip distance before the skin at the pre-insertion pose (m).
    pub standoff: f64,
}

/// The twin placing the guide.
pub struct GuideRobot {
    bench: Bench,
    frame: RobotFrame,
    model: RobotModel,
    q: JointVector,
    at_limit: usize,
}

impl GuideRobot {
    /// The calibrated twin at its home pose (the middle of the stage and arm ranges, the
    /// pre-insertion q7), its quantisation drawn from `seed`.
    pub fn new(frame: RobotFrame, seed: u64) -> Result<Self, String> {
        let params = TwinParams::default();
        let model = RobotModel::new(params.model).map_err(|e| format!("robot model: {e:?}"))?;
        let mid = (model.lower_limits() + model.upper_limits()) * 0.5;
        let home = JointVector::from_fn(|i, _| if i == 6 { frame.q_pre[6] } else { mid[i] });
        let sources = ErrorSources {
            tracker: TrackerNoise::NONE,
            ..ErrorSources::ALL
        };
        let bench = Bench::new(params, sources, MoveTiming::default(), &home, seed)
            .map_err(|e| format!("twin: {e}"))?;
        let q = frame.q_pre;
        Ok(Self {
            bench,
            frame,
            model,
            q,
            at_limit: 0,
        })
    }

    /// Sends the guide to the line `entry + s dir` (LPS mm) and returns the line it really
    /// holds (LPS mm, unit direction): the IK of the nominal model from the last
    /// configuration, the twin's settled tip. A line beyond a joint limit is approached as
    /// far as the limit allows (the best configuration of the IK, counted in
    /// [`GuideRobot::moves_at_limit`]); one the IK cannot solve otherwise leaves the robot
    /// where it is.
    pub fn place(
        &mut self,
        entry: &Vector3<f64>,
        dir: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let pl = &self.frame.placement;
        let e_s = pl.to_scene(entry);
        let d_s = pl.dir_to_scene(dir).normalize();
        let inv = self.frame.base.inverse();
        let tip = inv * Point3::from(e_s - d_s * self.frame.standoff);
        let target = Target::Needle {
            tip: tip.coords,
            axis: inv.rotation * d_s,
        };
        let opts = SolveOptions {
            ik: IkOptions {
                locked: 1 << 6,
                ..IkOptions::default()
            },
            tol_position: 1e-6,
            tol_orientation: 1e-5,
            max_restarts: 4,
            ..SolveOptions::default()
        };
        self.q = match solve(&self.model, &self.q, &target, &opts) {
            Ok(sol) => sol.q,
            // Against a joint limit the controller goes as far as the limit allows.
            Err(IkError::JointLimit { best, .. }) => {
                self.at_limit += 1;
                best
            }
            Err(_) => self.q,
        };
        self.bench.move_to(&self.q);
        self.held()
    }

    /// The line the guide holds now (LPS mm, unit direction).
    pub fn held(&self) -> (Vector3<f64>, Vector3<f64>) {
        let t = self.frame.base * self.bench.tip();
        let axis: Vector3<f64> = t.rotation.matrix().column(2).into_owned();
        let e_s = t.translation.vector + axis * self.frame.standoff;
        let pl = &self.frame.placement;
        let e = pl.to_lps(&e_s);
        let d = (pl.to_lps(&(e_s + axis)) - e).normalize();
        (e, d)
    }

    /// Moves that stopped at a joint limit.
    pub fn moves_at_limit(&self) -> usize {
        self.at_limit
    }
}
