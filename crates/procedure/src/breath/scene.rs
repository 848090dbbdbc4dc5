//! Where the breath meets the patient's geometry: the pleura's depth along a line, the
//! collision scene displaced by the breath, the robot's clearance to the patient.

use breathing::MotionField;
use imaging::volume::Volume;
use nalgebra::Vector3;

/// The depth along `line` (entry, unit direction; mm) at which it first enters the lung
/// in `ct` (HU below -500 for 3 mm on), or `None` when it does not within `max_mm`.
pub fn pleura_depth(
    ct: &Volume,
    entry: &Vector3<f64>,
    dir: &Vector3<f64>,
    max_mm: f64,
) -> Option<f64> {
    let step = 0.5;
    let mut run = 0.0;
    let mut d = 0.0;
    while d <= max_mm {
        let p = entry + dir * d;
        let lung = ct
            .grid
            .nearest(&p)
            .is_some_and(|[i, j, k]| ct.at(i, j, k) < -500.0);
        if lung {
            run += step;
            if run >= 3.0 {
                return Some(d - run + step);
            }
        } else {
            run = 0.0;
        }
        d += step;
    }
    None
}

/// The collision scene with its patient displaced by the breath at `s`: the lungs by the
/// field, every other structure (skin, ribs, spine, heart, a user's mesh) with the chest
/// wall. `placement` maps the CT's LPS to the scene.
pub fn breathing_scene(
    scene: &collision::Scene,
    placement: &imaging::patient::Placement,
    field: &MotionField,
    s: f64,
) -> Result<collision::Scene, collision::scene::SceneError> {
    let structures = scene
        .structures()
        .iter()
        .map(|st| {
            let mut st = st.clone();
            let lung = st.kind == collision::StructureKind::Lung;
            for v in &mut st.mesh.vertices {
                let p = placement.to_lps(v);
                let d = if lung {
                    field.displacement(&p, s)
                } else {
                    field.skin_displacement(s)
                };
                *v = placement.to_scene(&(p + d));
            }
            st
        })
        .collect();
    collision::Scene::from_structures(scene.config(), structures)
}

/// The robot's clearance (m) to the patient's body at `q`: every part but the needle
/// (which is meant to reach the skin), from the body's distance field sampled along each
/// capsule's axis less its radius; `None` without a patient.
pub fn patient_clearance(scene: &collision::Scene, q: &kinematics::JointVector) -> Option<f64> {
    let body = scene.body_field()?;
    let (caps, _) = scene.place(q);
    let needle = collision::PartId::Needle.index();
    let n = 32;
    caps.iter()
        .enumerate()
        .filter(|(i, _)| *i != needle)
        .flat_map(|(_, c)| {
            (0..=n).map(move |k| {
                let p = c.a + (c.b - c.a) * (k as f64 / n as f64);
                body.estimate(&p) - c.radius
            })
        })
        .reduce(f64::min)
}
