//! `ctbot receive`, `ctbot locate-needle` and `ctbot procedure`: their flags and runs.

use crate::breath::BreathingOptions;
use crate::host::Policy;
use crate::options::Options;
use crate::record::ProcedureRecord;
use crate::run::run_one;
use crate::setup::{Patient, Rig, prepare};
use anyhow::{Context, Result, bail};
use dicom_node::{NodeConfig, NodeEvent, StorageNode};
use imaging::needle::{NeedleOptions, NeedlePrior, locate_needle};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Flags of `ctbot receive`.
#[derive(clap::Args, Debug, Clone)]
pub struct ReceiveArgs {
    /// TCP port to listen on (0: any free port, printed).
    #[arg(long, default_value_t = 11112)]
    pub port: u16,
    /// Address to bind.
    #[arg(long, default_value = "0.0.0.0")]
    pub bind: String,
    /// The node's AE title.
    #[arg(long, default_value = "CTBOT")]
    pub ae_title: String,
    /// Calling AE titles allowed (repeatable; none: any).
    #[arg(long = "allow", value_name = "AE")]
    pub allow: Vec<String>,
    /// Folder the series are written under (`DIR/<SeriesInstanceUID>/`).
    #[arg(long)]
    pub out: PathBuf,
    /// Exit 0 after the first completed series.
    #[arg(long)]
    pub once: bool,
}

/// Runs `ctbot receive` until `stop` is set (or after one series with `--once`).
pub fn receive(a: &ReceiveArgs, stop: Arc<AtomicBool>) -> Result<()> {
    let mut cfg = NodeConfig::new(&a.ae_title, &a.out);
    cfg.allowed_calling = a.allow.clone();
    let node =
        StorageNode::bind((a.bind.as_str(), a.port), cfg).map_err(|e| anyhow::anyhow!("{e}"))?;
    let addr = node.local_addr();
    let h = node.spawn();
    eprintln!(
        "DICOM storage node {} listening on {addr}, writing under {}",
        a.ae_title,
        a.out.display()
    );
    while !stop.load(Ordering::SeqCst) {
        match h.events.recv_timeout(Duration::from_millis(200)) {
            Ok(e @ NodeEvent::Series(_)) => {
                println!("{e}");
                if a.once {
                    break;
                }
            }
            Ok(e) => eprintln!("{e}"),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                bail!("the DICOM node stopped")
            }
        }
    }
    h.stop();
    Ok(())
}

/// Flags of `ctbot locate-needle`.
#[derive(clap::Args, Debug, Clone)]
pub struct LocateArgs {
    /// The check scan (DICOM folder, NRRD or NIfTI).
    #[arg(long)]
    pub ct: PathBuf,
    /// The series to read from a DICOM folder with several (SeriesInstanceUID).
    #[arg(long)]
    pub series: Option<String>,
    /// A plan (`ctbot plan --json` output, or one plan object) used as a prior.
    #[arg(long)]
    pub plan: Option<PathBuf>,
    /// Write the result as JSON here ("-": standard output).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// HU at or above which a voxel is metal.
    #[arg(long, default_value_t = 2000.0)]
    pub threshold_hu: f32,
}

/// Reads a plan prior: a `ctbot plan --json` result (its first plan) or one plan.
fn read_prior(p: &Path) -> Result<NeedlePrior> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", p.display()))?;
    let plan = v.get("plans").and_then(|ps| ps.get(0)).unwrap_or(&v);
    let point = |k: &str| -> Result<[f64; 3]> {
        let a = plan
            .get(k)
            .and_then(|x| x.as_array())
            .with_context(|| format!("{}: no {k}", p.display()))?;
        if a.len() != 3 {
            bail!("{}: {k} is not three numbers", p.display());
        }
        let mut out = [0.0; 3];
        for (o, x) in out.iter_mut().zip(a) {
            *o = x
                .as_f64()
                .with_context(|| format!("{}: {k} is not three numbers", p.display()))?;
        }
        Ok(out)
    };
    Ok(NeedlePrior {
        entry_lps_mm: point("entry_lps_mm")?,
        target_lps_mm: point("target_lps_mm")?,
    })
}

/// Runs `ctbot locate-needle`.
pub fn locate(a: &LocateArgs) -> Result<()> {
    if let Some(d) = a
        .json
        .as_deref()
        .and_then(Path::parent)
        .filter(|d| !d.as_os_str().is_empty())
    {
        std::fs::create_dir_all(d)
            .with_context(|| format!("--json: cannot create {}", d.display()))?;
    }
    let prior = a.plan.as_deref().map(read_prior).transpose()?;
    let vol = imaging::load_ct(&a.ct, a.series.as_deref(), &ProgressBar::hidden())?;
    let o = NeedleOptions {
        threshold_hu: a.threshold_hu,
        ..NeedleOptions::default()
    };
    let d = locate_needle(&vol, prior.as_ref(), &o);
    let r = |v: [f64; 3]| v.map(|x| (x * 100.0).round() / 100.0);
    if d.found {
        eprintln!(
            "needle: tip {:?} mm, axis {:?}, entry {:?} mm{}, {:.0} mm seen, bend {:.1} mm, confidence {:.2} ({:.3} s)",
            r(d.tip_lps_mm),
            d.axis.map(|x| (x * 1000.0).round() / 1000.0),
            r(d.entry_lps_mm),
            if d.entry_seen {
                ""
            } else {
                " (skin not in the scan)"
            },
            d.length_mm,
            d.bend_mm,
            d.confidence,
            d.elapsed_s
        );
    } else {
        eprintln!(
            "no needle: {} metal voxel(s) in {} component(s); rejected: {} too short, {} not straight, {} not in the body",
            d.candidate_voxels,
            d.components,
            d.rejected.too_short,
            d.rejected.not_straight,
            d.rejected.not_in_body
        );
    }
    let text = serde_json::to_string_pretty(&d)? + "\n";
    match a.json.as_deref() {
        Some(p) if p.as_os_str() != "-" => {
            std::fs::write(p, text).with_context(|| format!("writing {}", p.display()))?
        }
        _ => print!("{text}"),
    }
    Ok(())
}

/// `ctbot replay` of a procedure: its record (`procedure.json`) and the check scans kept
/// beside it (`--keep-scans`: `scans/received/<SeriesInstanceUID>/`); the host's side is
/// run again on them and must give the recorded detections and decisions.
pub fn replay_procedure(record: &Path) -> Result<()> {
    let text =
        std::fs::read_to_string(record).with_context(|| format!("reading {}", record.display()))?;
    let rec: ProcedureRecord = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a procedure record", record.display()))?;
    let scans = record
        .parent()
        .unwrap_or(Path::new("."))
        .join("scans")
        .join("received");
    if !scans.is_dir() {
        bail!(
            "{}: no check scans beside the record (run ctbot procedure with --keep-scans)",
            scans.display()
        );
    }
    let r = crate::replay::replay(&rec, &scans)?;
    println!(
        "replayed {} checkpoint(s) of seed {}: largest tip difference {:.3e} mm, {} decision(s) and {} depth(s) differing",
        r.checkpoints,
        rec.seed,
        r.max_tip_difference_mm,
        r.decisions_differing.len(),
        r.depths_differing.len()
    );
    if !r.decisions_differing.is_empty()
        || !r.depths_differing.is_empty()
        || r.max_tip_difference_mm > 1e-6
    {
        bail!("the replay differs from the record: {r:?}");
    }
    Ok(())
}

/// Flags of `ctbot procedure`.
#[derive(clap::Args, Debug, Clone)]
pub struct ProcedureArgs {
    /// A planning CT instead of the MIRD phantom (DICOM folder, NRRD or NIfTI).
    #[arg(long, requires = "target_label")]
    pub ct: Option<PathBuf>,
    /// Label map marking the target in `--ct`.
    #[arg(long)]
    pub target_label: Option<PathBuf>,
    /// The target's label in `--target-label`.
    #[arg(long, default_value_t = 1)]
    pub label: u32,
    /// Procedures to run (seeds seed, seed+1, ...).
    #[arg(long, default_value_t = 1)]
    pub runs: usize,
    /// Seed of the first run.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Observe the check scans only: no re-aim, no re-insertion.
    #[arg(long)]
    pub no_correction: bool,
    /// Also run every seed without correction and report both side by side (with
    /// --breathing: without gating and tracking).
    #[arg(long)]
    pub compare: bool,
    /// A breathing patient: the target moves with the breath; the needle advances and
    /// check scans are taken at end-expiration, the driver follows the target's predicted
    /// motion (docs/PROCEDURE.md, "The breathing patient").
    #[arg(long)]
    pub breathing: bool,
    /// With --breathing: no gating and no tracking (the still patient's loop, for
    /// comparison).
    #[arg(long, requires = "breathing")]
    pub no_gating: bool,
    /// With --breathing: replay this recorded trace (CSV of `t_s,value`, 0 at
    /// end-expiration, 1 a normal breath's inhale) instead of the seeded model.
    #[arg(long, value_name = "CSV", requires = "breathing")]
    pub trace: Option<PathBuf>,
    /// Output folder: procedure.json (one run) or runs.json.
    #[arg(long, default_value = "procedure-report")]
    pub report: PathBuf,
    /// Keep the check scans (under the report folder's `scans/`).
    #[arg(long)]
    pub keep_scans: bool,
    /// Slice thickness of the check scans (mm).
    #[arg(long, default_value_t = 1.25)]
    pub slice_mm: f64,
    /// Show each checkpoint in 3D Slicer: an OpenIGTLink server on this address
    /// (e.g. 127.0.0.1:18944) sending the check scan, the needle and the path.
    #[arg(long, value_name = "ADDR")]
    pub igtl: Option<String>,
    /// Show each checkpoint in Foxglove: a live view (Foxglove WebSocket) on this address
    /// (e.g. 127.0.0.1:8765): the scene (needle, plan, target, corrected path) and the
    /// checkpoint records.
    #[arg(long, value_name = "ADDR")]
    pub live: Option<String>,
    /// With --igtl or --live: wait up to this many seconds for a client of each before
    /// starting, and for the clients to disconnect at the end (so that they get
    /// everything sent).
    #[arg(long, default_value_t = 0.0)]
    pub wait: f64,
    /// Less output.
    #[arg(long)]
    pub quiet: bool,
}

/// The summary of a batch.
#[derive(Serialize)]
struct Summary {
    tip_to_target_mm: Stat,
    check_scans: Count,
    effective_dose_msv: Stat,
    duration_s: Stat,
    within_2_7_mm: f64,
    not_converged: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    breathing: Option<BreathingSummary>,
}

#[derive(Serialize)]
struct BreathingSummary {
    gated_duty_cycle: Stat,
    time_waited_s: Stat,
    max_lateral_force_n: Stat,
    lateral_force_p95_n: Stat,
    compliant_hold_s: Stat,
    target_motion_mm: Stat,
}

#[derive(Serialize)]
struct Stat {
    median: f64,
    p90: f64,
}

#[derive(Serialize)]
struct Count {
    median: f64,
    mean: f64,
}

fn summary(runs: &[ProcedureRecord]) -> Summary {
    let stat = |f: &dyn Fn(&ProcedureRecord) -> f64| {
        let v: Vec<f64> = runs.iter().map(f).collect();
        let (median, p90) = median_p90(&v);
        Stat { median, p90 }
    };
    let scans: Vec<f64> = runs.iter().map(|r| r.check_scans as f64).collect();
    Summary {
        tip_to_target_mm: stat(&|r| r.tip_to_target_mm),
        check_scans: Count {
            median: median_p90(&scans).0,
            mean: scans.iter().sum::<f64>() / scans.len().max(1) as f64,
        },
        effective_dose_msv: stat(&|r| r.effective_dose_msv),
        duration_s: stat(&|r| r.duration_s),
        within_2_7_mm: runs.iter().filter(|r| r.tip_to_target_mm <= 2.7).count() as f64
            / runs.len().max(1) as f64,
        not_converged: runs.iter().filter(|r| !r.converged).count(),
        breathing: runs.iter().all(|r| r.breathing.is_some()).then(|| {
            let b = |f: &dyn Fn(&ProcedureRecord) -> Option<f64>| {
                let (median, p90) = median_p90(&runs.iter().filter_map(f).collect::<Vec<_>>());
                Stat { median, p90 }
            };
            BreathingSummary {
                gated_duty_cycle: b(&|r| r.gated_duty_cycle),
                time_waited_s: b(&|r| r.time_waited_s),
                max_lateral_force_n: b(&|r| r.max_lateral_force_n),
                lateral_force_p95_n: b(&|r| r.breathing.as_ref().map(|b| b.lateral_force_p95_n)),
                compliant_hold_s: b(&|r| r.breathing.as_ref().map(|b| b.compliant_hold_s)),
                target_motion_mm: b(&|r| r.target_motion_mm),
            }
        }),
    }
}

/// Runs `ctbot procedure`.
pub fn procedure(a: &ProcedureArgs) -> Result<()> {
    if a.runs == 0 {
        bail!("--runs must be at least 1");
    }
    if !(0.5..=10.0).contains(&a.slice_mm) {
        bail!("--slice-mm {} outside 0.5..=10", a.slice_mm);
    }
    std::fs::create_dir_all(&a.report)
        .with_context(|| format!("--report: cannot create {}", a.report.display()))?;
    let patient = match (&a.ct, &a.target_label) {
        (Some(ct), Some(l)) => Patient::Ct {
            ct: ct.clone(),
            labels: l.clone(),
            label: a.label,
        },
        (None, None) => Patient::Phantom,
        _ => bail!("--ct and --target-label go together"),
    };
    let mut o = Options::default();
    o.scanner.slice_mm = a.slice_mm;
    if a.breathing {
        let b = BreathingOptions {
            gating: !a.no_gating,
            recorded: a.trace.clone(),
            ..BreathingOptions::default()
        };
        b.check().map_err(|e| anyhow::anyhow!(e))?;
        if let Some(t) = &a.trace {
            // Read it now: a bad trace is an error before anything is planned.
            breathing::RecordedTrace::from_csv(t).map_err(|e| anyhow::anyhow!("--trace: {e}"))?;
        }
        o.breathing = Some(b);
    }
    let work = if a.keep_scans {
        a.report.join("scans")
    } else {
        std::env::temp_dir().join(format!("ctbot-procedure-{}", std::process::id()))
    };
    // The scratch folder goes when the run ends, also on an error.
    struct Scratch(Option<PathBuf>);
    impl Drop for Scratch {
        fn drop(&mut self) {
            if let Some(d) = &self.0 {
                let _ = std::fs::remove_dir_all(d);
            }
        }
    }
    let _scratch = Scratch((!a.keep_scans).then(|| work.clone()));
    let rig = Rig::start(&work, a.keep_scans)?;
    if !(0.0..=3600.0).contains(&a.wait) {
        bail!("--wait {} outside 0..=3600 s", a.wait);
    }
    let wait = (a.wait > 0.0).then(|| Duration::from_secs_f64(a.wait));
    let mut displays = crate::display::Displays::default();
    if let Some(addr) = &a.igtl {
        let d = crate::display::IgtlDisplay::start(addr, wait)
            .with_context(|| format!("--igtl {addr}"))?;
        eprintln!(
            "OpenIGTLink server for 3D Slicer on {} ({} client(s))",
            d.addr(),
            d.clients()
        );
        displays.igtl = Some(d);
    }
    if let Some(addr) = &a.live {
        let d = crate::display::LiveDisplay::start(addr, wait)
            .with_context(|| format!("--live {addr}"))?;
        eprintln!(
            "Foxglove live view on ws://{} ({} client(s))",
            d.addr(),
            d.clients()
        );
        displays.live = Some(d);
    }
    let bar = if a.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new_spinner()
    };
    bar.enable_steady_tick(Duration::from_millis(120));
    let setup = prepare(&patient, &o, &rig, &bar)?;
    bar.finish_and_clear();
    eprintln!(
        "plan: entry {:?} mm, target {:?} mm, depth {:.1} mm; planning scan {} slices, DLP {:.0} mGy cm",
        setup.plan.entry.map(|v| (v * 10.0).round() / 10.0),
        <[f64; 3]>::from(setup.target).map(|v| (v * 10.0).round() / 10.0),
        (setup.target - setup.plan.e()).dot(&setup.plan.d()),
        setup.planning.slices,
        setup.planning.dlp_mgy_cm
    );
    // (correction, gating) of each batch.
    let gating = !a.no_gating;
    if let Some([ex, inh]) = setup.breath_clearance_mm {
        eprintln!(
            "breathing: the robot's clearance to the patient at the pre-insertion pose {ex:.1} mm at end-expiration, {inh:.1} mm at the deepest breath"
        );
    }
    let modes: Vec<(bool, bool)> = match (a.compare, a.breathing) {
        (true, true) => vec![(!a.no_correction, true), (!a.no_correction, false)],
        (true, false) => vec![(true, gating), (false, gating)],
        (false, _) => vec![(!a.no_correction, gating)],
    };
    let total = (a.runs * modes.len()) as u64;
    let bar = if a.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total).with_style(
            ProgressStyle::with_template("procedures [{bar:40}] {pos}/{len} {msg} (eta {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        )
    };
    let verbose = a.runs == 1 && !a.quiet;
    let log = |s: String| {
        if verbose {
            bar.suspend(|| eprintln!("{s}"));
        }
    };
    let mut results: Vec<((bool, bool), Vec<ProcedureRecord>)> = Vec::new();
    for &(correct, gated) in &modes {
        let mut oo = o.clone();
        oo.policy = Policy {
            correct,
            ..Policy::default()
        };
        if let Some(b) = &mut oo.breathing {
            b.gating = gated;
        }
        let mut runs = Vec::with_capacity(a.runs);
        for i in 0..a.runs {
            let seed = a.seed + i as u64;
            let r = run_one(&setup, &oo, &rig, seed, &log, &displays)?;
            bar.set_message(format!("seed {seed}: {:.2} mm", r.tip_to_target_mm));
            bar.inc(1);
            runs.push(r);
        }
        results.push(((correct, gated), runs));
    }
    bar.finish_and_clear();
    displays.linger(Duration::from_secs_f64(a.wait));
    let name = |(correct, gated): (bool, bool)| {
        let c = if correct {
            "with correction"
        } else {
            "without correction"
        };
        match (a.breathing, gated) {
            (false, _) => c.to_string(),
            (true, true) => format!("breathing, gated and tracked, {c}"),
            (true, false) => format!("breathing, without gating, {c}"),
        }
    };
    for (mode, runs) in &results {
        let s = summary(runs);
        println!(
            "{} ({} run(s)): tip-to-target median {:.2} mm, p90 {:.2} mm, {:.0}% within 2.7 mm; check scans median {:.0} (mean {:.2}); effective dose median {:.2} mSv; time median {:.0} s",
            name(*mode),
            runs.len(),
            s.tip_to_target_mm.median,
            s.tip_to_target_mm.p90,
            100.0 * s.within_2_7_mm,
            s.check_scans.median,
            s.check_scans.mean,
            s.effective_dose_msv.median,
            s.duration_s.median,
        );
        if s.not_converged > 0 {
            println!(
                "  {} run(s) not done after {} check scans (stopped there, counted as they stood)",
                s.not_converged,
                crate::run::MAX_CHECK_SCANS
            );
        }
        if let Some(b) = &s.breathing {
            println!(
                "  breathing: target motion median {:.1} mm cranio-caudal; gate open {:.0}% of the time; waited median {:.0} s; lateral force on the needle in the lung: 95th percentile median {:.2} N, largest median {:.2} N, compliant hold median {:.1} s",
                b.target_motion_mm.median,
                100.0 * b.gated_duty_cycle.median,
                b.time_waited_s.median,
                b.lateral_force_p95_n.median,
                b.max_lateral_force_n.median,
                b.compliant_hold_s.median,
            );
        }
    }
    if a.runs == 1 && results.len() == 1 {
        let r = &results[0].1[0];
        let p = a.report.join("procedure.json");
        std::fs::write(&p, serde_json::to_string_pretty(r)? + "\n")
            .with_context(|| format!("writing {}", p.display()))?;
        if let Some(b) = &r.breathing {
            let m = a.report.join("breathing.mcap");
            crate::breath::write_recording(b, &m).map_err(|e| anyhow::anyhow!(e))?;
            println!(
                "breathing: target motion {:.1} mm cranio-caudal, gate open {:.0}%, waited {:.0} s, {} insert(s) held; lateral force in the lung {:.2} N (95th percentile), up to {:.2} N, compliant hold {:.1} s of {:.0} s; recording {}",
                b.target_motion_mm,
                100.0 * b.gated_duty_cycle,
                b.time_waited_s,
                b.inserts_held,
                b.lateral_force_p95_n,
                b.max_lateral_force_n,
                b.compliant_hold_s,
                b.in_lung_s,
                m.display()
            );
        }
        println!(
            "tip-to-target {:.2} mm after {} check scan(s), DLP {:.1} mGy cm ({:.2} mSv), {:.0} s; wrote {}",
            r.tip_to_target_mm,
            r.check_scans,
            r.dlp_mgy_cm,
            r.effective_dose_msv,
            r.duration_s,
            p.display()
        );
    } else {
        let mut v = serde_json::Map::new();
        let first = results[0].0;
        for (mode, runs) in &results {
            let key = |k: &str| {
                if results.len() == 1 || *mode == first {
                    k.to_string()
                } else if a.breathing {
                    format!("{k}_without_gating")
                } else {
                    format!("{k}_without_correction")
                }
            };
            v.insert(key("runs"), serde_json::to_value(runs)?);
            v.insert(key("summary"), serde_json::to_value(summary(runs))?);
        }
        let p = a.report.join("runs.json");
        std::fs::write(&p, serde_json::to_string_pretty(&v)? + "\n")
            .with_context(|| format!("writing {}", p.display()))?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// Flags of `ctbot surrogate`.
#[derive(clap::Args, Debug, Clone)]
pub struct SurrogateArgs {
    /// The source: `igtl:HOST:PORT` (a tracked marker's TRANSFORM or POSITION from an
    /// OpenIGTLink server: PLUS, 3D Slicer), `udp:ADDR:PORT` (datagrams of `t_s,value` or
    /// `value` lines) or `csv:PATH` (`t_s,value` lines).
    #[arg(long)]
    pub source: String,
    /// With igtl: the device to follow (default: every TRANSFORM and POSITION).
    #[arg(long)]
    pub device: Option<String>,
    /// With igtl: the axis the marker's position is projected on (LPS; default anterior).
    #[arg(long, value_parser = imaging::cli::parse_point, default_value = "0,-1,0")]
    pub axis: [f64; 3],
    /// Stop after this many seconds (a file ends by itself).
    #[arg(long = "for", default_value_t = 60.0)]
    pub duration_s: f64,
    /// The end-expiration band (share of the amplitude above the trough).
    #[arg(long, default_value_t = 0.2)]
    pub band: f64,
    /// Write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// No line per gate change.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `ctbot surrogate`.
pub fn surrogate(a: &SurrogateArgs) -> Result<()> {
    use crate::surrogate::{Source, monitor, open};
    if !(a.duration_s > 0.0 && a.duration_s <= 86_400.0) {
        bail!("--for {} outside (0, 86400] s", a.duration_s);
    }
    if !(a.band > 0.0 && a.band < 1.0) {
        bail!("--band {} outside (0, 1)", a.band);
    }
    let src = Source::parse(&a.source, a.device.clone(), a.axis)?;
    let mut s = open(&src)?;
    eprintln!("surrogate: reading {}", a.source);
    let est = breathing::EstimatorOptions {
        band: a.band,
        ..breathing::EstimatorOptions::default()
    };
    let quiet = a.quiet;
    let r = monitor(
        s.as_mut(),
        est,
        breathing::GateOptions::default(),
        Duration::from_secs_f64(a.duration_s),
        &mut |t, open, e| {
            if !quiet {
                println!(
                    "t {t:8.3} s  gate {}  value {:.3}  period {:.2} s  amplitude {:.3}  breaths {}",
                    if open { "open  " } else { "closed" },
                    e.value,
                    e.period_s,
                    e.amplitude,
                    e.cycles
                );
            }
        },
    )?;
    println!(
        "surrogate: {} samples, {} breaths, period {:.2} s, amplitude {:.3}, gate opened {} times, open {:.0}% of the time",
        r.samples,
        r.cycles,
        r.period_s,
        r.amplitude,
        r.openings.len(),
        100.0 * r.duty_cycle
    );
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&r)? + "\n")
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// Median and 90th percentile of `v` (nearest rank).
fn median_p90(v: &[f64]) -> (f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let rank = |q: f64| s[((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
    (rank(0.5), rank(0.9))
}
