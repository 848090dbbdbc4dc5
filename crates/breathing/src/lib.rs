//! The breathing patient (docs/PROCEDURE.md, "The breathing patient").
//!
//! - [`trace`]: respiratory traces: the Lujan `cos^2n` model with cycle-to-cycle
//!   variation of amplitude, period and baseline, irregular deep breaths and coughs,
//!   seeded; or a recorded trace replayed from CSV.
//! - [`field`]: the chest's displacement field for a breathing amplitude: cranio-caudal
//!   motion growing toward the diaphragm, smaller antero-posterior and lateral motion, the
//!   chest wall's skin moving antero-posteriorly.
//! - [`estimator`]: an online estimator of the breathing phase and amplitude from a
//!   surrogate signal, with end-expiration detection.
//! - [`gate`]: the gating window (end-expiration, amplitude within a band).

pub mod estimator;
pub mod field;
pub mod gate;
pub mod trace;

pub use estimator::{Estimate, Estimator, EstimatorOptions};
pub use field::MotionField;
pub use gate::{Gate, GateOptions};
pub use trace::{LujanTrace, RecordedTrace, Trace, TraceError};
