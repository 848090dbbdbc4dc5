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
//! above the margin is the exact test run: parry's capsule/TriMesh closest points plus a
//! pseudo-normal point-in-solid test (the mesh is built with
//! `TriMeshFlags::ORIENTED`). So [`Scene::check`] is exact for the meshes (up to f32);
//! the analytic obstacles are resolved to 0.05 mm and counted as colliding within it.

use crate::math::{
    PVec, Pose, Vector3, closest_segment_segment, from_parry, segment_triangle, to_parry,
};
use crate::mesh::{MeshError, MeshLoadOptions, RepairReport, load_mesh};
use crate::phantom::{PhantomConfig, Structure, StructureKind, mird_structures};
use crate::robot::{Capsule, GeometryError, N_PARTS, PartId, RobotGeometry, RobotShape};
use crate::sdf::SdfGrid;
use kinematics::JointVector;
use parry3d::query::{ClosestPoints, PointQuery, RayCast};
use serde::{Deserialize, Serialize};

/// The CT gantry: a solid annulus `radius <= r <= outer_radius`, `|z - center_z| <=
/// depth / 2` about the bore axis.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BoreConfig {
    /// Whether the gantry is in the scene.
    pub enabled: bool,
    /// Bore radius (m). Default 0.325 (the paper's 65 cm bore; GE 750HD: 0.35).
    pub radius: f64,
    /// Gantry depth along the bore axis (m). Default 1.0 (typical 0.9..1.05).
    pub depth: f64,
    /// Scan plane: z of the middle of the gantry (m). Default 0.555 (the middle of the
    /// lungs, our choice).
    pub center_z: f64,
    /// Outer radius of the gantry housing (m). Default 1.0 (estimate).
    pub outer_radius: f64,
    /// Bore axis position (x, y) in the phantom frame (m). Default (0, 0).
    pub axis_xy: [f64; 2],
}

impl Default for BoreConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            radius: 0.325,
            depth: 1.0,
            center_z: 0.555,
            outer_radius: 1.0,
            axis_xy: [0.0, 0.0],
        }
    }
}

/// The table top: a box `|x| <= half_width`, `y_top <= y <= y_bottom`, `z_min <= z <= z_max`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TableConfig {
    /// Whether the table is in the scene.
    pub enabled: bool,
    /// Half width (m). Default 0.23 (PATIENT.md).
    pub half_width: f64,
    /// y of the top surface (m, posterior is +y). Default 0.10 (the back of the trunk).
    pub y_top: f64,
    /// y of the bottom surface (m). Default 0.17 (7 cm slab).
    pub y_bottom: f64,
    /// Foot end (m). Default -1.3 (estimate).
    pub z_min: f64,
    /// Head end (m). Default 0.95 (estimate: 25 cm beyond the top of the trunk).
    pub z_max: f64,
}

impl Default for TableConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            half_width: 0.23,
            y_top: 0.10,
            y_bottom: 0.17,
            z_min: -1.3,
            z_max: 0.95,
        }
    }
}

/// The pose of the robot's DH base frame (frame 0) in the scene frame.
///
/// Default (our choice, reproducing the paper's set-up: stage outside the bore beyond
/// the head, arm reaching along the bore axis over the chest): DH x0 -> +y (posterior),
/// y0 -> +x (the patient's left), so z0 -> -z (the needle at q = 0 points toward the
/// feet); origin at (0, -0.20, 0.75) m: on the midline 20 cm anterior of the bore axis
/// (10 cm above the sternum, 12.5 cm below the top of a 65 cm bore) and 5 cm above the
/// top of the trunk. q1 then moves the base along -x (lateral), q2 along -z (into the
/// bore), q3 rolls about the bore axis direction.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BasePose {
    /// Origin of the DH base frame (m, scene frame).
    pub position: [f64; 3],
    /// Direction of the DH x0 axis in the scene frame.
    pub x_axis: [f64; 3],
    /// Direction of the DH y0 axis in the scene frame (orthogonalised against x).
    pub y_axis: [f64; 3],
}

impl Default for BasePose {
    fn default() -> Self {
        Self {
            position: [0.0, -0.20, 0.75],
            x_axis: [0.0, 1.0, 0.0],
            y_axis: [1.0, 0.0, 0.0],
        }
    }
}

impl BasePose {
    /// The rigid transform scene <- DH base.
    pub fn pose(&self) -> Result<Pose, SceneError> {
        let x = Vector3::from(self.x_axis);
        let y0 = Vector3::from(self.y_axis);
        let xn = x
            .try_normalize(1e-12)
            .ok_or(SceneError::Config("base x_axis is zero".into()))?;
        let y = (y0 - xn * xn.dot(&y0))
            .try_normalize(1e-12)
            .ok_or(SceneError::Config(
                "base y_axis is parallel to x_axis".into(),
            ))?;
        let z = xn.cross(&y);
        let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[
            xn, y, z,
        ]));
        Ok(Pose::from_parts(
            nalgebra::Translation3::from(Vector3::from(self.position)),
            r,
        ))
    }
}

/// Where the patient comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum PatientConfig {
    /// The MIRD-5 phantom generated at the given resolution.
    Mird(PhantomConfig),
    /// A closed body-surface mesh (PLY/STL/OBJ) used as the skin.
    Mesh {
        /// Path of the file.
        path: String,
        /// Units and transform.
        #[serde(default)]
        options: MeshLoadOptions,
    },
    /// No patient (robot, bore and table only).
    None,
}

impl Default for PatientConfig {
    fn default() -> Self {
        PatientConfig::Mird(PhantomConfig::default())
    }
}

/// The signed distance fields of the patient.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SdfConfig {
    /// Grid step (m). Default 0.005; the fast bound is conservative by
    /// `step * sqrt(3) / 2` (4.3 mm), resolved exactly by parry when it matters.
    pub step: f64,
    /// Padding of the grid around the meshes (m). Default 0.05.
    pub pad: f64,
    /// Distance outside the body within which grid values are exact (m). Default
    /// 0.045: the link radius (0.025) + a 10 mm margin + twice the trilinear bound.
    /// Beyond it the field holds proven bounds only, so a check of a fatter part or a
    /// larger margin falls back to exact parry queries more often (never a wrong answer).
    pub exact_band: f64,
}

impl Default for SdfConfig {
    fn default() -> Self {
        Self {
            step: 0.005,
            pad: 0.05,
            exact_band: 0.045,
        }
    }
}

/// Everything that defines a scene (TOML sections `[bore]`, `[table]`, `[patient]`,
/// `[robot]`, `[base]`, `[sdf]`; every field has a default).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SceneConfig {
    /// The CT gantry.
    pub bore: BoreConfig,
    /// The table.
    pub table: TableConfig,
    /// The patient.
    pub patient: PatientConfig,
    /// The robot's collision geometry and kinematic model.
    pub robot: RobotGeometry,
    /// The robot base pose.
    pub base: BasePose,
    /// The distance fields.
    pub sdf: SdfConfig,
}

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

/// A static obstacle.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Obstacle {
    /// The CT gantry (bore wall and faces).
    Bore,
    /// The table.
    Table,
    /// A patient structure (index into [`Scene::structures`]).
    Structure(usize),
}

/// What a part collides with or is nearest to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Other {
    /// A static obstacle.
    Obstacle(Obstacle),
    /// Another robot part (self-collision).
    Part(PartId),
}

/// A collision (or a clearance below the margin).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Collision {
    /// The robot part.
    pub part: PartId,
    /// What it hits.
    pub other: Other,
    /// The clearance (m) found: below the margin; 0 or negative when touching or inside
    /// (negative values are a depth estimate).
    pub distance: f64,
}

/// The nearest obstacle or part of one robot part.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PartDistance {
    /// The robot part.
    pub part: PartId,
    /// The nearest thing.
    pub other: Other,
    /// Clearance (m), negative when penetrating.
    pub distance: f64,
    /// Witness point on the part's surface (m, scene frame).
    pub on_part: [f64; 3],
    /// Witness point on the other (m, scene frame).
    pub on_other: [f64; 3],
}

/// Result of [`Scene::min_distance`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MinDistances {
    /// Per part (index = [`PartId::index`]).
    pub parts: [PartDistance; N_PARTS],
    /// The smallest of them.
    pub nearest: PartDistance,
}

/// The needle relative to the patient.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NeedleState {
    /// Tip position (m, scene frame).
    pub tip: [f64; 3],
    /// Unit needle axis (toward the tip's advance).
    pub direction: [f64; 3],
    /// Whether the tip is inside the skin.
    pub tip_inside_skin: bool,
    /// Depth of the tip below the skin along the needle (m): the distance from the
    /// skin entry point to the tip; 0 outside.
    pub depth: f64,
    /// Where the needle crosses the skin (m), when the tip is inside and the entry lies
    /// on the needle.
    pub entry: Option<[f64; 3]>,
    /// Structures that contain the tip (indices into [`Scene::structures`]).
    pub tip_in: Vec<usize>,
}

/// One structure along a straight path.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PathHit {
    /// Index into [`Scene::structures`].
    pub structure: usize,
    /// Its name.
    pub name: String,
    /// Its kind.
    pub kind: StructureKind,
    /// Whether the needle may pass through it.
    pub needle_allowed: bool,
    /// Whether the path starts inside it.
    pub start_inside: bool,
    /// Distance along the path (m) to the first point inside (0 if it starts inside);
    /// `None` if the path never enters.
    pub first_hit: Option<f64>,
    /// The (enter, exit) distances along the path (m) of every passage through it.
    pub intervals: Vec<(f64, f64)>,
    /// Minimum distance (m) between the path and the structure's surface (0 when the
    /// path crosses it or starts inside).
    pub clearance: f64,
}

/// The collision scene (immutable after construction, `Sync`: share it between threads).
pub struct Scene {
    cfg: SceneConfig,
    robot: RobotShape,
    base: Pose,
    structures: Vec<Structure>,
    parry: Vec<parry3d::shape::TriMesh>,
    body: Option<(SdfGrid, Vec<usize>)>,
    needle: Option<(SdfGrid, Vec<usize>)>,
    pairs: Vec<(PartId, PartId)>,
    boxes: Vec<(Vector3, Vector3)>,
    repair: Option<RepairReport>,
}

/// Smallest interval (m) the bound search refines to before deciding.
const MIN_LEN: f64 = 1e-4;

/// Relative tolerance of [`Scene::min_distance`]: distances are found to
/// `max(absolute tolerance, 2% of the distance)` (velocity scaling needs no more far away).
const REL_TOL: f64 = 0.02;

enum Seg {
    Clear,
    Hit(f64),
    Unsure,
}

impl Seg {
    /// For exact analytic fields: an undecided 0.1 mm interval counts as a hit at `at`.
    fn hit_or(self, at: f64) -> Option<f64> {
        match self {
            Seg::Clear => None,
            Seg::Hit(v) => Some(v),
            Seg::Unsure => Some(at),
        }
    }
}

/// Branch-and-bound along a capsule axis: whether `min_t F(c(t)) > thresh` for a
/// 1-Lipschitz `F`, given a lower bound `lo <= F` and an upper bound `up >= F` (for an
/// exact analytic `F` both are `F`). `Hit` when some sampled upper bound is at or below
/// `thresh`; `Unsure` when intervals shrink below [`MIN_LEN`] undecided.
#[inline]
fn seg_check(
    lo: &impl Fn(&Vector3) -> f64,
    up: &impl Fn(&Vector3) -> f64,
    c: &Capsule,
    thresh: f64,
    min_len: f64,
) -> Seg {
    let len = (c.b - c.a).norm();
    let fa = lo(&c.a);
    let fb = lo(&c.b);
    for p in [&c.a, &c.b] {
        let u = up(p);
        if u <= thresh {
            return Seg::Hit(u);
        }
    }
    let mut stack = [(0.0f64, 0.0f64, 0.0f64, 0.0f64); 48];
    let mut top = 1usize;
    stack[0] = (0.0, fa, 1.0, fb);
    let mut unsure = false;
    while top > 0 {
        top -= 1;
        let (t0, f0, t1, f1) = stack[top];
        let l = (t1 - t0) * len;
        let lb = 0.5 * (f0 + f1 - l);
        if lb > thresh {
            continue;
        }
        if l < min_len || top + 2 > stack.len() {
            // Undecided here; keep looking elsewhere for a proven hit.
            unsure = true;
            continue;
        }
        let tm = 0.5 * (t0 + t1);
        let pm = c.at(tm);
        let fm = lo(&pm);
        let um = up(&pm);
        if um <= thresh {
            return Seg::Hit(um);
        }
        // Explore the lower half first (popped first).
        if f0 < f1 {
            stack[top] = (tm, fm, t1, f1);
            stack[top + 1] = (t0, f0, tm, fm);
        } else {
            stack[top] = (t0, f0, tm, fm);
            stack[top + 1] = (tm, fm, t1, f1);
        }
        top += 2;
    }
    if unsure { Seg::Unsure } else { Seg::Clear }
}

/// Branch-and-bound minimum of `f` (Lipschitz constant `lip`) along a capsule axis, to
/// `tol`: (min value, parameter).
///
/// Intervals that cannot go below `cap` are pruned (the caller already knows something
/// nearer); the result is then `>= cap` and only meaningful when below it.
fn seg_min(f: &impl Fn(&Vector3) -> f64, lip: f64, c: &Capsule, tol: f64, cap: f64) -> (f64, f64) {
    let len = (c.b - c.a).norm();
    let fa = f(&c.a);
    let fb = f(&c.b);
    let (mut best, mut bt) = if fa <= fb { (fa, 0.0) } else { (fb, 1.0) };
    if best > cap && 0.5 * (fa + fb - lip * len) >= cap {
        return (best, bt);
    }
    let mut stack = [(0.0f64, 0.0f64, 0.0f64, 0.0f64); 48];
    let mut top = 1usize;
    stack[0] = (0.0, fa, 1.0, fb);
    while top > 0 {
        top -= 1;
        let (t0, f0, t1, f1) = stack[top];
        let l = (t1 - t0) * len;
        let tol = tol.max(REL_TOL * best);
        if 0.5 * (f0 + f1 - lip * l) >= best.min(cap) - tol {
            continue;
        }
        let tm = 0.5 * (t0 + t1);
        let fm = f(&c.at(tm));
        if fm < best {
            best = fm;
            bt = tm;
        }
        if lip * l > tol && top + 2 <= stack.len() {
            stack[top] = (tm, fm, t1, f1);
            stack[top + 1] = (t0, f0, tm, fm);
            top += 2;
        }
    }
    (best, bt)
}

/// Exact signed distance to a 2-D box centred at `c` with half sizes `h`.
#[inline]
fn box2(px: f64, py: f64, cx: f64, cy: f64, hx: f64, hy: f64) -> f64 {
    let qx = (px - cx).abs() - hx;
    let qy = (py - cy).abs() - hy;
    let ox = qx.max(0.0);
    let oy = qy.max(0.0);
    (ox * ox + oy * oy).sqrt() + qx.max(qy).min(0.0)
}

fn num_gradient(f: &impl Fn(&Vector3) -> f64, p: &Vector3, e: f64) -> Vector3 {
    let g = Vector3::new(
        f(&(p + Vector3::x() * e)) - f(&(p - Vector3::x() * e)),
        f(&(p + Vector3::y() * e)) - f(&(p - Vector3::y() * e)),
        f(&(p + Vector3::z() * e)) - f(&(p - Vector3::z() * e)),
    );
    g.try_normalize(1e-15).unwrap_or(Vector3::z())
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
            parry.push(m);
        }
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
                Some((
                    SdfGrid::build(&meshes, cfg.sdf.step, cfg.sdf.pad, band),
                    ids,
                ))
            }
        };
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
            body,
            needle,
            pairs: PartId::self_collision_pairs(),
            boxes: structures.iter().map(|s| s.mesh.bbox()).collect(),
            repair: None,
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
        self.body.as_ref().map(|b| &b.0)
    }

    /// Index of the first skin structure.
    pub fn skin_index(&self) -> Option<usize> {
        self.structures
            .iter()
            .position(|s| s.kind == StructureKind::Skin)
    }

    /// A readable name of an obstacle or part.
    pub fn name_of(&self, o: Other) -> String {
        match o {
            Other::Obstacle(Obstacle::Bore) => "bore".into(),
            Other::Obstacle(Obstacle::Table) => "table".into(),
            Other::Obstacle(Obstacle::Structure(i)) => self
                .structures
                .get(i)
                .map(|s| s.name.clone())
                .unwrap_or_default(),
            Other::Part(p) => p.name().into(),
        }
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
        box2(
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

    fn group(&self, part: PartId) -> Option<&(SdfGrid, Vec<usize>)> {
        if part.may_enter_skin() {
            self.needle.as_ref()
        } else {
            self.body.as_ref()
        }
    }

    /// Exact clearance (m) between a capsule and structure `s`: negative when the
    /// capsule's axis starts inside (minus the depth of that end), 0 when the surfaces
    /// intersect, `f64::INFINITY` beyond `max_dist`. Also the witness points.
    pub fn exact_capsule_structure(
        &self,
        c: &Capsule,
        s: usize,
        max_dist: f64,
    ) -> (f64, Vector3, Vector3) {
        let m = &self.parry[s];
        let id = parry3d::math::Pose::IDENTITY;
        let pa = to_parry(&c.a);
        let proj = m.project_point(&id, pa, true);
        if proj.is_inside {
            let q = m.project_point(&id, pa, false);
            let depth = (from_parry(q.point) - c.a).norm();
            return (-depth - c.radius, c.a, from_parry(q.point));
        }
        // Segment vs mesh, minus the radius: parry 0.31's capsule/TriMesh distance
        // reports 0 (intersecting) for capsules clear of the mesh, the segment query is
        // right (checked against the distance field and the analytic trunk).
        let seg = parry3d::shape::Segment::new(pa, to_parry(&c.b));
        match parry3d::query::closest_points(&id, &seg, &id, m, (max_dist + c.radius) as f32) {
            Ok(ClosestPoints::WithinMargin(p1, p2)) => {
                let (p1, p2) = (from_parry(p1), from_parry(p2));
                let l = (p2 - p1).norm();
                let dir = if l > 0.0 { (p2 - p1) / l } else { Vector3::x() };
                (l - c.radius, p1 + dir * c.radius, p2)
            }
            // The axis touches the surface: penetrating by about the radius.
            Ok(ClosestPoints::Intersecting) => (-c.radius, c.a, c.a),
            _ => (f64::INFINITY, c.a, c.a),
        }
    }

    /// Boolean check with a safety margin (m) of a whole configuration: every part
    /// against the bore, the table, the patient (by the rules above) and every
    /// non-adjacent part. `Err` names the first pair found with a clearance below
    /// `margin`. Joint limits are not checked here (see `RobotModel::within_limits`).
    pub fn check(&self, q: &JointVector, margin: f64) -> Result<(), Collision> {
        let (caps, _) = self.place(q);
        self.check_placed(&caps, margin)
    }

    /// [`Scene::check`] for already placed capsules.
    pub fn check_placed(&self, caps: &[Capsule; N_PARTS], margin: f64) -> Result<(), Collision> {
        self.check_inner(caps, margin, true)
    }

    /// Like [`Scene::check_placed`], but a patient collision proven by the distance
    /// field's upper bound is not attributed to a single structure of its group by an
    /// exact query (`other` names the group's first structure). Same free/colliding
    /// answer as [`Scene::check_placed`]; used by the workspace analysis.
    pub fn check_placed_fast(
        &self,
        caps: &[Capsule; N_PARTS],
        margin: f64,
    ) -> Result<(), Collision> {
        self.check_inner(caps, margin, false)
    }

    fn check_inner(
        &self,
        caps: &[Capsule; N_PARTS],
        margin: f64,
        identify: bool,
    ) -> Result<(), Collision> {
        let margin = margin.max(0.0);
        // Self-collision first: cheap and exact.
        for &(a, b) in &self.pairs {
            let (ca, cb) = (&caps[a.index()], &caps[b.index()]);
            let (s, t) = closest_segment_segment(&ca.a, &ca.b, &cb.a, &cb.b);
            let d = (ca.at(s) - cb.at(t)).norm() - ca.radius - cb.radius;
            if d < margin {
                return Err(Collision {
                    part: a,
                    other: Other::Part(b),
                    distance: d,
                });
            }
        }
        for part in PartId::ALL {
            let c = &caps[part.index()];
            let thresh = c.radius + margin;
            if self.cfg.bore.enabled {
                let f = |p: &Vector3| self.bore_sdf(p);
                match seg_check(&f, &f, c, thresh, MIN_LEN) {
                    Seg::Clear => {}
                    Seg::Hit(v) => {
                        return Err(Collision {
                            part,
                            other: Other::Obstacle(Obstacle::Bore),
                            distance: v - c.radius,
                        });
                    }
                    Seg::Unsure => {
                        return Err(Collision {
                            part,
                            other: Other::Obstacle(Obstacle::Bore),
                            distance: margin,
                        });
                    }
                }
            }
            if self.cfg.table.enabled {
                let f = |p: &Vector3| self.table_sdf(p);
                match seg_check(&f, &f, c, thresh, MIN_LEN) {
                    Seg::Clear => {}
                    Seg::Hit(v) => {
                        return Err(Collision {
                            part,
                            other: Other::Obstacle(Obstacle::Table),
                            distance: v - c.radius,
                        });
                    }
                    Seg::Unsure => {
                        return Err(Collision {
                            part,
                            other: Other::Obstacle(Obstacle::Table),
                            distance: margin,
                        });
                    }
                }
            }
            if let Some((grid, ids)) = self.group(part) {
                let res = seg_check(
                    &|p: &Vector3| grid.lower_bound(p),
                    &|p: &Vector3| grid.upper_bound(p),
                    c,
                    thresh,
                    0.5 * grid.delta(),
                );
                let bound_hit = match res {
                    Seg::Clear => continue,
                    Seg::Hit(v) => Some(v - c.radius),
                    Seg::Unsure => None,
                };
                if let (Some(d), false) = (bound_hit, identify) {
                    return Err(Collision {
                        part,
                        other: Other::Obstacle(Obstacle::Structure(ids[0])),
                        distance: d,
                    });
                }
                if let (Some(d), true) = (bound_hit, ids.len() == 1) {
                    return Err(Collision {
                        part,
                        other: Other::Obstacle(Obstacle::Structure(ids[0])),
                        distance: d,
                    });
                }
                for &s in ids {
                    let (d, _, _) = self.exact_capsule_structure(c, s, margin + 1e-6);
                    if d < margin {
                        return Err(Collision {
                            part,
                            other: Other::Obstacle(Obstacle::Structure(s)),
                            distance: d,
                        });
                    }
                }
                if let Some(d) = bound_hit {
                    // The bound proves contact; f32 rounding in the exact query missed it.
                    return Err(Collision {
                        part,
                        other: Other::Obstacle(Obstacle::Structure(ids[0])),
                        distance: d,
                    });
                }
            }
        }
        Ok(())
    }

    /// Every colliding pair (clearance below `margin`), for reports; slower than
    /// [`Scene::check`], which stops at the first.
    pub fn collisions(&self, q: &JointVector, margin: f64) -> Vec<Collision> {
        let (caps, _) = self.place(q);
        self.collisions_placed(&caps, margin)
    }

    /// [`Scene::collisions`] for already placed capsules (exact queries for every pair).
    pub fn collisions_placed(&self, caps: &[Capsule; N_PARTS], margin: f64) -> Vec<Collision> {
        let mut out = Vec::new();
        for &(a, b) in &self.pairs {
            let (ca, cb) = (&caps[a.index()], &caps[b.index()]);
            let (s, t) = closest_segment_segment(&ca.a, &ca.b, &cb.a, &cb.b);
            let d = (ca.at(s) - cb.at(t)).norm() - ca.radius - cb.radius;
            if d < margin {
                out.push(Collision {
                    part: a,
                    other: Other::Part(b),
                    distance: d,
                });
            }
        }
        for part in PartId::ALL {
            let c = &caps[part.index()];
            let fb = |p: &Vector3| self.bore_sdf(p);
            if self.cfg.bore.enabled
                && let Some(v) =
                    seg_check(&fb, &fb, c, c.radius + margin, MIN_LEN).hit_or(c.radius + margin)
            {
                out.push(Collision {
                    part,
                    other: Other::Obstacle(Obstacle::Bore),
                    distance: v - c.radius,
                });
            }
            let ft = |p: &Vector3| self.table_sdf(p);
            if self.cfg.table.enabled
                && let Some(v) =
                    seg_check(&ft, &ft, c, c.radius + margin, MIN_LEN).hit_or(c.radius + margin)
            {
                out.push(Collision {
                    part,
                    other: Other::Obstacle(Obstacle::Table),
                    distance: v - c.radius,
                });
            }
            if let Some((_, ids)) = self.group(part) {
                for &s in ids {
                    let (d, _, _) = self.exact_capsule_structure(c, s, margin + 1e-6);
                    if d < margin {
                        out.push(Collision {
                            part,
                            other: Other::Obstacle(Obstacle::Structure(s)),
                            distance: d,
                        });
                    }
                }
            }
        }
        out
    }

    /// Minimum distance per part with witness points (for velocity scaling), from the
    /// distance fields (patient: within about the grid's trilinear error, see
    /// [`SdfGrid::estimate`]; bore, table and self: exact to 0.1 mm).
    pub fn min_distance(&self, q: &JointVector) -> MinDistances {
        self.min_distance_impl(q, false)
    }

    /// Like [`Scene::min_distance`] but with exact parry queries against the patient
    /// meshes (slower: tens to hundreds of microseconds).
    pub fn min_distance_exact(&self, q: &JointVector) -> MinDistances {
        self.min_distance_impl(q, true)
    }

    fn min_distance_impl(&self, q: &JointVector, exact: bool) -> MinDistances {
        let (caps, _) = self.place(q);
        let none = |part| PartDistance {
            part,
            other: Other::Obstacle(Obstacle::Bore),
            distance: f64::INFINITY,
            on_part: [0.0; 3],
            on_other: [0.0; 3],
        };
        let mut parts: [PartDistance; N_PARTS] = core::array::from_fn(|i| none(PartId::ALL[i]));
        let consider = |parts: &mut [PartDistance; N_PARTS], pd: PartDistance| {
            let slot = &mut parts[pd.part.index()];
            if pd.distance < slot.distance {
                *slot = pd;
            }
        };
        // Self pairs first (exact and cheap): they cap the searches below.
        for &(a, b) in &self.pairs {
            let (ca, cb) = (&caps[a.index()], &caps[b.index()]);
            let (s, t) = closest_segment_segment(&ca.a, &ca.b, &cb.a, &cb.b);
            let (pa, pb) = (ca.at(s), cb.at(t));
            let dir = (pb - pa).try_normalize(1e-15).unwrap_or(Vector3::x());
            let d = (pb - pa).norm() - ca.radius - cb.radius;
            let (wa, wb) = (arr(&(pa + dir * ca.radius)), arr(&(pb - dir * cb.radius)));
            consider(
                &mut parts,
                PartDistance {
                    part: a,
                    other: Other::Part(b),
                    distance: d,
                    on_part: wa,
                    on_other: wb,
                },
            );
            consider(
                &mut parts,
                PartDistance {
                    part: b,
                    other: Other::Part(a),
                    distance: d,
                    on_part: wb,
                    on_other: wa,
                },
            );
        }
        for part in PartId::ALL {
            let c = &caps[part.index()];
            let cap = |parts: &[PartDistance; N_PARTS]| parts[part.index()].distance + c.radius;
            let analytic =
                |parts: &mut [PartDistance; N_PARTS], f: &dyn Fn(&Vector3) -> f64, o: Obstacle| {
                    let ff = |p: &Vector3| f(p);
                    let (v, t) = seg_min(&ff, 1.0, c, 1e-4, cap(parts));
                    if v - c.radius >= parts[part.index()].distance {
                        return;
                    }
                    let p = c.at(t);
                    let n = num_gradient(&ff, &p, 1e-5);
                    let pd = PartDistance {
                        part,
                        other: Other::Obstacle(o),
                        distance: v - c.radius,
                        on_part: arr(&(p - n * c.radius)),
                        on_other: arr(&(p - n * v)),
                    };
                    consider(parts, pd);
                };
            if self.cfg.bore.enabled {
                analytic(&mut parts, &|p| self.bore_sdf(p), Obstacle::Bore);
            }
            if self.cfg.table.enabled {
                analytic(&mut parts, &|p| self.table_sdf(p), Obstacle::Table);
            }
            let Some((grid, ids)) = self.group(part) else {
                continue;
            };
            if exact {
                for &s in ids {
                    let (d, p1, p2) = self.exact_capsule_structure(c, s, 1.0);
                    let pd = PartDistance {
                        part,
                        other: Other::Obstacle(Obstacle::Structure(s)),
                        distance: d,
                        on_part: arr(&p1),
                        on_other: arr(&p2),
                    };
                    consider(&mut parts, pd);
                }
                continue;
            }
            let f = |p: &Vector3| grid.estimate(p);
            let (v, t) = seg_min(&f, 3f64.sqrt(), c, 0.25 * grid.step(), cap(&parts));
            if v - c.radius >= parts[part.index()].distance {
                continue;
            }
            let p = c.at(t);
            let n = grid.gradient(&p);
            // Which structure of the group: the one whose bounding box is nearest.
            let s = if ids.len() == 1 {
                ids[0]
            } else {
                *ids.iter()
                    .min_by(|&&a, &&b| self.box_dist(a, &p).total_cmp(&self.box_dist(b, &p)))
                    .unwrap_or(&ids[0])
            };
            let pd = PartDistance {
                part,
                other: Other::Obstacle(Obstacle::Structure(s)),
                distance: v - c.radius,
                on_part: arr(&(p - n * c.radius)),
                on_other: arr(&(p - n * v)),
            };
            consider(&mut parts, pd);
        }
        let nearest = *parts
            .iter()
            .min_by(|a, b| a.distance.total_cmp(&b.distance))
            .unwrap_or(&parts[0]);
        MinDistances { parts, nearest }
    }

    fn box_dist(&self, s: usize, p: &Vector3) -> f64 {
        let (lo, hi) = &self.boxes[s];
        crate::math::dist_to_box(p, lo, hi)
    }

    /// Whether the point is inside structure `s` (exact, pseudo-normals).
    pub fn contains(&self, s: usize, p: &Vector3) -> bool {
        self.parry[s].contains_point(&parry3d::math::Pose::IDENTITY, to_parry(p))
    }

    /// The needle relative to the skin: whether the tip is inside, its depth along the
    /// needle below the skin and the entry point, and the structures holding the tip.
    pub fn needle_state(&self, q: &JointVector) -> NeedleState {
        let (_, tip) = self.place(q);
        let p = tip.translation.vector;
        let d = tip.rotation.matrix().column(2).into_owned();
        let tip_in: Vec<usize> = (0..self.structures.len())
            .filter(|&s| {
                let (lo, hi) = &self.boxes[s];
                crate::math::dist_to_box(&p, lo, hi) == 0.0 && self.contains(s, &p)
            })
            .collect();
        let skin = self.skin_index();
        let inside = skin.is_some_and(|s| tip_in.contains(&s));
        let (mut depth, mut entry) = (0.0, None);
        if let (true, Some(s)) = (inside, skin) {
            let ray = parry3d::query::Ray::new(to_parry(&p), to_parry(&-d));
            let len = self.robot.needle_length();
            match self.parry[s].cast_ray(&parry3d::math::Pose::IDENTITY, &ray, len as f32, false) {
                Some(toi) => {
                    depth = toi as f64;
                    entry = Some(arr(&(p - d * depth)));
                }
                None => depth = len,
            }
        }
        NeedleState {
            tip: arr(&p),
            direction: arr(&d),
            tip_inside_skin: inside,
            depth,
            entry,
            tip_in,
        }
    }

    /// The structures along the straight path `start + s dir`, `s` in [0, length]
    /// (m): for planning a needle path (entry, first contact, passages, clearance).
    pub fn path_hits(&self, start: &Vector3, dir: &Vector3, length: f64) -> Vec<PathHit> {
        let d = dir.try_normalize(1e-15).unwrap_or(Vector3::z());
        let end = start + d * length;
        let slo = start.inf(&end);
        let shi = start.sup(&end);
        let id = parry3d::math::Pose::IDENTITY;
        let mut out = Vec::with_capacity(self.structures.len());
        for (si, s) in self.structures.iter().enumerate() {
            let (blo, bhi) = self.boxes[si];
            let start_inside = self.contains(si, start);
            let mut ts = Vec::new();
            if !(shi.x < blo.x
                || shi.y < blo.y
                || shi.z < blo.z
                || slo.x > bhi.x
                || slo.y > bhi.y
                || slo.z > bhi.z)
            {
                for t in 0..s.mesh.len() {
                    let [a, b, c] = s.mesh.corners(t);
                    let tlo = a.inf(&b).inf(&c);
                    let thi = a.sup(&b).sup(&c);
                    if thi.x < slo.x
                        || thi.y < slo.y
                        || thi.z < slo.z
                        || tlo.x > shi.x
                        || tlo.y > shi.y
                        || tlo.z > shi.z
                    {
                        continue;
                    }
                    if let Some((tt, _)) = segment_triangle(start, &end, &a, &b, &c) {
                        ts.push(tt * length);
                    }
                }
            }
            ts.sort_by(f64::total_cmp);
            ts.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
            let mut intervals = Vec::new();
            let mut inside = start_inside;
            let mut open = 0.0;
            for &t in &ts {
                if inside {
                    intervals.push((open, t));
                } else {
                    open = t;
                }
                inside = !inside;
            }
            if inside {
                intervals.push((open, length));
            }
            let clearance = if !intervals.is_empty() {
                0.0
            } else {
                let seg = parry3d::shape::Segment::new(to_parry(start), to_parry(&end));
                parry3d::query::distance(&id, &seg, &id, &self.parry[si])
                    .map(|r| r.distance as f64)
                    .unwrap_or(f64::INFINITY)
            };
            out.push(PathHit {
                structure: si,
                name: s.name.clone(),
                kind: s.kind,
                needle_allowed: s.kind.needle_allowed(),
                start_inside,
                first_hit: intervals.first().map(|iv| iv.0),
                intervals,
                clearance,
            });
        }
        out
    }

    /// The structures along the current needle line: from the needle's back end
    /// through the tip and `ahead` metres beyond it (distances measured from the back
    /// end; the tip is at `needle_length`).
    pub fn needle_path_distances(&self, q: &JointVector, ahead: f64) -> Vec<PathHit> {
        let (caps, _) = self.place(q);
        let n = &caps[PartId::Needle.index()];
        let len = (n.b - n.a).norm();
        let dir = (n.b - n.a) / len.max(1e-12);
        self.path_hits(&n.a, &dir, len + ahead.max(0.0))
    }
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
