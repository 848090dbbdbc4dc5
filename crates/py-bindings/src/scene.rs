//! The collision scene: the robot in the CT bore with the table and the patient.

use crate::{CtbotError, Model, invalid, joint_vector, pose_array, read_rows, vec_array, vector3};
use collision::robot::{Capsule, N_PARTS, PartId};
use collision::{
    MeshLoadOptions, MeshUnits, Obstacle, Other, PartDistance, PathHit, PatientConfig,
    PhantomConfig, SceneConfig,
};
use kinematics::{JointVector, Vector3};
use numpy::ndarray::Array2;
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayMethods};
use pyo3::create_exception;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Arc;

create_exception!(
    ctbot,
    CollisionError,
    CtbotError,
    "A collision scene could not be built: a mesh file, a scene file or a scene setting was refused."
);

pub(crate) fn collision_err(e: impl std::fmt::Display) -> PyErr {
    CollisionError::new_err(e.to_string())
}

/// The `patient` argument: not given, None, "mird", "none" or a mesh path.
pub(crate) enum PatientArg {
    Unset,
    NoPatient,
    Mird,
    Mesh(PathBuf),
}

impl<'a, 'py> FromPyObject<'a, 'py> for PatientArg {
    type Error = PyErr;

    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> Result<Self, Self::Error> {
        if obj.is_none() {
            return Ok(PatientArg::NoPatient);
        }
        if let Ok(s) = obj.extract::<String>() {
            return Ok(match s.as_str() {
                "mird" => PatientArg::Mird,
                "none" => PatientArg::NoPatient,
                _ => PatientArg::Mesh(PathBuf::from(s)),
            });
        }
        obj.extract::<PathBuf>().map(PatientArg::Mesh).map_err(|_| {
            invalid("patient must be 'mird', None or the path of a mesh file (PLY/STL/OBJ)")
        })
    }
}

/// (vertices (V, 3), faces (F, 3)).
pub(crate) type MeshArrays<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<i64>>);
/// (ends (9, 2, 3), radii (9,)).
type CapsuleArrays<'py> = (Bound<'py, PyArray3<f64>>, Bound<'py, PyArray1<f64>>);

const SCENE_KEYS: [&str; 6] = ["bore", "table", "patient", "robot", "base", "sdf"];

/// Reads a scene TOML file: the collision crate's `SceneConfig` sections at the top
/// level, or under `[scene]` (the `ctbot-workspace --config` layout, whose `[workspace]`
/// table is ignored here).
pub(crate) fn read_scene_toml(path: &Path) -> PyResult<SceneConfig> {
    let err = |m: String| collision_err(format!("{}: {m}", path.display()));
    let text = std::fs::read_to_string(path).map_err(|e| err(format!("cannot read: {e}")))?;
    let mut table: toml::Table = text.parse().map_err(|e| err(format!("{e}")))?;
    if let Some(scene) = table.remove("scene") {
        table = match scene {
            toml::Value::Table(t) => t,
            _ => return Err(err("[scene] must be a table".into())),
        };
    } else {
        table.remove("workspace");
    }
    for k in table.keys() {
        if !SCENE_KEYS.contains(&k.as_str()) {
            return Err(err(format!(
                "unknown section `{k}` (expected one of {})",
                SCENE_KEYS.join(", ")
            )));
        }
    }
    table.try_into().map_err(|e| err(format!("{e}")))
}

fn units(s: &str) -> PyResult<MeshUnits> {
    Ok(match s {
        "m" | "metres" | "meters" => MeshUnits::Metres,
        "cm" | "centimetres" | "centimeters" => MeshUnits::Centimetres,
        "mm" | "millimetres" | "millimeters" => MeshUnits::Millimetres,
        "auto" => MeshUnits::Auto,
        other => {
            return Err(invalid(format!(
                "mesh_units must be 'm', 'cm', 'mm' or 'auto', got '{other}'"
            )));
        }
    })
}

fn positive(name: &str, v: Option<f64>) -> PyResult<Option<f64>> {
    match v {
        Some(x) if !(x.is_finite() && x > 0.0) => Err(invalid(format!(
            "{name} must be a positive finite number, got {x}"
        ))),
        _ => Ok(v),
    }
}

fn other_kind(o: Other) -> &'static str {
    match o {
        Other::Obstacle(Obstacle::Bore) => "bore",
        Other::Obstacle(Obstacle::Table) => "table",
        Other::Obstacle(Obstacle::Structure(_)) => "structure",
        Other::Part(_) => "part",
    }
}

/// The collision scene: the robot's capsules placed by FK in the CT gantry with the
/// table and the patient (MIRD phantom, a body mesh, or none). Scene frame = the
/// phantom frame (m): +x the patient's left, +y posterior, +z toward the head, the bore
/// axis along z. Immutable; the batch queries run in parallel with the GIL released.
#[pyclass(module = "ctbot", frozen)]
pub struct Scene {
    /// Shared with the teleoperation steps built on it (`ctbot.TeleopStep`).
    pub(crate) inner: Arc<collision::Scene>,
    margin: f64,
}

impl Scene {
    fn margin(&self, m: Option<f64>) -> PyResult<f64> {
        let m = m.unwrap_or(self.margin);
        if !m.is_finite() {
            return Err(invalid(format!("margin must be finite, got {m}")));
        }
        Ok(m)
    }

    fn other_name(&self, o: Other) -> String {
        self.inner.name_of(o).to_owned()
    }

    fn part_distance<'py>(
        &self,
        py: Python<'py>,
        pd: &PartDistance,
    ) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("part", pd.part.name())?;
        if pd.distance.is_finite() {
            d.set_item("other", self.other_name(pd.other))?;
            d.set_item("other_kind", other_kind(pd.other))?;
        } else {
            d.set_item("other", py.None())?;
            d.set_item("other_kind", py.None())?;
        }
        d.set_item("distance", pd.distance)?;
        d.set_item("on_part", vec_array(py, &pd.on_part))?;
        d.set_item("on_other", vec_array(py, &pd.on_other))?;
        Ok(d)
    }

    fn collision_dict<'py>(
        &self,
        py: Python<'py>,
        c: &collision::Collision,
    ) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("part", c.part.name())?;
        d.set_item("other", self.other_name(c.other))?;
        d.set_item("other_kind", other_kind(c.other))?;
        d.set_item("distance", c.distance)?;
        Ok(d)
    }

    fn path_dicts<'py>(&self, py: Python<'py>, hits: &[PathHit]) -> PyResult<Bound<'py, PyList>> {
        let l = PyList::empty(py);
        for h in hits {
            let d = PyDict::new(py);
            d.set_item("structure", h.structure)?;
            d.set_item("name", &h.name)?;
            d.set_item("kind", kind_name(h.kind))?;
            d.set_item("needle_allowed", h.needle_allowed)?;
            d.set_item("start_inside", h.start_inside)?;
            d.set_item("first_hit", h.first_hit)?;
            d.set_item("intervals", h.intervals.clone())?;
            d.set_item("clearance", h.clearance)?;
            l.append(d)?;
        }
        Ok(l)
    }

    fn rows(&self, qs: &Bound<'_, PyAny>) -> PyResult<Vec<JointVector>> {
        let (_, v) = read_rows(qs, "qs", 7)?;
        Ok(v.chunks_exact(7)
            .map(JointVector::from_column_slice)
            .collect())
    }

    fn structure_index(&self, s: &Bound<'_, PyAny>) -> PyResult<usize> {
        let structures = self.inner.structures();
        if let Ok(i) = s.extract::<usize>() {
            if i < structures.len() {
                return Ok(i);
            }
            return Err(invalid(format!(
                "structure index {i} out of range (the scene has {})",
                structures.len()
            )));
        }
        let name: String = s
            .extract()
            .map_err(|_| invalid("structure must be an index or a name"))?;
        structures
            .iter()
            .position(|st| st.name == name)
            .ok_or_else(|| {
                let names: Vec<&str> = structures.iter().map(|s| s.name.as_str()).collect();
                invalid(format!(
                    "no structure named '{name}' (the scene has: {})",
                    names.join(", ")
                ))
            })
    }
}

fn kind_name(k: collision::StructureKind) -> &'static str {
    use collision::StructureKind::*;
    match k {
        Skin => "skin",
        Lung => "lung",
        Rib => "rib",
        Spine => "spine",
        Heart => "heart",
        Scapula => "scapula",
        Other => "other",
    }
}

/// Reads placed capsules: ends (9, 2, 3) and radii (9,).
fn read_capsules(
    ends: &Bound<'_, PyAny>,
    radii: &Bound<'_, PyAny>,
) -> PyResult<[Capsule; N_PARTS]> {
    let arr = ends
        .cast::<PyArray3<f64>>()
        .map_err(|_| invalid("ends must be a (9, 2, 3) float64 array"))?;
    let ro = arr.readonly();
    let e = ro.as_array();
    if e.shape() != [N_PARTS, 2, 3] {
        return Err(invalid(format!(
            "ends must have shape (9, 2, 3), got {:?}",
            e.shape()
        )));
    }
    if e.iter().any(|v| !v.is_finite()) {
        return Err(invalid("ends has non-finite values"));
    }
    let r = crate::read_f64s(radii, "radii")?;
    if r.len() != N_PARTS {
        return Err(invalid(format!(
            "radii must have 9 values, got {}",
            r.len()
        )));
    }
    if let Some(i) = r.iter().position(|&x| x < 0.0) {
        return Err(invalid(format!("radii[{i}] is negative")));
    }
    Ok(core::array::from_fn(|i| Capsule {
        a: Vector3::new(e[[i, 0, 0]], e[[i, 0, 1]], e[[i, 0, 2]]),
        b: Vector3::new(e[[i, 1, 0]], e[[i, 1, 1]], e[[i, 1, 2]]),
        radius: r[i],
    }))
}

#[pymethods]
impl Scene {
    /// Builds a scene. Arguments left at None take the value of `config` (a TOML file
    /// with the collision crate's `[bore]`, `[table]`, `[patient]`, `[robot]`, `[base]`,
    /// `[sdf]` sections, see docs/COLLISION.md) or the documented defaults.
    ///
    /// - bore_radius: radius of the CT bore (m), default 0.325; bore=False removes the
    ///   gantry.
    /// - table: whether the table is in the scene (default True).
    /// - patient: "mird" (the MIRD-5 phantom, default), None (no patient) or the path of
    ///   a closed body mesh (PLY/STL/OBJ) used as the skin, in `mesh_units` ("m", "cm",
    ///   "mm" or "auto").
    /// - resolution / skin_resolution: MIRD organ and skin mesh resolution (m), default
    ///   0.004 / 0.01.
    /// - sdf_step: grid step of the patient's distance fields (m), default 0.005.
    /// - margin: the default safety margin (m) of `check` and `check_many`.
    ///
    /// Raises CollisionError (with the Rust message) for refused meshes, files and
    /// settings; building takes about a second with the default phantom (GIL released).
    #[new]
    #[pyo3(signature = (bore_radius = None, table = None, patient = PatientArg::Unset, mesh_units = "auto", resolution = None, skin_resolution = None, sdf_step = None, margin = 0.0, config = None, bore = None))]
    #[pyo3(
        text_signature = "(bore_radius=None, table=None, patient='mird', mesh_units='auto', resolution=None, skin_resolution=None, sdf_step=None, margin=0.0, config=None, bore=None)"
    )]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        bore_radius: Option<f64>,
        table: Option<bool>,
        patient: PatientArg,
        mesh_units: &str,
        resolution: Option<f64>,
        skin_resolution: Option<f64>,
        sdf_step: Option<f64>,
        margin: f64,
        config: Option<PathBuf>,
        bore: Option<bool>,
    ) -> PyResult<Self> {
        let mut cfg = match &config {
            Some(p) => read_scene_toml(p)?,
            None => SceneConfig::default(),
        };
        if !margin.is_finite() {
            return Err(invalid(format!("margin must be finite, got {margin}")));
        }
        if let Some(r) = positive("bore_radius", bore_radius)? {
            cfg.bore.radius = r;
        }
        if let Some(b) = bore {
            cfg.bore.enabled = b;
        }
        if let Some(t) = table {
            cfg.table.enabled = t;
        }
        let units = units(mesh_units)?;
        match patient {
            PatientArg::Unset => {}
            PatientArg::NoPatient => cfg.patient = PatientConfig::None,
            PatientArg::Mird => {
                if !matches!(cfg.patient, PatientConfig::Mird(_)) {
                    cfg.patient = PatientConfig::Mird(PhantomConfig::default());
                }
            }
            PatientArg::Mesh(path) => {
                cfg.patient = PatientConfig::Mesh {
                    path: path.display().to_string(),
                    options: MeshLoadOptions {
                        units,
                        ..Default::default()
                    },
                };
            }
        }
        let resolution = positive("resolution", resolution)?;
        let skin_resolution = positive("skin_resolution", skin_resolution)?;
        if resolution.is_some() || skin_resolution.is_some() {
            match &mut cfg.patient {
                PatientConfig::Mird(p) => {
                    if let Some(r) = resolution {
                        p.organ_resolution = r;
                    }
                    if let Some(r) = skin_resolution {
                        p.skin_resolution = r;
                    }
                }
                _ => {
                    return Err(invalid(
                        "resolution and skin_resolution apply to the MIRD phantom only",
                    ));
                }
            }
        }
        if let Some(s) = positive("sdf_step", sdf_step)? {
            cfg.sdf.step = s;
        }
        let inner = py
            .detach(|| collision::Scene::new(&cfg))
            .map_err(collision_err)?;
        Ok(Self {
            inner: Arc::new(inner),
            margin,
        })
    }

    /// Builds a scene from a TOML file (the collision crate's SceneConfig sections, at
    /// the top level or under `[scene]`). Same as `Scene(config=path, margin=margin)`.
    #[classmethod]
    #[pyo3(signature = (path, margin = 0.0))]
    fn from_toml(
        _cls: &Bound<'_, pyo3::types::PyType>,
        py: Python<'_>,
        path: PathBuf,
        margin: f64,
    ) -> PyResult<Self> {
        Self::new(
            py,
            None,
            None,
            PatientArg::Unset,
            "auto",
            None,
            None,
            None,
            margin,
            Some(path),
            None,
        )
    }

    /// The default safety margin (m) of `check` and `check_many`.
    #[getter(margin)]
    fn get_margin(&self) -> f64 {
        self.margin
    }

    /// The scene configuration as TOML text (every section, defaults filled in).
    fn config_toml(&self) -> PyResult<String> {
        toml::to_string_pretty(self.inner.config()).map_err(collision_err)
    }

    /// The robot model of the scene (its `[robot] model`).
    #[getter]
    fn model(&self) -> Model {
        Model {
            inner: self.inner.robot().model,
        }
    }

    /// Pose (4, 4) of the robot's DH base frame in the scene frame.
    #[getter]
    fn base_pose<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        pose_array(py, self.inner.base_pose())
    }

    /// Names of the robot parts in capsule order ("carriage", ..., "needle").
    #[getter]
    fn part_names(&self) -> Vec<&'static str> {
        PartId::ALL.iter().map(|p| p.name()).collect()
    }

    /// The patient structures as (name, kind) pairs, kind one of "skin", "lung", "rib",
    /// "spine", "heart", "scapula", "other".
    #[getter]
    fn structures(&self) -> Vec<(String, &'static str)> {
        self.inner
            .structures()
            .iter()
            .map(|s| (s.name.clone(), kind_name(s.kind)))
            .collect()
    }

    /// What was repaired in a loaded body mesh (dict of counts), None for MIRD / no patient.
    fn repair_report<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        match self.inner.patient_repair_report() {
            None => Ok(None),
            Some(r) => {
                let v = serde_json::to_value(r).map_err(collision_err)?;
                Ok(Some(crate::log::to_py(py, &v)?))
            }
        }
    }

    /// Why the body mesh cannot be where a patient lies (list of str, empty when
    /// plausible): wider than the bore, poking out of it, through, into, above or off
    /// the table, not along the bore axis, or clear of the gantry; each names the numbers.
    fn placement_warnings(&self) -> Vec<String> {
        self.inner
            .placement_warnings()
            .iter()
            .map(ToString::to_string)
            .collect()
    }

    /// Checks configuration q (7,) with a safety margin (m; default: the scene's):
    /// None when free, else a dict {part, other, other_kind, distance} naming the first
    /// pair found closer than the margin (distance <= 0 when touching or inside).
    /// Joint limits are not checked.
    #[pyo3(signature = (q, margin = None))]
    fn check<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
        margin: Option<f64>,
    ) -> PyResult<Option<Bound<'py, PyDict>>> {
        let q = joint_vector(q, "q")?;
        let m = self.margin(margin)?;
        match self.inner.check(&q, m) {
            Ok(()) => Ok(None),
            Err(c) => Ok(Some(self.collision_dict(py, &c)?)),
        }
    }

    /// Every pair closer than the margin for configuration q (7,): a list of dicts like
    /// `check`'s (slower than `check`, which stops at the first).
    #[pyo3(signature = (q, margin = None))]
    fn collisions<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
        margin: Option<f64>,
    ) -> PyResult<Bound<'py, PyList>> {
        let q = joint_vector(q, "q")?;
        let m = self.margin(margin)?;
        let l = PyList::empty(py);
        for c in self.inner.collisions(&q, m) {
            l.append(self.collision_dict(py, &c)?)?;
        }
        Ok(l)
    }

    /// Checks configurations qs (N, 7) in parallel (GIL released): a bool array (N,),
    /// True where the configuration collides (same answer as `check` per row).
    #[pyo3(signature = (qs, margin = None))]
    fn check_many<'py>(
        &self,
        py: Python<'py>,
        qs: &Bound<'py, PyAny>,
        margin: Option<f64>,
    ) -> PyResult<Bound<'py, PyArray1<bool>>> {
        let qs = self.rows(qs)?;
        let m = self.margin(margin)?;
        let scene = &self.inner;
        let out: Vec<bool> = py.detach(|| {
            qs.par_iter()
                .with_min_len(16)
                .map(|q| scene.check(q, m).is_err())
                .collect()
        });
        Ok(PyArray1::from_vec(py, out))
    }

    /// Minimum distance per part for q (7,): {"parts": {part name: dict}, "nearest":
    /// dict}, each dict {part, other, other_kind, distance (m, negative when
    /// penetrating), on_part (3,), on_other (3,)} with witness points in the scene
    /// frame. From the distance fields (within ~2 % or a quarter grid step for the
    /// patient); exact=True uses exact mesh queries (slower).
    #[pyo3(signature = (q, exact = false))]
    fn min_distance<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
        exact: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let q = joint_vector(q, "q")?;
        let md = if exact {
            self.inner.min_distance_exact(&q)
        } else {
            self.inner.min_distance(&q)
        };
        let parts = PyDict::new(py);
        for pd in &md.parts {
            parts.set_item(pd.part.name(), self.part_distance(py, pd)?)?;
        }
        let d = PyDict::new(py);
        d.set_item("parts", parts)?;
        d.set_item("nearest", self.part_distance(py, &md.nearest)?)?;
        Ok(d)
    }

    /// Nearest clearance (m) of the whole robot for each configuration qs (N, 7): an
    /// array (N,) equal to `min_distance(q)["nearest"]["distance"]`, in parallel with
    /// the GIL released.
    fn distance_many<'py>(
        &self,
        py: Python<'py>,
        qs: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let qs = self.rows(qs)?;
        let scene = &self.inner;
        let out: Vec<f64> = py.detach(|| {
            qs.par_iter()
                .with_min_len(8)
                .map(|q| scene.min_distance(q).nearest.distance)
                .collect()
        });
        Ok(PyArray1::from_vec(py, out))
    }

    /// The needle relative to the patient for q (7,): dict {tip (3,), direction (3,),
    /// tip_inside_skin, depth (m below the skin along the needle), entry ((3,) or None),
    /// tip_in (names of the structures containing the tip)}.
    fn needle_state<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let q = joint_vector(q, "q")?;
        let ns = self.inner.needle_state(&q);
        let d = PyDict::new(py);
        d.set_item("tip", vec_array(py, &ns.tip))?;
        d.set_item("direction", vec_array(py, &ns.direction))?;
        d.set_item("tip_inside_skin", ns.tip_inside_skin)?;
        d.set_item("depth", ns.depth)?;
        d.set_item("entry", ns.entry.map(|e| vec_array(py, &e)))?;
        let names: Vec<&str> = ns
            .tip_in
            .iter()
            .map(|&i| self.inner.structures()[i].name.as_str())
            .collect();
        d.set_item("tip_in", names)?;
        Ok(d)
    }

    /// The structures along the needle line for q (7,), from the needle's back end
    /// through the tip and `ahead` m beyond (distances from the back end; the tip is at
    /// the needle length): one dict per structure {structure, name, kind,
    /// needle_allowed, start_inside, first_hit (m or None), intervals [(enter, exit)],
    /// clearance (m)}.
    #[pyo3(signature = (q, ahead = 0.1))]
    fn needle_path<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
        ahead: f64,
    ) -> PyResult<Bound<'py, PyList>> {
        let q = joint_vector(q, "q")?;
        if !(ahead.is_finite() && ahead >= 0.0) {
            return Err(invalid(format!("ahead must be >= 0, got {ahead}")));
        }
        let hits = self.inner.needle_path_distances(&q, ahead);
        self.path_dicts(py, &hits)
    }

    /// The structures along the straight path start + s direction, s in [0, length]
    /// (m, scene frame): dicts as in `needle_path`.
    fn path_hits<'py>(
        &self,
        py: Python<'py>,
        start: &Bound<'py, PyAny>,
        direction: &Bound<'py, PyAny>,
        length: f64,
    ) -> PyResult<Bound<'py, PyList>> {
        let s = vector3(start, "start")?;
        let d = vector3(direction, "direction")?;
        if d.norm() < 1e-12 {
            return Err(invalid("direction must be non-zero"));
        }
        if !(length.is_finite() && length > 0.0) {
            return Err(invalid(format!("length must be positive, got {length}")));
        }
        let hits = self.inner.path_hits(&s, &d, length);
        self.path_dicts(py, &hits)
    }

    /// The robot's capsules for q (7,) in the scene frame: (ends (9, 2, 3), radii (9,)),
    /// parts in `part_names` order, each capsule the segment ends[i, 0] -> ends[i, 1]
    /// swept by radii[i].
    fn capsules<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
    ) -> PyResult<CapsuleArrays<'py>> {
        let q = joint_vector(q, "q")?;
        let (caps, _) = self.inner.place(&q);
        let mut e = numpy::ndarray::Array3::<f64>::zeros((N_PARTS, 2, 3));
        for (i, c) in caps.iter().enumerate() {
            for k in 0..3 {
                e[[i, 0, k]] = c.a[k];
                e[[i, 1, k]] = c.b[k];
            }
        }
        let r: Vec<f64> = caps.iter().map(|c| c.radius).collect();
        Ok((PyArray3::from_owned_array(py, e), PyArray1::from_vec(py, r)))
    }

    /// Checks capsules given directly (ends (9, 2, 3), radii (9,), as from `capsules`,
    /// possibly moved) by the same rules as `check`: None when free, else the dict.
    #[pyo3(signature = (ends, radii, margin = None))]
    fn check_capsules<'py>(
        &self,
        py: Python<'py>,
        ends: &Bound<'py, PyAny>,
        radii: &Bound<'py, PyAny>,
        margin: Option<f64>,
    ) -> PyResult<Option<Bound<'py, PyDict>>> {
        let caps = read_capsules(ends, radii)?;
        let m = self.margin(margin)?;
        match self.inner.check_placed(&caps, m) {
            Ok(()) => Ok(None),
            Err(c) => Ok(Some(self.collision_dict(py, &c)?)),
        }
    }

    /// Exact clearance (m) between the capsule a (3,) -> b (3,) of `radius` (m) and a
    /// structure (index or name), with parry's mesh queries: dict {distance (negative
    /// when the axis starts inside; inf beyond `max_distance`), on_capsule (3,),
    /// on_structure (3,)}.
    #[pyo3(signature = (structure, a, b, radius = 0.0, max_distance = 1.0))]
    fn structure_distance<'py>(
        &self,
        py: Python<'py>,
        structure: &Bound<'py, PyAny>,
        a: &Bound<'py, PyAny>,
        b: &Bound<'py, PyAny>,
        radius: f64,
        max_distance: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let s = self.structure_index(structure)?;
        if !(radius.is_finite() && radius >= 0.0 && max_distance.is_finite() && max_distance > 0.0)
        {
            return Err(invalid("radius must be >= 0 and max_distance positive"));
        }
        let c = Capsule {
            a: vector3(a, "a")?,
            b: vector3(b, "b")?,
            radius,
        };
        let (d, p1, p2) = self.inner.exact_capsule_structure(&c, s, max_distance);
        let out = PyDict::new(py);
        out.set_item("distance", d)?;
        out.set_item("on_capsule", vec_array(py, p1.as_slice()))?;
        out.set_item("on_structure", vec_array(py, p2.as_slice()))?;
        Ok(out)
    }

    /// Whether point p (3,) (scene frame) is inside a structure (index or name).
    fn contains(&self, structure: &Bound<'_, PyAny>, p: &Bound<'_, PyAny>) -> PyResult<bool> {
        let s = self.structure_index(structure)?;
        Ok(self.inner.contains(s, &vector3(p, "p")?))
    }

    /// The mesh of a structure (index or name): (vertices (V, 3) float64 in m,
    /// faces (F, 3) int64, outward).
    fn mesh<'py>(
        &self,
        py: Python<'py>,
        structure: &Bound<'py, PyAny>,
    ) -> PyResult<MeshArrays<'py>> {
        let s = self.structure_index(structure)?;
        Ok(mesh_arrays(py, &self.inner.structures()[s].mesh))
    }

    /// The skin mesh: (vertices (V, 3) float64 in m, faces (F, 3) int64). Raises
    /// CollisionError when the scene has no patient.
    fn skin_mesh<'py>(&self, py: Python<'py>) -> PyResult<MeshArrays<'py>> {
        let s = self
            .inner
            .skin_index()
            .ok_or_else(|| CollisionError::new_err("the scene has no skin (no patient)"))?;
        Ok(mesh_arrays(py, &self.inner.structures()[s].mesh))
    }

    /// The scene's robot as URDF text (kinematic chain with limits, and the collision
    /// capsules as cylinders + end spheres in the link frames when `collision`).
    #[pyo3(signature = (name = "ctbot", collision = true))]
    fn urdf(&self, name: &str, collision: bool) -> PyResult<String> {
        collision::robot::robot_urdf(&self.inner.config().robot, name, collision)
            .map_err(collision_err)
    }

    fn __repr__(&self) -> String {
        let c = self.inner.config();
        let patient = match &c.patient {
            PatientConfig::Mird(_) => "'mird'".to_string(),
            PatientConfig::Mesh { path, .. } => format!("{path:?}"),
            PatientConfig::None => "None".to_string(),
        };
        format!(
            "Scene(bore_radius={}, bore={}, table={}, patient={patient}, structures={})",
            c.bore.radius,
            if c.bore.enabled { "True" } else { "False" },
            if c.table.enabled { "True" } else { "False" },
            self.inner.structures().len()
        )
    }
}

pub(crate) fn mesh_arrays<'py>(py: Python<'py>, m: &collision::TriMesh) -> MeshArrays<'py> {
    let v = Array2::from_shape_fn((m.vertices.len(), 3), |(i, k)| m.vertices[i][k]);
    let f = Array2::from_shape_fn((m.triangles.len(), 3), |(i, k)| m.triangles[i][k] as i64);
    (
        PyArray2::from_owned_array(py, v),
        PyArray2::from_owned_array(py, f),
    )
}
