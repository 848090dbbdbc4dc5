//! The error budget of an experiment: the experiment again with one error source switched
//! off at a time (the same seed: common random numbers), and what each source adds.
//!
//! A source's contribution is the root of the variance it removes,
//! `sqrt(max(0, all^2 - without^2))`, and its share is that variance over `all^2`.
//! Independent sources add in variance, so the shares of independent sources sum to 1; a
//! remainder (or a sum above 1) is their interaction. The what-if rows (joint-side
//! sensing) replace a property of the robot rather than remove a source.

use crate::bench::{ErrorSources, Sensing, TrackerNoise};
use rayon::prelude::*;
use serde::Serialize;
use twin::{Source, TwinError, TwinParams};

/// One way of changing the experiment.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Knob {
    /// One of the twin's mechanical sources off.
    Mechanical(Source),
    /// The joints' Coulomb friction off (with its Stribeck and load share).
    Friction,
    /// The transmission 100 times stiffer.
    Compliance,
    /// Exact encoders.
    Quantisation,
    /// The tracker's position noise off.
    TrackerPosition,
    /// The tracker's rotation noise off.
    TrackerRotation,
    /// The operator sees exactly (accuracy).
    View,
    /// Encoders at the joints instead of the motors (a what-if).
    JointSensing,
}

impl Knob {
    /// The knobs that remove a source of the twin and its drives (both experiments).
    pub const ROBOT: [Knob; 8] = [
        Knob::Mechanical(Source::Backlash),
        Knob::Mechanical(Source::CableSlack),
        Knob::Mechanical(Source::Stribeck),
        Knob::Mechanical(Source::TubeBending),
        Knob::Mechanical(Source::DhErrors),
        Knob::Friction,
        Knob::Compliance,
        Knob::Quantisation,
    ];

    /// Its name in reports.
    pub fn name(self) -> String {
        match self {
            Knob::Mechanical(s) => s.name().to_string(),
            Knob::Friction => "Coulomb friction of the joints".into(),
            Knob::Compliance => "transmission compliance".into(),
            Knob::Quantisation => "encoder quantisation".into(),
            Knob::TrackerPosition => "tracker position noise".into(),
            Knob::TrackerRotation => "tracker rotation noise".into(),
            Knob::View => "operator's view through the endoscope".into(),
            Knob::JointSensing => "what if: encoders at the joints".into(),
        }
    }

    /// Whether it is a what-if (a replaced property) rather than a removed source.
    pub fn is_what_if(self) -> bool {
        matches!(self, Knob::JointSensing)
    }

    /// The twin parameters and sources with this knob applied.
    pub fn apply(self, params: &TwinParams, sources: &ErrorSources) -> (TwinParams, ErrorSources) {
        let (mut p, mut s) = (params.clone(), *sources);
        match self {
            Knob::Mechanical(src) => p.errors = p.errors.without(src),
            Knob::Friction => s.friction = false,
            Knob::Compliance => s.compliance *= 0.01,
            Knob::Quantisation => s.quantisation = false,
            Knob::TrackerPosition => {
                s.tracker = TrackerNoise {
                    position_sd: 0.0,
                    ..s.tracker
                }
            }
            Knob::TrackerRotation => {
                s.tracker = TrackerNoise {
                    rotation_sd: 0.0,
                    ..s.tracker
                }
            }
            // The operator's view is the accuracy protocol's setting, not the bench's:
            // the experiment's closure sets it from the knob.
            Knob::View => {}
            Knob::JointSensing => s.sensing = Sensing::Joint,
        }
        (p, s)
    }
}

/// One row of a budget.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    /// The source (or the what-if).
    pub source: String,
    /// The figure without it (or with the what-if).
    pub without: Vec<f64>,
    /// What it adds, per figure: `sqrt(max(0, all^2 - without^2))` (0 for a what-if).
    pub contribution: Vec<f64>,
    /// Its share of the variance, per figure (0 for a what-if).
    pub share: Vec<f64>,
    /// A what-if row.
    pub what_if: bool,
}

/// A budget over some figures of one experiment.
#[derive(Clone, Debug, Serialize)]
pub struct Budget {
    /// The figures' names and units.
    pub figures: Vec<String>,
    /// Their values with every source on.
    pub all: Vec<f64>,
    /// One row per knob.
    pub rows: Vec<Row>,
}

/// Runs `figures` (an experiment returning its figures; `None`: every source on) for
/// every knob in parallel and builds the budget.
pub fn run<F>(
    names: &[&str],
    knobs: &[Knob],
    params: &TwinParams,
    sources: &ErrorSources,
    figures: F,
) -> Result<Budget, TwinError>
where
    F: Fn(Option<Knob>, &TwinParams, &ErrorSources) -> Result<Vec<f64>, TwinError> + Sync,
{
    let all = figures(None, params, sources)?;
    let rows = knobs
        .par_iter()
        .map(|&k| {
            let (p, s) = k.apply(params, sources);
            let without = figures(Some(k), &p, &s)?;
            let (contribution, share) = all
                .iter()
                .zip(&without)
                .map(|(a, w)| {
                    if k.is_what_if() {
                        return (0.0, 0.0);
                    }
                    let v = (a * a - w * w).max(0.0);
                    (v.sqrt(), if *a > 0.0 { v / (a * a) } else { 0.0 })
                })
                .unzip();
            Ok(Row {
                source: k.name(),
                without,
                contribution,
                share,
                what_if: k.is_what_if(),
            })
        })
        .collect::<Result<Vec<_>, TwinError>>()?;
    Ok(Budget {
        figures: names.iter().map(|s| s.to_string()).collect(),
        all,
        rows,
    })
}

impl Budget {
    /// The budget as a markdown table.
    pub fn markdown(&self) -> String {
        let mut md = String::from("| source |");
        for f in &self.figures {
            md += &format!(" {f} without | adds | share |");
        }
        md += "\n|---|";
        md += &"---|---|---|".repeat(self.figures.len());
        md += "\n| **all sources** |";
        for a in &self.all {
            md += &format!(" **{a:.3}** | | |");
        }
        md += "\n";
        for r in &self.rows {
            md += &format!("| {} |", r.source);
            for i in 0..self.figures.len() {
                if r.what_if {
                    md += &format!(" {:.3} | - | - |", r.without[i]);
                } else {
                    md += &format!(
                        " {:.3} | {:.3} | {:.0} % |",
                        r.without[i],
                        r.contribution[i],
                        r.share[i] * 100.0
                    );
                }
            }
            md += "\n";
        }
        md
    }
}
