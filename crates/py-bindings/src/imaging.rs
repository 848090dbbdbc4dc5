//! CT import, segmentation, registration and needle planning (`ctbot.load_ct`,
//! `ctbot.segment`, `ctbot.register_points`, `ctbot.plan`, `ctbot.write_synthetic_ct`).
//!
//! Volumes are numpy arrays indexed `[k, j, i]` (slice, row, column) with a 4x4 `affine`
//! that maps `[i, j, k, 1]` to LPS mm.

use crate::invalid;
use imaging::io::dicom::{WriteOptions, write_series};
use imaging::io::nrrd::write_nrrd;
use imaging::patient::{CtPatientConfig, patient_from_volume};
use imaging::plan::PlanOptions;
use imaging::register::RegisterOptions;
use imaging::synth::{SynthCt, mird_ct};
use imaging::{Grid, Mask, Volume};
use indicatif::ProgressBar;
use numpy::ndarray::{Array2, Array3};
use numpy::{PyArray2, PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;

create_exception!(
    ctbot,
    ImagingError,
    crate::CtbotError,
    "A CT could not be read, segmented, registered or planned on."
);

fn err(e: impl std::fmt::Display) -> PyErr {
    ImagingError::new_err(e.to_string())
}

fn affine<'py>(py: Python<'py>, g: &Grid) -> Bound<'py, PyArray2<f64>> {
    let a = g.affine();
    PyArray2::from_owned_array(py, Array2::from_shape_fn((4, 4), |(r, c)| a[(r, c)]))
}

fn volume_array<'py, T: numpy::Element + Copy>(
    py: Python<'py>,
    g: &Grid,
    data: &[T],
) -> PyResult<Bound<'py, PyArray3<T>>> {
    let [nx, ny, nz] = g.dims;
    Array3::from_shape_vec((nz, ny, nx), data.to_vec())
        .map(|a| PyArray3::from_owned_array(py, a))
        .map_err(err)
}

/// A volume `[k, j, i]` and its affine.
type VolumeArrays<'py> = (Bound<'py, PyArray3<f32>>, Bound<'py, PyArray2<f64>>);

fn load(path: &std::path::Path, series: Option<&str>) -> PyResult<Volume> {
    imaging::load_ct(path, series, &ProgressBar::hidden()).map_err(err)
}

/// Reads a CT (DICOM folder, .nrrd/.nhdr, .nii/.nii.gz): returns `(hu, affine)` with
/// `hu` float32 `[k, j, i]` and `affine` (4, 4) voxel -> LPS mm.
#[pyfunction]
#[pyo3(signature = (path, series=None))]
pub fn load_ct<'py>(
    py: Python<'py>,
    path: PathBuf,
    series: Option<String>,
) -> PyResult<VolumeArrays<'py>> {
    let v = py.detach(|| load(&path, series.as_deref()))?;
    Ok((volume_array(py, &v.grid, &v.data)?, affine(py, &v.grid)))
}

/// Segments a CT file: a dict of uint8 masks `body`, `lungs`, `bone`, `visible_skin`
/// (`[k, j, i]`), the `affine` and the field-of-view report `fov` (dict).
#[pyfunction]
#[pyo3(signature = (path, series=None))]
pub fn segment<'py>(
    py: Python<'py>,
    path: PathBuf,
    series: Option<String>,
) -> PyResult<Bound<'py, PyDict>> {
    let s = py.detach(|| {
        let v = load(&path, series.as_deref())?;
        imaging::segment(&v, &Default::default()).map_err(err)
    })?;
    let d = PyDict::new(py);
    let put = |name: &str, m: &Mask| -> PyResult<()> {
        d.set_item(name, volume_array(py, &m.grid, &m.data)?)
    };
    put("body", &s.body)?;
    put("lungs", &s.lungs)?;
    put("bone", &s.bone)?;
    put("visible_skin", &s.visible_skin)?;
    d.set_item("affine", affine(py, &s.body.grid))?;
    let json = py.import("json")?;
    d.set_item(
        "fov",
        json.call_method1("loads", (serde_json::to_string(&s.fov).map_err(err)?,))?,
    )?;
    Ok(d)
}

fn points(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<nalgebra::Vector3<f64>>> {
    let np = obj.py().import("numpy")?;
    let a = np.call_method1("asarray", (obj, "float64"))?;
    let arr = a
        .cast::<numpy::PyArray2<f64>>()
        .map_err(|_| invalid(format!("{name} must be an (N, 3) array")))?;
    if arr.shape()[1] != 3 {
        return Err(invalid(format!("{name} must be an (N, 3) array")));
    }
    let r = arr.readonly();
    let v = r.as_array();
    Ok((0..v.nrows())
        .map(|i| nalgebra::Vector3::new(v[(i, 0)], v[(i, 1)], v[(i, 2)]))
        .collect())
}

/// Rigid registration of image points (LPS mm, (N, 3)) to robot points (base frame m,
/// (N, 3)): a dict with `rotation` (3, 3), `translation` (3,), `fre_mm`, `tre_loo_mm`,
/// `residuals_mm`, `loo_errors_mm`, `outliers`; `p_base = R p_lps / 1000 + t`.
#[pyfunction]
pub fn register_points<'py>(
    py: Python<'py>,
    robot_m: &Bound<'py, PyAny>,
    image_lps_mm: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let r = imaging::register_points(
        &points(robot_m, "robot_m")?,
        &points(image_lps_mm, "image_lps_mm")?,
        &RegisterOptions::default(),
    )
    .map_err(err)?;
    py.import("json")?
        .call_method1("loads", (serde_json::to_string(&r).map_err(err)?,))
}

/// Plans needle paths to `target` (LPS mm) in a CT file at the nominal placement: a dict
/// with `plans` (best first; each with `entry_lps_mm`, `target_lps_mm`, `direction`,
/// `depth_mm`, `bone_clearance_mm`, `robot_clearance_mm`, `q`, ...), `cone`, `rejected`,
/// `candidates` and `nominal`.
#[pyfunction]
#[pyo3(signature = (path, target, k=5, series=None))]
pub fn plan<'py>(
    py: Python<'py>,
    path: PathBuf,
    target: [f64; 3],
    k: usize,
    series: Option<String>,
) -> PyResult<Bound<'py, PyAny>> {
    let json = py.detach(|| -> PyResult<String> {
        let v = load(&path, series.as_deref())?;
        let scene_cfg = collision::scene::SceneConfig {
            patient: collision::scene::PatientConfig::None,
            ..Default::default()
        };
        let cfg = CtPatientConfig {
            target_lps_mm: Some(target),
            ..Default::default()
        };
        let p = patient_from_volume(v, &cfg, &scene_cfg).map_err(err)?;
        let scene =
            collision::Scene::from_structures(&scene_cfg, p.structures.clone()).map_err(err)?;
        let model = kinematics::RobotModel::new(scene_cfg.robot.model)
            .map_err(|e| err(format!("{e:?}")))?;
        let o = PlanOptions {
            k,
            ..Default::default()
        };
        let r = imaging::plan(
            &imaging::plan::PlanImage::of(&p),
            &scene,
            &model,
            &nalgebra::Vector3::from(target),
            &o,
        )
        .map_err(err)?;
        serde_json::to_string(&r).map_err(err)
    })?;
    py.import("json")?.call_method1("loads", (json,))
}

/// Writes the synthetic MIRD CT (voxels of `spacing_mm`) as a DICOM series in
/// `dir/series` and as `dir/ct.nrrd` (gzip); returns the volume's affine. With
/// `thorax`, the phantom has airways, a vessel tree, a fissure and a bulla
/// (`imaging::thorax_phantom`), and `dir/vessels.json` lists the vessel branches
/// (`a`, `b` LPS mm, `diameter_mm`).
#[pyfunction]
#[pyo3(signature = (dir, spacing_mm=5.0, thorax=false))]
pub fn write_synthetic_ct<'py>(
    py: Python<'py>,
    dir: PathBuf,
    spacing_mm: f64,
    thorax: bool,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    if !(1.0..=20.0).contains(&spacing_mm) {
        return Err(invalid("spacing_mm must be in [1, 20]"));
    }
    let g = py.detach(|| -> PyResult<Grid> {
        let detail = thorax.then(|| {
            std::sync::Arc::new(imaging::thorax_phantom::Thorax::new(
                7,
                SynthCt::default().nodule,
            ))
        });
        if let Some(t) = &detail {
            std::fs::create_dir_all(&dir).map_err(err)?;
            let branches: Vec<serde_json::Value> = t
                .vessels
                .iter()
                .map(|b| {
                    serde_json::json!({
                        "a": [b.a.x, b.a.y, b.a.z],
                        "b": [b.b.x, b.b.y, b.b.z],
                        "diameter_mm": b.diameter_mm,
                    })
                })
                .collect();
            std::fs::write(
                dir.join("vessels.json"),
                serde_json::to_string(&branches).map_err(err)?,
            )
            .map_err(err)?;
        }
        let (v, _) = mird_ct(&SynthCt {
            spacing_mm: [spacing_mm; 3],
            supersample: 1,
            thorax: detail,
            ..Default::default()
        });
        write_series(&v, &dir.join("series"), &WriteOptions::default()).map_err(err)?;
        write_nrrd(&v, &dir.join("ct.nrrd"), true).map_err(err)?;
        Ok(v.grid)
    })?;
    Ok(affine(py, &g))
}

/// Registers the imaging functions in the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("ImagingError", m.py().get_type::<ImagingError>())?;
    m.add_function(wrap_pyfunction!(load_ct, m)?)?;
    m.add_function(wrap_pyfunction!(segment, m)?)?;
    m.add_function(wrap_pyfunction!(register_points, m)?)?;
    m.add_function(wrap_pyfunction!(plan, m)?)?;
    m.add_function(wrap_pyfunction!(write_synthetic_ct, m)?)?;
    Ok(())
}
