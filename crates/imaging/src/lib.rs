//! From a CT scan to a planned, reachable, rib-safe needle path.
//!
//! - [`volume`]: the volume type on a grid in patient coordinates (LPS, mm).
//! - [`io`]: DICOM series, NRRD and NIfTI import with typed errors (and writers).
//! - [`labels`]: structures from label maps, DICOM SEG, RTSTRUCT and Slicer `.seg.nrrd`,
//!   mapped onto the CT grid by physical extent.
//! - [`mod@segment`]: body (couch removed), lungs, bone, visible skin, field-of-view cut.
//! - [`anatomy`]: airways, mediastinum, vessels, fissures, bullae, sternum, ITA corridor,
//!   scapulae, spinal canal and intercostal bundles, found in the CT itself.
//! - [`surface`]: closed, validated meshes of the masks for the collision scene.
//! - [`patient`]: where the scan is in the scene (nominal or registered) and the CT
//!   patient of the scene ([`patient::scene_patient_from_ct`]).
//! - [`register`]: rigid robot-to-CT registration from paired points.
//! - [`reach`]: IK and collision check of a needle placement.
//! - [`mod@plan`]: the needle planner on the image; [`risk`]: its structures, rules and
//!   risk score.
//! - [`report`]: PNG slices and the PLY scene of a plan; [`cli`]: `ctbot plan`.
//! - [`synth`]: a synthetic CT of the MIRD phantom for tests and benchmarks;
//!   [`thorax_phantom`]: its airways, vessel tree (known centre lines), fissure, bulla.
//! - [`morph`]: morphology, components, hole filling, distance transform.
//! - [`needle`]: finding an inserted needle (tip, axis, skin entry) in a check scan.
//!
//! Units: LPS millimetres in the image, metres in the scene (see [`patient`]).

pub mod anatomy;
pub mod io;
pub mod labels;
pub mod morph;
pub mod needle;
pub mod patient;
pub mod plan;
pub mod reach;
pub mod register;
pub mod risk;
pub mod segment;
pub mod surface;
pub mod synth;
pub mod thorax_phantom;
pub mod volume;

pub use io::{ImportError, load_ct, load_labels};
pub use patient::{CtError, CtPatient, CtPatientConfig, Placement, scene_patient_from_ct};
pub use plan::{Plan, PlanError, PlanOptions, PlanResult, plan};
pub use register::{Registration, RegistrationError, register_points};
pub use segment::{SegmentOptions, Segmentation, segment};
pub use volume::{Grid, Mask, Volume};
pub mod cli;
pub mod report;
