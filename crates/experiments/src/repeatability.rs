//! The paper's repeatability test: 64 tip poses equally spaced in joint space (two
//! levels, at 1/3 and 2/3 of each range, for each of q1..q6; q7 at 20 mm), the sequence
//! repeated `reps` times ("the robot repeated a sequence of 64 unique end-effector points
//! five times"), measured by the tracker; the spread is the pooled standard deviation of
//! the measurements about each pose's mean (position, mm) and of their angles to the mean
//! orientation (deg).
//!
//! A repeated sequence approaches every pose from the same neighbour each time, so the
//! approach-dependent errors (backlash, slack, friction hysteresis) repeat too and stay
//! out of the spread. [`Order::Shuffled`] visits the poses in a new order each time,
//! which shows them.

use super::bench::{Bench, ErrorSources, MoveTiming};
use kinematics::{JointVector, N_JOINTS, Pose, RobotModel, Vector3, rng::SplitMix64};
use serde::Serialize;
use twin::{TwinError, TwinParams};

/// The paper's numbers: sd 2.43 mm and 2.95 deg over 64 poses x 5.
pub const PAPER_SD_MM: f64 = 2.43;
/// The paper's orientation sd (deg).
pub const PAPER_SD_DEG: f64 = 2.95;

/// The order of the visits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Order {
    /// The same sequence each repetition (the paper).
    Sequence,
    /// A new shuffled order each repetition.
    Shuffled,
}

/// Settings of a run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RepeatabilityConfig {
    /// Visiting order.
    pub order: Order,
    /// Number of poses (at most 64: the first ones of the 2^6 grid).
    pub points: usize,
    /// Visits per pose.
    pub reps: usize,
    /// Error sources.
    pub sources: ErrorSources,
    /// Move timing.
    pub timing: MoveTiming,
    /// Seed of the visiting order, the quantisation and the tracker.
    pub seed: u64,
}

impl Default for RepeatabilityConfig {
    fn default() -> Self {
        RepeatabilityConfig {
            order: Order::Sequence,
            points: 64,
            reps: 5,
            sources: ErrorSources::ALL,
            timing: MoveTiming::default(),
            seed: 0x5EED_0064,
        }
    }
}

/// One pose's spread.
#[derive(Clone, Debug, Serialize)]
pub struct PoseSpread {
    /// The joint target.
    pub q: [f64; N_JOINTS],
    /// sd of the position about its mean (mm).
    pub sd_mm: f64,
    /// sd of the orientation about its mean (deg).
    pub sd_deg: f64,
    /// Mean offset of the measured from the commanded (ideal) tip (mm): the static
    /// error (gravity sag, compliance), which repeatability does not see.
    pub offset_mm: f64,
}

/// The result.
#[derive(Clone, Debug, Serialize)]
pub struct RepeatabilityResult {
    /// Visiting order.
    pub order: Order,
    /// Poses.
    pub points: usize,
    /// Visits per pose.
    pub reps: usize,
    /// Pooled position sd (mm).
    pub sd_mm: f64,
    /// Pooled orientation sd (deg).
    pub sd_deg: f64,
    /// Mean static offset (mm).
    pub mean_offset_mm: f64,
    /// The tracker's position noise per axis (mm).
    pub tracker_position_sd_mm: f64,
    /// The tracker's rotation noise per axis (deg).
    pub tracker_rotation_sd_deg: f64,
    /// The paper's position sd (mm).
    pub paper_sd_mm: f64,
    /// The paper's orientation sd (deg).
    pub paper_sd_deg: f64,
    /// Per pose.
    pub per_pose: Vec<PoseSpread>,
}

/// The 2^6 grid of joint targets (q7 = 20 mm), first `n`.
pub fn grid(model: &RobotModel, n: usize) -> Vec<JointVector> {
    let lo = model.lower_limits();
    let hi = model.upper_limits();
    (0..n.min(64))
        .map(|k| {
            JointVector::from_fn(|i, _| {
                if i == 6 {
                    return 0.02f64.clamp(lo[6], hi[6]);
                }
                let f = if (k >> i) & 1 == 0 {
                    1.0 / 3.0
                } else {
                    2.0 / 3.0
                };
                lo[i] + (hi[i] - lo[i]) * f
            })
        })
        .collect()
}

/// Pooled sd of positions and of angles about each group's mean.
pub fn pooled_spread(groups: &[Vec<Pose>]) -> (f64, f64, Vec<(f64, f64)>) {
    let (mut ss_p, mut ss_r, mut dof) = (0.0, 0.0, 0usize);
    let mut per = Vec::new();
    for g in groups {
        if g.len() < 2 {
            per.push((0.0, 0.0));
            continue;
        }
        let n = g.len() as f64;
        let mean: Vector3 = g.iter().map(|p| p.translation.vector).sum::<Vector3>() / n;
        // Mean rotation: the first one corrected by the mean rotation vector to the others.
        let r0 = g[0].rotation;
        let mv: Vector3 = g
            .iter()
            .map(|p| kinematics::rotation_vector((r0.inverse() * p.rotation).matrix()))
            .sum::<Vector3>()
            / n;
        let rmean = r0 * nalgebra::Rotation3::new(mv);
        let (mut sp, mut sr) = (0.0, 0.0);
        for p in g {
            sp += (p.translation.vector - mean).norm_squared();
            sr +=
                kinematics::rotation_vector((rmean.inverse() * p.rotation).matrix()).norm_squared();
        }
        per.push(((sp / (n - 1.0)).sqrt(), (sr / (n - 1.0)).sqrt()));
        ss_p += sp;
        ss_r += sr;
        dof += g.len() - 1;
    }
    let d = dof.max(1) as f64;
    ((ss_p / d).sqrt(), (ss_r / d).sqrt(), per)
}

/// Runs the test on the twin.
pub fn run(
    params: &TwinParams,
    cfg: &RepeatabilityConfig,
) -> Result<RepeatabilityResult, TwinError> {
    if cfg.points == 0 || cfg.points > 64 || cfg.reps < 2 {
        return Err(TwinError::Param(format!(
            "repeatability: 1..=64 points and >= 2 repetitions required (got {} x {})",
            cfg.points, cfg.reps
        )));
    }
    let model = RobotModel::new(params.model).map_err(|e| TwinError::Model(format!("{e:?}")))?;
    let targets = grid(&model, cfg.points);
    let home = (model.lower_limits() + model.upper_limits()) * 0.5;
    let home = JointVector::from_fn(|i, _| if i == 6 { targets[0][6] } else { home[i] });
    let mut bench = Bench::new(params.clone(), cfg.sources, cfg.timing, &home, cfg.seed)?;
    let mut rng = SplitMix64::new(cfg.seed ^ 0x0DDE_0001);
    let mut groups: Vec<Vec<Pose>> = vec![Vec::new(); targets.len()];
    let mut offsets = vec![0.0; targets.len()];
    for _ in 0..cfg.reps {
        let mut order: Vec<usize> = (0..targets.len()).collect();
        if cfg.order == Order::Shuffled {
            for i in (1..order.len()).rev() {
                let j = (rng.next_u64() % (i as u64 + 1)) as usize;
                order.swap(i, j);
            }
        }
        for &k in &order {
            bench.move_to(&targets[k]);
            let m = bench.measure();
            let ideal = kinematics::fk_tip(&model, &targets[k]);
            offsets[k] += (m.translation.vector - ideal.translation.vector).norm() * 1e3;
            groups[k].push(m);
        }
    }
    let (sd_p, sd_r, per) = pooled_spread(&groups);
    let per_pose: Vec<PoseSpread> = targets
        .iter()
        .zip(per)
        .zip(&offsets)
        .map(|((q, (p, r)), o)| PoseSpread {
            q: core::array::from_fn(|i| q[i]),
            sd_mm: p * 1e3,
            sd_deg: r.to_degrees(),
            offset_mm: o / cfg.reps as f64,
        })
        .collect();
    let mean_offset_mm = per_pose.iter().map(|p| p.offset_mm).sum::<f64>() / per_pose.len() as f64;
    Ok(RepeatabilityResult {
        order: cfg.order,
        points: targets.len(),
        reps: cfg.reps,
        sd_mm: sd_p * 1e3,
        sd_deg: sd_r.to_degrees(),
        mean_offset_mm,
        tracker_position_sd_mm: cfg.sources.tracker.position_sd * 1e3,
        tracker_rotation_sd_deg: cfg.sources.tracker.rotation_sd.to_degrees(),
        paper_sd_mm: PAPER_SD_MM,
        paper_sd_deg: PAPER_SD_DEG,
        per_pose,
    })
}
