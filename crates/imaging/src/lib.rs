//! From a CT scan to a planned, reachable, rib-safe needle path.
//!
//! - [`volume`]: the volume type on a grid in patient coordinates (LPS, mm).
//! - [`io`]: DICOM series, NRRD and NIfTI import with typed errors (and writers).
//! - [`mod@segment`]: body (couch removed), lungs, bone, visible skin, field-of-view cut.
//! - [`surface`]: closed, validated meshes of the masks for the collision scene.
//! - [`patient`]: where the scan is in the scene (nominal or registered) and the CT
//!   patient of the scene ([`patient::scene_patient_from_ct`]).
//! - [`register`]: rigid robot-to-CT registration from paired points.
//! - [`reach`]: IK and collision check of a needle placement.
//! - [`mod@plan`]: the needle planner on the image.
//! - [`report`]: PNG slices and the PLY scene of a plan; [`cli`]: `ctbot plan`.
//! - [`synth`]: a synthetic CT of the MIRD phantom for tests and benchmarks.
//! - [`morph`]: morphology, components, hole filling, distance transform.
//! - [`needle`]: finding an inserted needle (tip, axis, skin entry) in a check scan.
//!
//! Units: LPS millimetres in the image, metres in the scene (see [`patient`]).

pub mod io;
pub mod morph;
pub mod needle;
pub mod patient;
pub mod plan;
pub mod reach;
pub mod register;
pub mod segment;
pub mod surface;
pub mod synth;
pub mod volume;

pub use io::{ImportError, load_ct, load_labels};
pub use patient::{CtError, CtPatient, CtPatientConfig, Placement, scene_patient_from_ct};
pub use plan::{Plan, PlanError, PlanOptions, PlanResult, plan};
pub use register::{Registration, RegistrationError, register_points};
pub use segment::{SegmentOptions, Segmentation, segment};
pub use volume::{Grid, Mask, Volume};
pub mod cli;
pub mod report;
