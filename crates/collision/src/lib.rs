//! Collision scene of the CT-bore needle robot and the paper's workspace analysis.
//!
//! - [`scene`]: the robot (capsules placed by the kinematics' FK), the CT gantry, the
//!   table and the patient; [`Scene::check`] (margin check naming the colliding pair),
//!   [`Scene::min_distance`] (per-part clearance with witness points),
//!   [`Scene::needle_state`] and [`Scene::path_hits`] / [`Scene::needle_path_distances`]
//!   (needle line against every structure).
//! - [`phantom`]: the MIRD-5 adult phantom generated as closed meshes.
//! - [`mesh`]: loading and validating PLY/STL/OBJ meshes with repair reports.
//! - [`sdf`]: the conservative signed distance fields that make the checks fast.
//! - [`side`]: voxel side labels that answer most inside tests without a mesh search.
//! - [`workspace`]: the collision-free workspace analysis (experiment 1 of the paper);
//!   [`report`] presents it (colours, cones, output files) with the images drawn by
//!   [`render`].
//!
//! Units: metres and radians. Frame: the phantom frame (see [`scene`]).

pub mod cli;
pub mod math;
pub mod mesh;
pub mod phantom;
pub mod render;
pub mod report;
pub mod robot;
pub mod scene;
pub mod sdf;
pub mod side;
pub mod workspace;

pub use mesh::{MeshError, MeshLoadOptions, MeshUnits, RepairReport, TriMesh, load_mesh};
pub use phantom::{PhantomConfig, Structure, StructureKind};
pub use robot::{Capsule, CapsuleSpec, N_PARTS, PartId, RobotGeometry};
pub use scene::{
    BasePose, BoreConfig, Collision, ContactPair, GateAnswer, MinDistances, NeedleState, Obstacle,
    Other, PairDisplay, PartDistance, PathHit, PatientConfig, PlacementIssue, Scene, SceneConfig,
    SceneError, SdfConfig, TableConfig,
};
pub use sdf::SdfGrid;
pub use workspace::{WorkspaceConfig, WorkspaceResult};
