//! One simulated CT-guided biopsy, end to end: planning scan, registration, alignment,
//! insertion in steps, check scans over DICOM, localisation, correction, confirmation.
//!
//! Two parties meet only through the DICOM storage node and the robot commands: the
//! [`Simulator`] (scanner, patient, robot errors; it holds the truth) and the [`Host`]
//! (it reads what the node stored, finds the needle, decides). The truth is read back only
//! to score the run (tip-to-target).

use crate::breath::{Breath, BreathingRecord, Correspondence};
use crate::error::{ProcedureError, Result};
use crate::host::{Decision, Host};
use crate::options::Options;
use crate::record::{CHEST_MSV_PER_MGY_CM, Checkpoint, ProcedureRecord, ScanRecord};
use crate::setup::{Rig, Setup};
use crate::simulator::Simulator;
use imaging::load_ct;
use imaging::needle::{NeedleOptions, NeedlePrior, locate_needle};
use indicatif::ProgressBar;
use nalgebra::Vector3;
use std::time::Instant;

/// Check scans after which a run that is not done stops (recorded as not converged).
pub const MAX_CHECK_SCANS: usize = 12;

/// What the host takes off a scan's findings on a breathing patient (mm).
#[derive(Clone, Copy, Debug)]
struct Shifts {
    target: Vector3<f64>,
    tip: Vector3<f64>,
    skin: Vector3<f64>,
}

/// Passes `dt` seconds of the procedure's modelled time; the patient breathes on.
fn pass(time: &mut f64, breath: &mut Option<Breath>, dt: f64) {
    *time += dt;
    if let Some(b) = breath {
        b.advance_to(*time);
    }
}

/// The model scans of a breathing patient with gating: breath-holds at end-expiration
/// and at inhale, each scanned around the target and the skin hole (the needle's tip at
/// the skin) and sent to the host, who finds the nodule and the needle in them: the two
/// points of its correspondence model. Returns the model, the scans' records, and
/// (truth) the model's error at the target at the inhale.
fn model_scans(
    setup: &Setup,
    o: &Options,
    rig: &Rig,
    seed: u64,
    sim: &mut Simulator,
    host: &Host,
    b: &mut Breath,
) -> Result<(Correspondence, Vec<ScanRecord>, f64)> {
    let t = setup.target;
    let e = setup.plan.e();
    let prior = NeedlePrior {
        entry_lps_mm: setup.plan.entry,
        target_lps_mm: setup.target.into(),
    };
    let z = [t.z.min(e.z) - 40.0, t.z.max(e.z) + 15.0];
    let mut seen = Vec::new();
    let mut scans = Vec::new();
    for (i, inhale) in [false, true].into_iter().enumerate() {
        let m = b.hold(inhale).map_err(ProcedureError::Breathing)?;
        let (vol, uid) = sim.scan_held(z, b, m.internal, seed, i);
        let (dir, transfer_s) = rig.send(&vol, &uid)?;
        scans.push(ScanRecord::of(
            &uid,
            &vol,
            o.scanner.check_ctdi_mgy,
            transfer_s,
        ));
        drop(vol);
        let received = load_ct(&dir, None, &ProgressBar::hidden())?;
        rig.done_with(&dir);
        let found = host.find_nodule(&received, &t, 30.0).ok_or_else(|| {
            ProcedureError::Breathing(format!(
                "seed {seed}: no nodule found within 30 mm of the target in the {} scan",
                if inhale { "inhale" } else { "end-expiration" }
            ))
        })?;
        let det = locate_needle(&received, Some(&prior), &NeedleOptions::default());
        seen.push((m, found, det.found.then_some(det.tip_lps_mm)));
    }
    let (ex, inh) = (&seen[0], &seen[1]);
    let model = Correspondence {
        exhale_surrogate: ex.0.surrogate,
        exhale_target_lps_mm: ex.1.into(),
        inhale_surrogate: inh.0.surrogate,
        inhale_target_lps_mm: inh.1.into(),
        exhale_skin_lps_mm: ex.2,
        inhale_skin_lps_mm: inh.2,
    };
    let s = inh.0.internal;
    let err = (model.displacement(inh.0.surrogate) - b.lung(&t, s)).norm();
    Ok((model, scans, err))
}

/// Runs one procedure with the errors of `seed`; each checkpoint is logged with `log`
/// and shown on the displays there are.
pub fn run_one(
    setup: &Setup,
    o: &Options,
    rig: &Rig,
    seed: u64,
    log: &dyn Fn(String),
    displays: &crate::display::Displays,
) -> Result<ProcedureRecord> {
    let t0 = Instant::now();
    let mut sim = Simulator::new(setup, o, seed)?;
    let mut host = Host::new(
        setup.plan,
        setup.target,
        setup.target_radius_mm,
        o.policy.clone(),
    );
    let mut breath = o
        .breathing
        .as_ref()
        .map(|b| Breath::new(b, seed, setup.target))
        .transpose()
        .map_err(ProcedureError::Breathing)?;
    let gating = breath.as_ref().is_some_and(Breath::gating);
    let tm = &o.timing;
    let mut time = 0.0;
    pass(&mut time, &mut breath, tm.align_s);
    sim.align(&host.command);
    let mut checkpoints = Vec::new();
    let mut adjustments = 0;
    let mut scans_taken = 0usize;
    let mut check_dlp = 0.0;
    let mut model_error = None;
    if let Some(b) = breath.as_mut().filter(|b| b.gating()) {
        // The needle into the chest wall first (the retraction depth, short of the
        // pleura), so that the model scans see where the skin hole moves.
        let wall = o
            .policy
            .retract_depth_mm
            .min(setup.pleura_depth_mm.unwrap_or(f64::INFINITY) - 5.0)
            .max(0.0);
        b.insert(wall / tm.insert_mm_per_s)
            .map_err(|e| ProcedureError::Breathing(format!("seed {seed}: {e}")))?;
        sim.insert_to(wall, Some(b));
        host.depth_mm = wall;
        let (m, scans, err) = model_scans(setup, o, rig, seed, &mut sim, &host, b)?;
        log(format!(
            "seed {seed}: correspondence model from the inhale scan: the target moves {:.1} mm from end-expiration to surrogate {:.2} (truth: off by {err:.2} mm there)",
            m.displacement(m.inhale_surrogate).norm(),
            m.inhale_surrogate
        ));
        b.set_model(m);
        check_dlp += scans.iter().map(|s| s.dlp_mgy_cm).sum::<f64>();
        model_error = Some(err);
        time = time.max(b.now());
        pass(&mut time, &mut breath, 2.0 * tm.scan_s);
    }
    let planned_depth = host.final_depth_mm;
    let prior = NeedlePrior {
        entry_lps_mm: setup.plan.entry,
        target_lps_mm: setup.target.into(),
    };
    let breath_err = |e: String| ProcedureError::Breathing(format!("seed {seed}: {e}"));
    let mut converged = true;
    loop {
        if scans_taken >= MAX_CHECK_SCANS {
            // The operator stops: the needle stays where it is, the record says so.
            log(format!(
                "seed {seed}: not done after {scans_taken} check scans; stopping there"
            ));
            converged = false;
            break;
        }
        let depth = host.next_depths()[0];
        {
            let advance = (depth - host.depth_mm).max(0.0) / tm.insert_mm_per_s;
            match breath.as_mut() {
                Some(b) => {
                    b.insert(advance).map_err(breath_err)?;
                    time = time.max(b.now());
                }
                None => time += advance,
            }
            sim.insert_to(depth, breath.as_mut());
            if let Some(b) = breath.as_mut() {
                b.set_target(sim.target());
            }
            host.depth_mm = depth;
            let confirmation = depth >= host.final_depth_mm - 0.5;
            // The operator's prescription: the needle's expected extent in z, with margin;
            // when the needle is not in it, once more with a wider one.
            let mut found = None;
            for widen in [0.0, 30.0] {
                let (tip_b, entry_b) = (host.believed_tip(), host.anchor_entry());
                let m = o.scan_margin_mm + widen;
                let mut z = [tip_b.z.min(entry_b.z) - m, tip_b.z.max(entry_b.z) + m];
                // With tracking the prescription follows the breath: where the window
                // puts the needle and the target, and the band's span besides.
                if let Some(b) = breath.as_ref().filter(|b| b.gating()) {
                    let (shift, span) = b.window_shift();
                    z = [
                        z[0] + shift.z.min(0.0) - span,
                        z[1] + shift.z.max(0.0) + span,
                    ];
                }
                let acquired = match breath.as_mut() {
                    Some(b) => {
                        let a = b.acquire().map_err(breath_err)?;
                        time = time.max(b.now());
                        Some(a)
                    }
                    None => None,
                };
                let (vol, uid) = sim.scan(
                    z,
                    breath
                        .as_ref()
                        .zip(acquired.as_ref().map(|(s, _)| s.as_slice())),
                );
                let (dir, transfer_s) = rig.send(&vol, &uid)?;
                let scan = ScanRecord::of(&uid, &vol, o.scanner.check_ctdi_mgy, transfer_s);
                check_dlp += scan.dlp_mgy_cm;
                drop(vol);
                pass(&mut time, &mut breath, tm.scan_s + tm.review_s);
                // The host reads what its node stored.
                let received = load_ct(&dir, None, &ProgressBar::hidden())?;
                rig.done_with(&dir);
                // With tracking the host refers what it finds back to end-expiration:
                // the target's predicted displacement at the scan's surrogate.
                // The target is in the lung; the tip too once past the pleura (the
                // planning scan's depth), before that in the chest wall, with the skin.
                let shift = match (&breath, &acquired) {
                    (Some(b), Some((_, at))) if gating => {
                        let (lung, skin) = (
                            b.model_displacement(at.surrogate),
                            b.model_skin_displacement(at.surrogate),
                        );
                        let in_lung = setup.pleura_depth_mm.is_some_and(|p| depth > p);
                        Some(Shifts {
                            target: lung,
                            tip: if in_lung { lung } else { skin },
                            skin,
                        })
                    }
                    _ => None,
                };
                let det = locate_needle(&received, Some(&prior), &NeedleOptions::default());
                scans_taken += 1;
                if det.found {
                    found = Some((scan, received, det, shift));
                    break;
                }
                log(format!(
                    "seed {seed}: no needle in check scan {uid}; scanning a wider range"
                ));
            }
            let Some((scan, received, det, shift)) = found else {
                // The operator stops: the record says where and why.
                log(format!(
                    "seed {seed}: no needle found in two check scans at depth {depth:.0} mm; stopping there"
                ));
                converged = false;
                break;
            };
            let true_tip = sim.tip();
            let true_ttt = sim.tip_to_target();
            let det = match &shift {
                Some(sh) => host.refer_back(&det, &sh.tip, &sh.skin),
                None => det,
            };
            host.relocate_target_moved(&received, &shift.map(|s| s.target).unwrap_or_default());
            let dev = host.deviation(&det);
            let (decision, guide) = host.decide(&det, &dev);
            if let Some(d) = &displays.igtl {
                d.show(&received, &det, &host, &dev, &decision);
            }
            log(format!(
                "seed {seed} {} at {:.0} mm: tip {:.2} mm off the line, {:.1} deg, predicted miss {:.2} mm, remaining {:.1} mm -> {decision}",
                if confirmation {
                    "confirmation"
                } else {
                    "check scan"
                },
                depth,
                dev.lateral_offset_mm,
                dev.angle_deg,
                dev.predicted_miss_mm,
                dev.remaining_mm,
            ));
            checkpoints.push(Checkpoint {
                commanded_depth_mm: depth,
                confirmation,
                scan,
                target_lps_mm: host.target.into(),
                true_localisation_error_mm: (Vector3::from(det.tip_lps_mm) - true_tip).norm(),
                detection: det,
                deviation: dev,
                decision: decision.clone(),
                true_tip_to_target_mm: true_ttt,
                breath_shift_mm: shift.map(|s| s.target.into()),
                tip_shift_mm: shift.map(|s| s.tip.into()),
                skin_shift_mm: shift.map(|s| s.skin.into()),
            });
            if let (Some(d), Some(c)) = (&displays.live, checkpoints.last()) {
                let json = serde_json::to_value(c).unwrap_or_default();
                d.show(&c.detection, &host, &json);
            }
            match decision {
                Decision::Continue | Decision::Observe => {}
                Decision::Adjust { .. } => {
                    adjustments += 1;
                    pass(&mut time, &mut breath, tm.reaim_s);
                    if let Some(r) = guide {
                        sim.steer(&r);
                    }
                }
                Decision::RetractReinsert { to_depth_mm, .. } => {
                    pass(
                        &mut time,
                        &mut breath,
                        (depth - to_depth_mm).max(0.0) / tm.retract_mm_per_s + tm.reaim_s,
                    );
                    sim.retract_and_realign(to_depth_mm, &host.command, breath.as_mut());
                }
                Decision::Done { .. } => break,
            }
        }
    }
    let dlp = setup.planning.dlp_mgy_cm + check_dlp;
    let br = breath.as_ref().map(|b| BreathingRecord {
        robot_clearance_mm: setup.breath_clearance_mm,
        ..b.record(model_error)
    });
    Ok(ProcedureRecord {
        seed,
        correction: o.policy.correct,
        converged,
        tip_to_target_mm: sim.tip_to_target(),
        check_scans: scans_taken,
        dlp_mgy_cm: dlp,
        effective_dose_msv: dlp * CHEST_MSV_PER_MGY_CM,
        duration_s: time,
        compute_s: t0.elapsed().as_secs_f64(),
        reinsertions: host.reinsertions,
        adjustments,
        moves_at_limit: sim.moves_at_limit(),
        plan: setup.plan,
        planned_target_lps_mm: setup.target.into(),
        planned_depth_mm: planned_depth,
        target_radius_mm: setup.target_radius_mm,
        policy: o.policy.clone(),
        checkpoints,
        gated_duty_cycle: br.as_ref().map(|b| b.gated_duty_cycle),
        time_waited_s: br.as_ref().map(|b| b.time_waited_s),
        max_lateral_force_n: br.as_ref().map(|b| b.max_lateral_force_n),
        target_motion_mm: br.as_ref().map(|b| b.target_motion_mm),
        breathing: br,
    })
}
