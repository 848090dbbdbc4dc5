//! The robot's dynamic twin on rapier3d (the paper's experiments on it are the
//! `experiments` crate).
//!
//! - [`params`]: every number of the twin and its source;
//! - [`twin`]: the multibody (links, joints, transmission compliance, friction, gravity,
//!   needle force at the tip);
//! - [`imperfections`]: the mechanical error sources (backlash, cable slack, friction,
//!   tube bending, DH errors), each with its unit and source;
//! - [`tissue`]: the needle-tissue model (layers with puncture events, lateral stiffness);
//! - [`drive`]: the twin as the motors' load (what the board's mock plant drives).

pub mod drive;
pub mod imperfections;
pub mod params;
pub mod tissue;
pub mod twin;

pub use imperfections::{Imperfections, Source};
pub use params::TwinParams;
pub use tissue::Tissue;
pub use twin::{Twin, TwinError};
