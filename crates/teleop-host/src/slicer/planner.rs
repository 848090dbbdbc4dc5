//! What TARGETING plans with, chosen once when the session is built: the phantom planner
//! ([`plan_biopsy`]) on the session's scene, or, on a CT session, the imaging planner
//! ([`imaging::plan::plan`]) on the scan with its structures and organs at risk.
//!
//! Both take the target in the scene frame (m) and answer with the [`BiopsyPlan`] that
//! MOVE_TO_TARGET flies and the planner's own numbers for the reply, or the planner's
//! reason for refusing. A CT session also knows where the scan is (its `[registration]`
//! or the nominal placement): that is the CT-to-robot transform the workflow uses until
//! Slicer sends its own in CALIBRATION.

use crate::demo::{BiopsyPlan, PlanOptions, biopsy_plan, plan_biopsy};
use collision::scene::Scene;
use imaging::patient::CtPatient;
use kinematics::{Pose, RobotModel, Vector3};
use std::sync::Arc;

/// The imaging planner's settings for TARGETING: the three best plans (the reply gives
/// the best and the count of feasible directions), the imaging crate's defaults otherwise.
pub fn ct_plan_options() -> imaging::plan::PlanOptions {
    imaging::plan::PlanOptions {
        k: 3,
        ..imaging::plan::PlanOptions::default()
    }
}

/// A planned target: the plan to fly and the planner's numbers for the reply.
#[derive(Clone, Debug)]
pub struct Planned {
    /// The plan MOVE_TO_TARGET flies (scene frame).
    pub plan: BiopsyPlan,
    /// The planner's own numbers, `key=value` pairs in reply order.
    pub numbers: Vec<(&'static str, String)>,
}

/// The scan of a CT session as the imaging planner takes it.
#[derive(Clone, Debug)]
pub struct CtPlanning {
    /// The scan, its segmentation (with the organs at risk), its placement and its
    /// padding threshold.
    pub patient: Arc<CtPatient>,
    /// The imaging planner's settings.
    pub options: imaging::plan::PlanOptions,
}

/// The planner of a session's TARGETING.
#[derive(Clone)]
pub struct Planner {
    scene: Arc<Scene>,
    kind: Kind,
}

impl std::fmt::Debug for Planner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Planner")
            .field("kind", &self.kind)
            .finish_non_exhaustive()
    }
}

#[derive(Clone, Debug)]
enum Kind {
    Phantom(PlanOptions),
    Ct(CtPlanning),
}

fn arr(v: &[f64; 3]) -> String {
    format!("[{:.1}, {:.1}, {:.1}]", v[0], v[1], v[2])
}

impl Planner {
    /// The phantom planner on `scene` (the demo's planner, its default settings).
    pub fn phantom(scene: Arc<Scene>) -> Self {
        Self {
            scene,
            kind: Kind::Phantom(PlanOptions::default()),
        }
    }

    /// The imaging planner on the scan of a CT session whose scene is `scene`.
    pub fn ct(scene: Arc<Scene>, ct: CtPlanning) -> Self {
        Self {
            scene,
            kind: Kind::Ct(ct),
        }
    }

    /// The session's collision scene.
    pub fn scene(&self) -> &Arc<Scene> {
        &self.scene
    }

    /// The planner's name in the replies (`phantom` or `ct`).
    pub fn name(&self) -> &'static str {
        match self.kind {
            Kind::Phantom(_) => "phantom",
            Kind::Ct(_) => "ct",
        }
    }

    /// The scan of a CT session.
    pub fn scan(&self) -> Option<&Arc<CtPatient>> {
        match &self.kind {
            Kind::Ct(c) => Some(&c.patient),
            Kind::Phantom(_) => None,
        }
    }

    /// Sets the robot's collision margin (m), the gate's.
    pub fn set_margin(&mut self, margin: f64) {
        match &mut self.kind {
            Kind::Phantom(o) => o.margin = margin,
            Kind::Ct(c) => c.options.reach.margin = margin,
        }
    }

    /// On a CT session, the CT-to-robot transform (`p_robot = T p_ct`, m) of the scan's
    /// placement and whether it is nominal; `None` on a phantom session.
    pub fn ct_placement(&self) -> Option<(Pose, bool)> {
        let Kind::Ct(c) = &self.kind else {
            return None;
        };
        let p = &c.patient.placement;
        let r = nalgebra::Matrix3::from_fn(|i, j| p.rotation[i][j]);
        let scene_from_ct = Pose::from_parts(
            nalgebra::Translation3::from(Vector3::from(p.translation)),
            nalgebra::Rotation3::from_matrix_unchecked(r),
        );
        Some((self.scene.base_pose().inverse() * scene_from_ct, p.nominal))
    }

    /// Plans to `target` (scene frame, m); the error is the planner's reason.
    pub fn plan(&self, model: &RobotModel, target: &Vector3) -> Result<Planned, String> {
        match &self.kind {
            Kind::Phantom(o) => {
                let plan = plan_biopsy(&self.scene, model, target, o)?;
                let numbers = vec![
                    (
                        "bone_clearance_mm",
                        format!("{:.1}", plan.bone_clearance * 1e3),
                    ),
                    ("crosses", plan.crossed.join("+")),
                ];
                Ok(Planned { plan, numbers })
            }
            Kind::Ct(c) => {
                let p = &c.patient;
                let target_lps = p.placement.to_lps(target);
                let r = imaging::plan::plan(
                    &imaging::plan::PlanImage::of(p),
                    &self.scene,
                    model,
                    &target_lps,
                    &c.options,
                )
                .map_err(|e| e.to_string())?;
                let best = r
                    .plans
                    .first()
                    .ok_or_else(|| "the imaging planner returned no plan".to_string())?;
                let plan = biopsy_plan(best, &p.placement, c.options.reach.standoff);
                let numbers = vec![
                    ("target_lps_mm", arr(&best.target_lps_mm)),
                    ("entry_lps_mm", arr(&best.entry_lps_mm)),
                    (
                        "bone_clearance_mm",
                        format!("{:.1}", best.bone_clearance_mm),
                    ),
                    (
                        "robot_clearance_mm",
                        format!("{:.1}", best.robot_clearance_mm),
                    ),
                    ("lung_mm", format!("{:.1}", best.lung_mm)),
                    ("pleural_crossings", best.pleural_crossings.to_string()),
                    ("incidence_deg", format!("{:.1}", best.incidence_deg)),
                    ("directions_tried", r.candidates.to_string()),
                    ("directions_feasible", r.cone.directions.to_string()),
                    (
                        "cone_half_angle_deg",
                        format!("{:.1}", r.cone.half_angle_deg),
                    ),
                    (
                        "placement",
                        if p.placement.nominal {
                            "nominal"
                        } else {
                            "registered"
                        }
                        .to_string(),
                    ),
                ];
                Ok(Planned { plan, numbers })
            }
        }
    }
}
