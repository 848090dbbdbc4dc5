//! The collision scene: the robot placed by FK in the CT bore with the table and the
//! patient, and the queries the teleoperation host calls every cycle.
//!
//! Frame: the scene frame is the phantom frame (metres): origin at the centre of the base
//! of the trunk, +x the patient's left, +y posterior, +z toward the head; the bore axis is
//! the z axis (the trunk is centred in the bore).
//!
//! Rules (who may touch what):
//! - every part vs the bore (gantry solid) and the table: never;
//! - every part except the needle vs the patient's body (structures of kind skin or
//!   other, the union of all of them when there is no skin): never, so a link entirely
//!   inside the patient collides;
//! - the needle vs structures it may not enter (ribs, spine, heart, scapulae, other):
//!   never; the needle may be inside the skin and the lungs;
//! - non-adjacent parts against each other ([`PartId::self_collision_pairs`]): never.
//!
//! Speed and exactness: each (part, obstacle) test first runs a branch-and-bound along
//! the capsule axis on a proven lower bound of the obstacle's signed distance
//! (analytic for the bore and table, the conservative [`SdfGrid`] for the patient).
//! Almost every test ends there ("clear"). Only when the bound cannot prove a clearance
//! above the margin is the exact test run: the segment/mesh closest points in `f64`
//! (`exact`, over parry's hierarchy) plus parry's pseudo-normal point-in-solid test (the mesh is built with
//! `TriMeshFlags::ORIENTED`). So [`Scene::check`] is exact for the meshes (up to f32);
//! the analytic obstacles are resolved to 0.05 mm and counted as colliding within it.
//!
//! Layout: [`config`] (what the TOML says), this module (construction, the analytic
//! fields, exact per-structure queries), [`query`] (one walk over the obstacles with a
//! visitor per query: first hit, all hits, nearest), [`needle`] (the needle line against
//! the patient), [`placement`] (is the patient mesh where a patient can lie?), and the
//! private `bound` (the branch-and-bound proofs).

mod bound;
pub mod config;
mod exact;
pub mod needle;
pub mod placement;
pub mod query;

pub use config::{BasePose, BoreConfig, PatientConfig, SceneConfig, SdfConfig, TableConfig};
pub use needle::{NeedleState, PathHit};
pub use placement::PlacementIssue;
pub use query::{
    Collision, ContactPair, GateAnswer, MinDistances, NEAR_CAPACITY, NearPairs, Obstacle, Other,
    PairDisplay, PartDistance,
};

use crate::math::{PVec, Pose, Vector3, from_parry, to_parry};
use crate::mesh::{MeshError, RepairReport, load_mesh};
use crate::phantom::{Structure, StructureKind, mird_structures};
use crate::robot::{Capsule, GeometryError, N_PARTS, PartId, RobotShape};
use crate::sdf::SdfGrid;
use crate::side::{Side, SideGrid};
use kinematics::JointVector;
use parry3d::query::PointQuery;

/// Why a scene could not be built.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// A mesh was refused.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// The robot geometry was refused.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    /// parry refused a mesh.
    #[error("parry could not build structure {name}: {message}")]
    Parry {
        /// Structure name.
        name: String,
        /// parry's message.
        message: String,
    },
    /// Some other configuration value is invalid.
    #[error("scene config: {0}")]
    Config(String),
}

/// The collision scene (immutable after construction, `Sync`: share it between threads).
pub struct Scene {
    cfg: SceneConfig,
    robot: RobotShape,
    base: Pose,
    structures: Vec<Structure>,
    parry: Vec<parry3d::shape::TriMesh>,
    /// Per structure: the voxel sides behind [`Scene::contains`].
    sides: Vec<SideGrid>,
    body: Option<PatientGroup>,
    needle: Option<PatientGroup>,
    pairs: Vec<(PartId, PartId)>,
    boxes: Vec<(Vector3, Vector3)>,
    repair: Option<RepairReport>,
    placement: Vec<PlacementIssue>,
}

/// Patient structures one kind of part may not enter, with their distance field.
struct PatientGroup {
    grid: SdfGrid,
    /// Indices into [`Scene::structures`].
    ids: Vec<usize>,
}

fn arr(v: &Vector3) -> [f64; 3] {
    [v.x, v.y, v.z]
}

impl Scene {
    /// Builds the scene: generates or loads the patient, the distance fields and the
    /// parry meshes. Takes about a second in release with the default MIRD phantom.
    pub fn new(cfg: &SceneConfig) -> Result<Scene, SceneError> {
        let structures = match &cfg.patient {
            PatientConfig::Mird(p) => {
                if !(p.organ_resolution > 0.0005 && p.skin_resolution > 0.0005) {
                    return Err(SceneError::Config(
                        "phantom resolution must be above 0.5 mm".into(),
                    ));
                }
                mird_structures(p)?
            }
            PatientConfig::Mesh { path, options } => {
                let (mesh, report) = load_mesh(std::path::Path::new(path), options)?;
                let mut scene = Self::from_structures(
                    cfg,
                    vec![Structure {
                        name: "skin".into(),
                        kind: StructureKind::Skin,
                        mesh,
                    }],
                )?;
                scene.repair = Some(report);
                return Ok(scene);
            }
            PatientConfig::None => Vec::new(),
        };
        Self::from_structures(cfg, structures)
    }

    /// Builds the scene with the given patient structures (closed, outward meshes in the
    /// scene frame, e.g. from [`crate::mesh::load_mesh`]); `cfg.patient` is ignored.
    pub fn from_structures(
        cfg: &SceneConfig,
        structures: Vec<Structure>,
    ) -> Result<Scene, SceneError> {
        let robot = RobotShape::new(&cfg.robot)?;
        let base = cfg.base.pose()?;
        let b = &cfg.bore;
        if b.enabled && !(b.radius > 0.0 && b.outer_radius > b.radius && b.depth > 0.0) {
            return Err(SceneError::Config(
                "bore needs 0 < radius < outer_radius and depth > 0".into(),
            ));
        }
        if !(cfg.sdf.step > 0.0005 && cfg.sdf.step.is_finite()) {
            return Err(SceneError::Config("sdf.step must be above 0.5 mm".into()));
        }
        let mut parry = Vec::with_capacity(structures.len());
        for s in &structures {
            if s.mesh.is_empty() {
                return Err(SceneError::Mesh(MeshError::Empty));
            }
            let v: Vec<PVec> = s.mesh.vertices.iter().map(to_parry).collect();
            let m = parry3d::shape::TriMesh::with_flags(
                v,
                s.mesh.triangles.clone(),
                parry3d::shape::TriMeshFlags::ORIENTED,
            )
            .map_err(|e| SceneError::Parry {
                name: s.name.clone(),
                message: format!("{e:?}"),
            })?;
            // The exact queries read parry's triangles with the f64 vertices.
            debug_assert!(m.indices() == s.mesh.triangles.as_slice());
            parry.push(m);
        }
        let sides: Vec<SideGrid> = {
            use rayon::prelude::*;
            structures
                .par_iter()
                .zip(&parry)
                .map(|(s, m)| SideGrid::build(&s.mesh, |p| parry_contains(m, p)))
                .collect()
        };
        let has_skin = structures
            .iter()
            .any(|s| matches!(s.kind, StructureKind::Skin));
        let body_ids: Vec<usize> = (0..structures.len())
            .filter(|&i| {
                !has_skin
                    || matches!(
                        structures[i].kind,
                        StructureKind::Skin | StructureKind::Other
                    )
            })
            .collect();
        let needle_ids: Vec<usize> = (0..structures.len())
            .filter(|&i| !structures[i].kind.needle_allowed())
            .collect();
        let grid = |ids: Vec<usize>, band: f64| {
            if ids.is_empty() {
                None
            } else {
                let meshes: Vec<_> = ids.iter().map(|&i| &structures[i].mesh).collect();
                Some(PatientGroup {
                    grid: SdfGrid::build(&meshes, cfg.sdf.step, cfg.sdf.pad, band),
                    ids,
                })
            }
        };
        let placement = placement::check(cfg, body_ids.iter().map(|&i| &structures[i].mesh));
        let needle_band = (cfg.sdf.exact_band * 0.5).min(0.02);
        let (body, needle) = rayon::join(
            || grid(body_ids, cfg.sdf.exact_band),
            || grid(needle_ids, needle_band),
        );
        Ok(Scene {
            cfg: cfg.clone(),
            robot,
            base,
            parry,
            sides,
            body,
            needle,
            pairs: PartId::self_collision_pairs(),
            boxes: structures.iter().map(|s| s.mesh.bbox()).collect(),
            repair: None,
            placement,
            structures,
        })
    }

    /// What was repaired in the user's mesh (`PatientConfig::Mesh` only).
    pub fn patient_repair_report(&self) -> Option<&RepairReport> {
        self.repair.as_ref()
    }

    /// The configuration the scene was built from.
    pub fn config(&self) -> &SceneConfig {
        &self.cfg
    }

    /// The patient structures.
    pub fn structures(&self) -> &[Structure] {
        &self.structures
    }

    /// The robot model and geometry.
    pub fn robot(&self) -> &RobotShape {
        &self.robot
    }

    /// The robot base pose (scene <- DH base).
    pub fn base_pose(&self) -> &Pose {
        &self.base
    }

    /// The distance field of the body (what parts other than the needle may not enter).
    pub fn body_field(&self) -> Option<&SdfGrid> {
        self.body.as_ref().map(|b| &b.grid)
    }

    /// Index of the first skin structure.
    pub fn skin_index(&self) -> Option<usize> {
        self.structures
            .iter()
            .position(|s| s.kind == StructureKind::Skin)
    }

    /// A readable name of an obstacle or part ("bore", "table", the structure's name,
    /// the part's name; empty for a structure index not in the scene).
    pub fn name_of(&self, o: Other) -> &str {
        match o {
            Other::Obstacle(Obstacle::Bore) => "bore",
            Other::Obstacle(Obstacle::Table) => "table",
            Other::Obstacle(Obstacle::Structure(i)) => {
                self.structures.get(i).map_or("", |s| s.name.as_str())
            }
            Other::Part(p) => p.name(),
        }
    }

    /// Where the patient mesh cannot be where a patient lies (empty when plausible):
    /// wider than the bore, poking out of it, through or above the table, not along
    /// the bore axis, or clear of the gantry.
    pub fn placement_warnings(&self) -> &[PlacementIssue] {
        &self.placement
    }

    /// The capsules of all parts and the tip pose in the scene frame.
    pub fn place(&self, q: &JointVector) -> ([Capsule; N_PARTS], Pose) {
        self.robot.place(&self.base, q)
    }

    /// Exact signed distance to the gantry solid (m).
    #[inline]
    pub fn bore_sdf(&self, p: &Vector3) -> f64 {
        let b = &self.cfg.bore;
        let dx = p.x - b.axis_xy[0];
        let dy = p.y - b.axis_xy[1];
        let r = (dx * dx + dy * dy).sqrt();
        bound::box2(
            r,
            p.z,
            0.5 * (b.radius + b.outer_radius),
            b.center_z,
            0.5 * (b.outer_radius - b.radius),
            0.5 * b.depth,
        )
    }

    /// Exact signed distance to the table box (m).
    #[inline]
    pub fn table_sdf(&self, p: &Vector3) -> f64 {
        let t = &self.cfg.table;
        let c = Vector3::new(0.0, 0.5 * (t.y_top + t.y_bottom), 0.5 * (t.z_min + t.z_max));
        let h = Vector3::new(
            t.half_width,
            0.5 * (t.y_bottom - t.y_top).abs(),
            0.5 * (t.z_max - t.z_min),
        );
        let q = (p - c).abs() - h;
        q.sup(&Vector3::zeros()).norm() + q.max().min(0.0)
    }

    fn group(&self, part: PartId) -> Option<&PatientGroup> {
        if part.may_enter_skin() {
            self.needle.as_ref()
        } else {
            self.body.as_ref()
        }
    }

    /// Exact clearance (m) between a capsule and structure `s`: negative when the
    /// capsule's axis starts inside (minus the depth of that end), minus the radius when
    /// the axis crosses the surface, `f64::INFINITY` beyond `max_dist`. Also the witness points.
    pub fn exact_capsule_structure(
        &self,
        c: &Capsule,
        s: usize,
        max_dist: f64,
    ) -> (f64, Vector3, Vector3) {
        // The axis's box farther than the reach from the structure's box: the axis is
        // outside it and farther than `max_dist` from it.
        let (lo, hi) = &self.boxes[s];
        let reach = max_dist + c.radius;
        if (0..3).any(|k| c.a[k].min(c.b[k]) - reach > hi[k] || c.a[k].max(c.b[k]) + reach < lo[k])
        {
            return (f64::INFINITY, c.a, c.a);
        }
        let m = &self.parry[s];
        let id = parry3d::math::Pose::IDENTITY;
        if self.contains(s, &c.a) {
            let q = m.project_point(&id, to_parry(&c.a), false);
            let depth = (from_parry(q.point) - c.a).norm();
            return (-depth - c.radius, c.a, from_parry(q.point));
        }
        // Segment vs mesh, minus the radius, exact in f64 (`exact`: parry 0.31's
        // segment/TriMesh query reports clear segments as intersecting).
        let verts = &self.structures[s].mesh.vertices;
        match exact::segment_mesh(m, verts, &c.a, &c.b, max_dist + c.radius) {
            // The axis crosses the surface: penetrating by about the radius.
            Some(r) if r.distance == 0.0 => (-c.radius, r.on_segment, r.on_mesh),
            Some(r) => {
                let dir = (r.on_mesh - r.on_segment) / r.distance;
                (
                    r.distance - c.radius,
                    r.on_segment + dir * c.radius,
                    r.on_mesh,
                )
            }
            None => (f64::INFINITY, c.a, c.a),
        }
    }

    fn box_dist(&self, s: usize, p: &Vector3) -> f64 {
        let (lo, hi) = &self.boxes[s];
        crate::math::dist_to_box(p, lo, hi)
    }

    /// Whether the point is inside structure `s`: exact, from the voxel sides where the
    /// surface is far, else parry's projection with pseudo-normals.
    pub fn contains(&self, s: usize, p: &Vector3) -> bool {
        match self.sides[s].side(p) {
            Side::Inside => true,
            Side::Outside => false,
            Side::Near => self.contains_exact(s, p),
        }
    }

    /// Whether the point is inside structure `s` by parry's projection alone (the
    /// reference [`Scene::contains`] is tested against).
    pub fn contains_exact(&self, s: usize, p: &Vector3) -> bool {
        parry_contains(&self.parry[s], p)
    }
}

/// Parry's inside test of a closed mesh (projection with pseudo-normals).
fn parry_contains(m: &parry3d::shape::TriMesh, p: &Vector3) -> bool {
    m.contains_point(&parry3d::math::Pose::IDENTITY, to_parry(p))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_round_trips_through_toml() {
        let cfg = SceneConfig::default();
        let text = toml::to_string_pretty(&cfg).expect("serialise");
        assert!(
            text.contains("[bore]") && text.contains("kind = \"mird\""),
            "{text}"
        );
        let back: SceneConfig = toml::from_str(&text).expect("parse");
        assert_eq!(back, cfg);
        // Partial files take the defaults.
        let part: SceneConfig =
            toml::from_str("[bore]\nradius = 0.35\n[patient]\nkind = \"none\"\n").expect("parse");
        assert_eq!(part.bore.radius, 0.35);
        assert_eq!(part.bore.depth, BoreConfig::default().depth);
        assert_eq!(part.patient, PatientConfig::None);
    }

    #[test]
    fn analytic_fields_are_exact_distances() {
        let s = Scene::new(&SceneConfig {
            patient: PatientConfig::None,
            ..Default::default()
        })
        .expect("scene");
        // On the bore axis in the scan plane: 0.325 m to the wall.
        assert!((s.bore_sdf(&Vector3::new(0.0, 0.0, 0.555)) - 0.325).abs() < 1e-12);
        // 10 cm in front of the gantry face, at r = 0.5 m.
        assert!((s.bore_sdf(&Vector3::new(0.5, 0.0, 1.155)) - 0.1).abs() < 1e-12);
        // Inside the gantry housing.
        assert!(s.bore_sdf(&Vector3::new(0.5, 0.0, 0.555)) < 0.0);
        assert!((s.table_sdf(&Vector3::new(0.0, 0.0, 0.3)) - 0.1).abs() < 1e-12);
    }
}
