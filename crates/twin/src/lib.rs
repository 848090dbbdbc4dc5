//! The robot's dynamic twin on rapier3d and the paper's experiments run on it.
//!
//! - [`params`]: every number of the twin and its source;
//! - [`twin`]: the multibody (links, joints, transmission compliance, friction, gravity,
//!   needle force at the tip);
//! - [`tissue`]: the needle-tissue model (layers with puncture events, lateral stiffness);
//! - [`drive`]: the twin as the motors' load (what the board's mock plant drives);
//! - `experiments` and `cli` (feature `experiments`, default): the paper's experiments
//!   and `ctbot experiments <name>`.

#[cfg(feature = "experiments")]
pub mod cli;
pub mod drive;
#[cfg(feature = "experiments")]
pub mod experiments;
pub mod params;
pub mod tissue;
pub mod twin;

pub use params::TwinParams;
pub use tissue::Tissue;
pub use twin::{Twin, TwinError};
