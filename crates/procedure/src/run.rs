//! One simulated CT-guided biopsy, end to end: planning scan, registration, alignment,
//! insertion in steps, check scans over DICOM, localisation, correction, confirmation.
//!
//! Two parties meet only through the DICOM storage node and the robot commands: the
//! [`Simulator`] (scanner, patient, robot errors; it holds the truth) and the [`Host`]
//! (it reads what the node stored, finds the needle, decides). The truth is read back only
//! to score the run (tip-to-target).

use crate::breath::{
    Breath, BreathingOptions, BreathingRecord, Correspondence, Embedded, breathing_scene,
    patient_clearance, pleura_depth,
};
use crate::host::{Decision, Host, Line, Policy};
pub use crate::record::{Checkpoint, ProcedureRecord, ScanRecord};
use crate::robot::{GuideRobot, RobotFrame};
use crate::scanner::{Anatomy, ScanContents, ScannerSettings, check_scan};
use crate::sim::{Draw, ErrorModel, NeedleTruth, pushed_target, rotation_between};
use dicom_node::{NodeConfig, NodeHandle, StorageNode, store_files};
use imaging::io::dicom::{WriteOptions, write_series};
use imaging::needle::{NeedleOptions, NeedlePrior, locate_needle};
use imaging::plan::PlanOptions;
use imaging::synth::{SynthCt, mird_ct};
use imaging::volume::Volume;
use imaging::{CtPatientConfig, load_ct};
use indicatif::ProgressBar;
use kinematics::JointVector;
use nalgebra::{Point3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// What can stop a procedure run.
#[derive(Debug, thiserror::Error)]
pub enum ProcedureError {
    /// Reading a scan or a label map.
    #[error(transparent)]
    Import(#[from] imaging::ImportError),
    /// The DICOM node or the transfer.
    #[error("DICOM: {0}")]
    Dicom(#[from] dicom_node::NodeError),
    /// A folder or file.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The error.
        source: std::io::Error,
    },
    /// The node did not hand on the series sent.
    #[error("series {uid} was not handed on by the node: {detail}")]
    NotReceived {
        /// The series.
        uid: String,
        /// What the node reported instead.
        detail: String,
    },
    /// The target label is empty.
    #[error("{path}: no voxel with label {label}")]
    EmptyTarget {
        /// The label map.
        path: PathBuf,
        /// The label.
        label: u32,
    },
    /// Planning failed or found no path.
    #[error("planning: {0}")]
    Plan(String),
    /// The simulated robot (the twin) could not be built.
    #[error("the simulated robot: {0}")]
    Robot(String),
    /// No needle in the check scans of a checkpoint.
    #[error("seed {seed}: no needle found in two check scans at depth {depth_mm:.0} mm")]
    NoNeedle {
        /// The run's seed.
        seed: u64,
        /// The commanded depth (mm).
        depth_mm: f64,
    },
    /// The breathing patient: its settings, its trace, or a gate that did not open.
    #[error("breathing: {0}")]
    Breathing(String),
}

/// Results of this module.
pub type Result<T> = std::result::Result<T, ProcedureError>;

/// Effective dose per DLP for the chest (mSv per mGy cm).
pub const CHEST_MSV_PER_MGY_CM: f64 = 0.014;
/// Check scans after which a run that is not done stops (recorded as not converged).
pub const MAX_CHECK_SCANS: usize = 12;
/// AE title of the simulated scanner.
pub const SCANNER_AE: &str = "SIMCT";

/// Durations of the procedure's steps (s), for its modelled time.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Timing {
    /// Aligning the guide to the planned line.
    pub align_s: f64,
    /// Insertion speed (mm/s).
    pub insert_mm_per_s: f64,
    /// Retraction speed (mm/s).
    pub retract_mm_per_s: f64,
    /// A check scan: table move, breath hold, scan, reconstruction, transfer.
    pub scan_s: f64,
    /// The operator's review of each decision.
    pub review_s: f64,
    /// A re-aim of the guide.
    pub reaim_s: f64,
}

impl Default for Timing {
    fn default() -> Self {
        Self {
            align_s: 30.0,
            insert_mm_per_s: 2.0,
            retract_mm_per_s: 5.0,
            scan_s: 25.0,
            review_s: 10.0,
            reaim_s: 5.0,
        }
    }
}

/// Everything a procedure run is set up with.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Options {
    /// The scanner.
    pub scanner: ScannerSettings,
    /// The error sources.
    pub errors: ErrorModel,
    /// The host's rules.
    pub policy: Policy,
    /// Step durations.
    pub timing: Timing,
    /// Margin of a check scan beyond the needle's expected extent in z (mm).
    pub scan_margin_mm: f64,
    /// A breathing patient (none: the patient holds still).
    #[serde(default)]
    pub breathing: Option<BreathingOptions>,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            scanner: ScannerSettings::default(),
            errors: ErrorModel::default(),
            policy: Policy::default(),
            timing: Timing::default(),
            scan_margin_mm: 8.0,
            breathing: None,
        }
    }
}

/// What the host takes off a scan's findings on a breathing patient (mm).
#[derive(Clone, Copy, Debug)]
struct Shifts {
    target: Vector3<f64>,
    tip: Vector3<f64>,
    skin: Vector3<f64>,
}

/// The planning scan, its plan, and the anatomy check scans are rendered from: shared by
/// the runs of a batch.
pub struct Setup {
    /// The anatomy on the check-scan grid.
    pub anatomy: Anatomy,
    /// The planned line.
    pub plan: Line,
    /// Planned target (LPS mm).
    pub target: Vector3<f64>,
    /// Nodule radius (mm, equivalent sphere of the target label).
    pub target_radius_mm: f64,
    /// Whether the nodule is rendered by the simulator (the phantom) or part of the CT.
    pub rendered_nodule: bool,
    /// The planning scan.
    pub planning: ScanRecord,
    /// Where the simulated robot stands (the twin places the guide from it).
    pub robot: RobotFrame,
    /// Depth along the plan at which the needle enters the lung (mm), if it does.
    pub pleura_depth_mm: Option<f64>,
    /// With breathing: the robot's clearance to the patient at the pre-insertion pose (mm)
    /// at end-expiration and at the deepest breath the trace draws.
    pub breath_clearance_mm: Option<[f64; 2]>,
}

/// Where the planning CT comes from.
#[derive(Clone, Debug)]
pub enum Patient {
    /// The MIRD phantom with its nodule (right upper lobe).
    Phantom,
    /// A CT and a label map marking the target.
    Ct {
        /// The CT (DICOM folder, NRRD or NIfTI).
        ct: PathBuf,
        /// The label map.
        labels: PathBuf,
        /// The target's label.
        label: u32,
    },
}

/// The host's DICOM node and the folders of a batch.
pub struct Rig {
    node: NodeHandle,
    addr: String,
    sim_dir: PathBuf,
    keep: bool,
}

impl Rig {
    /// Starts the host's node on a free loopback port, storing under `work/received`;
    /// the simulated scanner writes under `work/scanner`.
    pub fn start(work: &Path, keep: bool) -> Result<Self> {
        let recv = work.join("received");
        let mut cfg = NodeConfig::new("CTBOT", &recv);
        cfg.allowed_calling = vec![SCANNER_AE.into()];
        let node = StorageNode::bind("127.0.0.1:0", cfg)?.spawn();
        let addr = node.addr().to_string();
        let sim_dir = work.join("scanner");
        std::fs::create_dir_all(&sim_dir).map_err(|source| ProcedureError::Io {
            what: format!("creating {}", sim_dir.display()),
            source,
        })?;
        Ok(Self {
            node,
            addr,
            sim_dir,
            keep,
        })
    }

    /// The scanner sends `vol` as series `uid`; returns the folder the host's node stored
    /// it in and the seconds from the first C-STORE to the hand-on.
    fn send(&self, vol: &Volume, uid: &str) -> Result<(PathBuf, f64)> {
        let dir = self.sim_dir.join(uid);
        let o = WriteOptions {
            series_uid: uid.into(),
            ..WriteOptions::default()
        };
        let files = write_series(vol, &dir, &o)?;
        let t = Instant::now();
        store_files(&self.addr, SCANNER_AE, "CTBOT", &files)?;
        let (s, other) = self.node.next_series(Duration::from_secs(60));
        let s = s.ok_or_else(|| ProcedureError::NotReceived {
            uid: uid.into(),
            detail: format!("{other:?}"),
        })?;
        if s.series_uid != uid {
            return Err(ProcedureError::NotReceived {
                uid: uid.into(),
                detail: format!("it handed on {} instead", s.series_uid),
            });
        }
        let secs = t.elapsed().as_secs_f64();
        if !self.keep {
            let _ = std::fs::remove_dir_all(&dir);
        }
        Ok((s.dir, secs))
    }

    fn done_with(&self, dir: &Path) {
        if !self.keep {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
}

fn dose(uid: &str, vol: &Volume, ctdi: f64, transfer_s: f64) -> ScanRecord {
    let g = &vol.grid;
    let length_cm = g.dims[2] as f64 * g.spacing[2] / 10.0;
    ScanRecord {
        series_uid: uid.into(),
        slices: g.dims[2],
        z_range_mm: [
            g.origin.z,
            g.origin.z + g.spacing[2] * (g.dims[2] - 1) as f64,
        ],
        slice_mm: g.spacing[2],
        length_cm,
        ctdi_mgy: ctdi,
        dlp_mgy_cm: ctdi * length_cm,
        transfer_s,
    }
}

/// Takes the planning scan (sent to the host over DICOM), plans on what the host
/// received, and samples the anatomy around the planned path.
pub fn prepare(patient: &Patient, o: &Options, rig: &Rig, progress: &ProgressBar) -> Result<Setup> {
    progress.set_message("planning scan");
    let (planning_ct, target, radius, rendered) = match patient {
        Patient::Phantom => {
            let synth = SynthCt::default();
            let (ct, _) = mird_ct(&synth);
            let (c, r) = synth
                .nodule
                .ok_or_else(|| ProcedureError::Plan("the phantom has no nodule".into()))?;
            (ct, Vector3::from(c), r, true)
        }
        Patient::Ct { ct, labels, label } => {
            let v = load_ct(ct, None, &ProgressBar::hidden())?;
            let spec = imaging::labels::StructureSpec {
                path: labels.clone(),
                segment: Some(label.to_string()),
            };
            let t = imaging::labels::target_point(&spec, &v.grid, None).map_err(|e| match e {
                imaging::labels::LabelError::Empty { .. }
                | imaging::labels::LabelError::UnknownSegment { .. } => {
                    ProcedureError::EmptyTarget {
                        path: labels.clone(),
                        label: *label,
                    }
                }
                other => ProcedureError::Plan(other.to_string()),
            })?;
            let r = (t.volume_ml * 1e3 * 3.0 / (4.0 * std::f64::consts::PI)).cbrt();
            (v, t.centroid, r, false)
        }
    };
    let uid = "1.2.826.0.1.3680043.10.1291.3.1".to_string();
    let (dir, transfer_s) = rig.send(&planning_ct, &uid)?;
    let ctdi = o.scanner.planning_ctdi_mgy;
    let planning = dose(&uid, &planning_ct, ctdi, transfer_s);
    drop(planning_ct);
    // The host plans on what it received.
    let received = load_ct(&dir, None, &ProgressBar::hidden())?;
    rig.done_with(&dir);
    progress.set_message("planning the needle path");
    let scene_cfg = collision::scene::SceneConfig {
        patient: collision::scene::PatientConfig::None,
        ..Default::default()
    };
    let cfg = CtPatientConfig {
        target_lps_mm: Some(target.into()),
        ..CtPatientConfig::default()
    };
    let plan_options = PlanOptions::default();
    let (patient_model, scene, result) =
        imaging::cli::plan_volume(received.clone(), &cfg, &scene_cfg, &plan_options, &target)
            .map_err(|e| ProcedureError::Plan(format!("{e:#}")))?;
    let best = result
        .plans
        .first()
        .ok_or_else(|| ProcedureError::Plan("no feasible needle path to the target".into()))?;
    let plan = Line::new(
        Vector3::from(best.entry_lps_mm),
        Vector3::from(best.direction),
    );
    let robot = RobotFrame {
        placement: patient_model.placement.clone(),
        base: *scene.base_pose(),
        q_pre: JointVector::from_column_slice(&best.q_pre),
        standoff: plan_options.reach.standoff,
    };
    // On a breathing patient: does the robot at the pre-insertion pose clear the patient
    // at the deepest breath too (the chest rises toward the needle driver)?
    let breath_clearance_mm = match &o.breathing {
        Some(b) => {
            progress.set_message("the collision scene at a deep inhale");
            let deep = b.trace.deep_factor.max(1.0) + b.trace.baseline_sd * 3.0;
            let clearance = |s: f64| {
                breathing_scene(&scene, &patient_model.placement, &b.field, s)
                    .map(|sc| patient_clearance(&sc, &robot.q_pre).unwrap_or(f64::INFINITY) * 1e3)
                    .map_err(|e| ProcedureError::Plan(format!("the scene at breath {s}: {e}")))
            };
            Some([clearance(0.0)?, clearance(deep)?])
        }
        None => None,
    };
    drop((patient_model, scene));
    progress.set_message("sampling the anatomy for the check scans");
    let e = plan.e();
    let z = [e.z.min(target.z) - 35.0, e.z.max(target.z) + 35.0];
    let anatomy = if rendered {
        Anatomy::new(&o.scanner, z)
    } else {
        Anatomy::from_volume(&received, &o.scanner, z)
    };
    let depth = (target - plan.e()).dot(&plan.d());
    let pleura_depth_mm = pleura_depth(&anatomy.volume, &plan.e(), &plan.d(), depth);
    Ok(Setup {
        anatomy,
        plan,
        target,
        target_radius_mm: radius,
        rendered_nodule: rendered,
        planning,
        robot,
        pleura_depth_mm,
        breath_clearance_mm,
    })
}

/// The simulator: scanner, patient and robot truth.
pub struct Simulator<'a> {
    setup: &'a Setup,
    o: &'a Options,
    draw: Draw,
    robot: Option<GuideRobot>,
    /// The guide's last commanded line.
    command: Option<Line>,
    /// The line the guide really holds (true frame).
    held: Option<(Vector3<f64>, Vector3<f64>)>,
    needle: Option<NeedleTruth>,
    target: Vector3<f64>,
    scans: usize,
    seed: u64,
}

impl<'a> Simulator<'a> {
    /// A patient and robot with the errors of `seed`: the twin places the guide unless
    /// the error model draws its errors instead ([`ErrorModel::twin`]).
    pub fn new(setup: &'a Setup, o: &'a Options, seed: u64) -> Result<Self> {
        let robot = if o.errors.twin {
            Some(GuideRobot::new(setup.robot.clone(), seed).map_err(ProcedureError::Robot)?)
        } else {
            None
        };
        Ok(Self {
            setup,
            o,
            draw: Draw::new(&o.errors, seed, &setup.plan.e(), &setup.plan.d()),
            robot,
            command: None,
            held: None,
            needle: None,
            target: setup.target,
            scans: 0,
            seed,
        })
    }

    /// Sends the guide to a commanded line and returns the line it really holds in the
    /// patient: the twin's (or the drawn compliance's) line, through the registration
    /// error.
    fn real(&mut self, cmd: &Line) -> (Vector3<f64>, Vector3<f64>) {
        let iso = self.draw.registration;
        let (e, d) = match &mut self.robot {
            Some(r) => r.place(&cmd.e(), &cmd.d()),
            None => (
                cmd.e() + self.draw.compliance_offset,
                self.draw.compliance_tilt * cmd.d(),
            ),
        };
        let e = (iso * Point3::from(e)).coords;
        let d = (iso.rotation * d).normalize();
        self.command = Some(*cmd);
        self.held = Some((e, d));
        (e, d)
    }

    /// Aligns the guide to `cmd` with the needle tip at the skin.
    pub fn align(&mut self, cmd: &Line) {
        let (e, d) = self.real(cmd);
        // The needle meets the skin at the real guide line's entry point.
        self.needle = Some(NeedleTruth::at_skin(e, d, self.draw.bevel_angle));
    }

    /// Inserts to the commanded depth. On a breathing patient the part inserted into the
    /// lung lands where the lung was, relative to the needle driver, when the insertion
    /// ended: shifted by the driver's follow less the lung's displacement, ramped over
    /// the part inserted; the tip then sits in the lung ([`Breath::embed`]).
    pub fn insert_to(&mut self, depth_mm: f64, breath: Option<&mut Breath>) {
        let real = (depth_mm - self.o.errors.depth_shortfall_mm).max(0.0);
        let k = self.draw.curvature;
        let pleura = self.setup.pleura_depth_mm;
        if let Some(n) = &mut self.needle {
            let now = n.depth();
            if real > now {
                n.insert(real - now, k);
            }
            if let (Some(b), Some(pl)) = (breath, pleura) {
                let d = n.depth();
                if d > pl {
                    let rel = b.relative(&n.tip());
                    if real > now {
                        let from = now.max(pl);
                        n.shift_from(from, &(-rel));
                    }
                    b.embed(Some(Embedded {
                        tip: n.tip(),
                        dir: n.tip_dir,
                        lung_mm: d - pl,
                        rest: b.relative(&n.tip()),
                    }));
                } else {
                    b.embed(None);
                }
            }
            let (tip, dir) = (n.tip(), n.tip_dir);
            if self.setup.rendered_nodule {
                self.target = pushed_target(
                    &self.setup.target,
                    self.setup.target_radius_mm,
                    self.draw.push_mm,
                    &tip,
                    &dir,
                );
            }
        }
    }

    /// Re-aims the guide by `r` with the needle in tissue.
    pub fn steer(&mut self, r: &Rotation3<f64>) {
        let eff = self.draw.steering;
        if self.robot.is_some()
            && let (Some(cmd), Some((_, d0))) = (self.command, self.held)
        {
            // The twin turns the guide about the skin hole; the tip turns by the share
            // the tissue lets through of the turn the guide really made.
            let (_, d1) = self.real(&Line::new(cmd.e(), r * cmd.d()));
            let turned = rotation_between(&d0, &d1);
            let part = Rotation3::from_scaled_axis(turned.scaled_axis() * eff);
            if let Some(n) = &mut self.needle {
                n.steer(&part, &turned);
            }
            return;
        }
        let part = Rotation3::from_scaled_axis(r.scaled_axis() * eff);
        let dir = self
            .needle
            .as_ref()
            .map(|n| n.tip_dir)
            .unwrap_or(Vector3::z());
        let bl = self.draw.backlash(&self.o.errors, &dir);
        if let Some(n) = &mut self.needle {
            // Backlash: a lateral slip of the guide, felt at the tip as a tilt over the depth.
            let tilt = Rotation3::from_scaled_axis(dir.cross(&bl) / n.depth().max(10.0));
            n.steer(&(tilt * part), r);
        }
    }

    /// Pulls back to the commanded depth and re-aims the guide to `cmd` through the hole
    /// (on a breathing patient the tip leaves the lung when pulled back past the pleura).
    pub fn retract_and_realign(&mut self, depth_mm: f64, cmd: &Line, breath: Option<&mut Breath>) {
        if let (Some(b), Some(pl)) = (breath, self.setup.pleura_depth_mm)
            && depth_mm - self.o.errors.depth_shortfall_mm <= pl
        {
            b.embed(None);
        }
        let real = (depth_mm - self.o.errors.depth_shortfall_mm).max(0.0);
        let (_, d) = self.real(cmd);
        let d = if self.robot.is_some() {
            d
        } else {
            let bl = self.draw.backlash(&self.o.errors, &d);
            (d + bl / 100.0).normalize()
        };
        if let Some(n) = &mut self.needle {
            n.retract_to(real);
            n.realign(d);
        }
    }

    /// A check scan of z range `z` (mm), rendered and written as a series. On a breathing
    /// patient (`motion`: the breath and its internal values over the X-ray time) the
    /// nodule is rendered over the positions it passes (blurred) and the needle at the
    /// mean breath: its part in the lung with the lung, the rest with the chest wall.
    pub fn scan(&mut self, z: [f64; 2], motion: Option<(&Breath, &[f64])>) -> (Volume, String) {
        self.scans += 1;
        let g = &self.setup.anatomy.volume.grid;
        let k = |z: f64| {
            ((z - g.origin.z) / g.spacing[2])
                .round()
                .clamp(0.0, (g.dims[2] - 1) as f64) as usize
        };
        let (k0, k1) = (k(z[0].min(z[1])), k(z[0].max(z[1])) + 1);
        let mut contents = ScanContents {
            nodule: self
                .setup
                .rendered_nodule
                .then(|| (self.target.into(), self.setup.target_radius_mm)),
            metal: self.needle.as_ref().map(|n| n.metal()).unwrap_or_default(),
            ..ScanContents::default()
        };
        if let Some((b, svals)) = motion {
            let mean = svals.iter().sum::<f64>() / svals.len().max(1) as f64;
            if self.setup.rendered_nodule {
                contents.nodule_path = svals
                    .iter()
                    .map(|&sv| (self.target + b.lung(&self.target, sv)).into())
                    .collect();
            }
            // The needle runs from the skin hole, which moves with the chest wall, to
            // its tip, which sits in the lung and moves with it once past the pleura:
            // the displacement ramps linearly between them (the needle stays straight
            // and turns). The outside shaft moves with the skin hole.
            let pleura = self.setup.pleura_depth_mm.unwrap_or(f64::INFINITY);
            let (entry, dir, tip, depth_tip) = match &self.needle {
                Some(n) => (n.path[0], n.shaft_dir, n.tip(), n.depth()),
                None => Default::default(),
            };
            let wall = b.wall(mean);
            let at_tip = if depth_tip > pleura {
                b.lung(&tip, mean)
            } else {
                wall
            };
            let moved = |p: [f64; 3]| -> [f64; 3] {
                let p = Vector3::from(p);
                let u = ((p - entry).dot(&dir) / depth_tip.max(1e-9)).clamp(0.0, 1.0);
                (p + wall + (at_tip - wall) * u).into()
            };
            for m in &mut contents.metal {
                m.a = moved(m.a);
                m.b = moved(m.b);
            }
        }
        let vol = check_scan(
            &self.setup.anatomy,
            &self.o.scanner,
            &contents,
            k0..k1,
            self.seed.wrapping_mul(1000).wrapping_add(self.scans as u64),
        );
        let uid = format!("1.2.826.0.1.3680043.10.1291.4.{}.{}", self.seed, self.scans);
        (vol, uid)
    }

    /// The model scan at a breath-hold of internal value `s`: the nodule where the lung
    /// holds it, no needle yet.
    pub fn scan_held(
        &mut self,
        z: [f64; 2],
        b: &Breath,
        s: f64,
        seed: u64,
        i: usize,
    ) -> (Volume, String) {
        let (vol, _) = self.scan(z, Some((b, &[s])));
        (vol, format!("1.2.826.0.1.3680043.10.1291.5.{seed}.{i}"))
    }

    /// Truth: the tip's distance from the target centre (mm).
    pub fn tip_to_target(&self) -> f64 {
        self.needle
            .as_ref()
            .map(|n| (n.tip() - self.target).norm())
            .unwrap_or(f64::INFINITY)
    }

    /// Guide moves that stopped at a joint limit (the twin's robot; 0 for the drawn one).
    pub fn moves_at_limit(&self) -> usize {
        self.robot
            .as_ref()
            .map(GuideRobot::moves_at_limit)
            .unwrap_or(0)
    }

    /// Truth: the tip.
    pub fn tip(&self) -> Vector3<f64> {
        self.needle.as_ref().map(|n| n.tip()).unwrap_or_default()
    }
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
        scans.push(dose(&uid, &vol, o.scanner.check_ctdi_mgy, transfer_s));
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
                b.set_target(sim.target);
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
                let scan = dose(&uid, &vol, o.scanner.check_ctdi_mgy, transfer_s);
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

/// Median and 90th percentile of `v` (nearest rank).
pub fn median_p90(v: &[f64]) -> (f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let rank = |q: f64| s[((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
    (rank(0.5), rank(0.9))
}
