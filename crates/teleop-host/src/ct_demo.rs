//! `ctbot demo --ct`: the scripted session on a scan, to the imaging planner's best plan.

use crate::app::{DemoOutcome, DemoRun, fly};
use crate::config::Config;
use crate::ct::{CtTarget, build};
use crate::demo::biopsy_plan;
use crate::error::AppError;
use crate::recording::CtRegistration;
use crate::settings::Settings;
use crate::slicer::planner::ct_plan_options;
use imaging::plan::{PlanImage, PlanResult, plan};
use indicatif::ProgressBar;
use kinematics::Vector3;

/// What the CT demo planned and did.
#[derive(Debug)]
pub struct CtDemoOutcome {
    /// The session.
    pub demo: DemoOutcome,
    /// The plans of the imaging planner (the session took the first, the best).
    pub plans: PlanResult,
    /// The placement as recorded.
    pub registration: CtRegistration,
}

/// `ctbot demo --ct`: the scan of `[scene.patient] kind = "ct"` as the scene, the
/// imaging planner's best plan to `target` (default the scan's `target_lps_mm`), then
/// the scripted session to it ([`fly`]). `progress` shows the set-up and is cleared
/// before the session.
pub fn run_demo(
    cfg: &Config,
    target: Option<&CtTarget>,
    run: DemoRun,
    progress: &ProgressBar,
) -> Result<CtDemoOutcome, AppError> {
    let mut cfg = cfg.clone();
    let ct = cfg.scene.ct.as_mut().ok_or_else(|| AppError::Ct {
        path: String::new(),
        message: "no scan: give --ct PATH or [scene.patient] kind = \"ct\"".into(),
    })?;
    if let Some(t) = target {
        ct.target_lps_mm = Some(t.point()?);
    }
    let target = ct.target_lps_mm.ok_or_else(|| AppError::Ct {
        path: ct.path.display().to_string(),
        message: "no target: give --target X,Y,Z or --target-label FILE".into(),
    })?;
    let settings = Settings::resolve(&cfg)?;
    let built = build(&cfg, progress)?;
    progress.set_message("planning");
    let o = ct_plan_options();
    let p = &built.patient;
    let plans = plan(
        &PlanImage::of(p),
        &built.scene,
        &settings.model,
        &Vector3::from(target),
        &o,
    )
    .map_err(|e| AppError::Plan(e.to_string()))?;
    progress.finish_and_clear();
    let best = plans
        .plans
        .first()
        .ok_or_else(|| AppError::Plan("the planner returned no plan".into()))?;
    let plan = biopsy_plan(best, &p.placement, o.reach.standoff);
    let registration = built.registration.clone();
    let demo = fly(
        &settings,
        built.planner(),
        plan,
        DemoRun {
            ct_registration: Some(registration.clone()),
            ..run
        },
    )?;
    Ok(CtDemoOutcome {
        demo,
        plans,
        registration,
    })
}

impl CtDemoOutcome {
    /// The plan and placement lines `ctbot demo --ct` prints.
    pub fn summary(&self) -> Vec<String> {
        let r = &self.plans;
        let p = &r.plans[0];
        let one = |v: &[f64; 3]| v.map(|x| (x * 10.0).round() / 10.0);
        let mut out = vec![format!("  scan              {}", self.registration.scan)];
        if self.registration.nominal {
            out.push(format!(
                "  placement         NOMINAL (no [registration]): supine, centred in the bore, target at scene z = {} m; not a position for the real robot",
                imaging::patient::NOMINAL_TARGET_Z_M
            ));
        } else {
            out.push(format!(
                "  placement         registered: FRE {:.2} mm, leave-one-out TRE {}, {} fiducials",
                self.registration.fre_mm.unwrap_or(f64::NAN),
                self.registration
                    .tre_loo_mm
                    .map(|t| format!("{t:.2} mm"))
                    .unwrap_or("n/a".into()),
                self.registration.points
            ));
        }
        out.push(format!(
            "  plan taken        #0 of {} (the best: lowest cost {:.1}); {} directions tried, feasible cone {:.1} deg ({} directions)",
            r.plans.len(),
            p.cost,
            r.candidates,
            r.cone.half_angle_deg,
            r.cone.directions
        ));
        out.push(format!(
            "  target            {:?} mm LPS",
            one(&p.target_lps_mm)
        ));
        out.push(format!(
            "  skin entry        {:?} mm LPS",
            one(&p.entry_lps_mm)
        ));
        out.push(format!(
            "  depth             {:.1} mm, lung crossed {:.1} mm, pleural crossings {}",
            p.depth_mm, p.lung_mm, p.pleural_crossings
        ));
        out.push(format!(
            "  clearances        bone {:.1} mm, robot {:.1} mm; tilt {:.1} deg, incidence {:.1} deg",
            p.bone_clearance_mm, p.robot_clearance_mm, p.tilt_deg, p.incidence_deg
        ));
        out.push(format!("  rejected          {}", r.rejected));
        out
    }
}
