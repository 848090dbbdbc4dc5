//! The CT-guided needle procedure: check scans, needle deviation, correction, and the
//! simulator that stands in for the scanner and the patient (docs/PROCEDURE.md).
//!
//! - [`scanner`]: the simulated CT scanner (anatomy, metal with partial volume, beam
//!   hardening streaks, noise, the 12-bit scale).
//! - [`sim`]: the simulated patient and robot, with seeded error sources.
//! - [`breath`]: the breathing patient in the loop: the gate, the correspondence model,
//!   the lung's force on the needle.
//! - [`robot`]: the calibrated twin placing the needle guide.
//! - [`host`]: the host's side: deviation, registration update, decisions.
//! - [`setup`]: what a batch shares: the host's DICOM node, the planning scan, the plan;
//!   [`options`] what a run is set up with; [`error`] what stops it.
//! - [`simulator`]: the simulator's side of a run (scanner, patient, robot; the truth).
//! - [`run`]: one procedure end to end, the two sides meeting over DICOM; [`record`] what
//!   it records, [`replay`] its host side again on the kept scans.
//! - [`display`]: the loop shown in 3D Slicer over OpenIGTLink.
//! - [`eval`]: localisation against known truth (tests, benchmarks).
//! - [`surrogate`]: respiratory surrogates from OpenIGTLink, UDP and CSV, monitored.
//! - [`cli`]: `ctbot receive`, `ctbot locate-needle` and `ctbot procedure`.

pub mod breath;
pub mod cli;
pub mod display;
pub mod error;
pub mod eval;
pub mod host;
pub mod options;
pub mod record;
pub mod replay;
pub mod robot;
pub mod run;
pub mod scanner;
pub mod setup;
pub mod sim;
pub mod simulator;
pub mod surrogate;
