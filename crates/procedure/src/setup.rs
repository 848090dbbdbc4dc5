//! What the runs of a batch share: the host's DICOM node ([`Rig`]), the planning scan sent
//! over it, the plan made on what the host received, and the anatomy the check scans are
//! rendered from ([`prepare`]).

use crate::breath::{breathing_scene, patient_clearance, pleura_depth};
use crate::error::{ProcedureError, Result};
use crate::host::Line;
use crate::options::Options;
use crate::record::ScanRecord;
use crate::robot::RobotFrame;
use crate::scanner::Anatomy;
use dicom_node::{NodeConfig, NodeHandle, StorageNode, store_files};
use imaging::io::dicom::{WriteOptions, write_series};
use imaging::plan::PlanOptions;
use imaging::synth::{SynthCt, mird_ct};
use imaging::volume::Volume;
use imaging::{CtPatientConfig, load_ct};
use indicatif::ProgressBar;
use kinematics::JointVector;
use nalgebra::Vector3;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// AE title of the simulated scanner.
pub const SCANNER_AE: &str = "SIMCT";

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
    pub(crate) fn send(&self, vol: &Volume, uid: &str) -> Result<(PathBuf, f64)> {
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

    /// Removes a received series' folder unless the batch keeps its files.
    pub(crate) fn done_with(&self, dir: &Path) {
        if !self.keep {
            let _ = std::fs::remove_dir_all(dir);
        }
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
    let planning = ScanRecord::of(&uid, &planning_ct, ctdi, transfer_s);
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
