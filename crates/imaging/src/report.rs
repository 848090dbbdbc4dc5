//! The report of a plan: axial, sagittal and coronal PNG slices through the target with
//! the bone, the structures the planner avoided (each in its colour, blended), the needle
//! path, the entry and the target drawn over the CT (lung window L -500 / W 1500), and
//! a PLY scene (scene frame, m) of the body, bone, path and the robot at the target
//! configuration. [`plan_table`] is the table of alternatives `ctbot plan` prints;
//! [`markups_line`] the plan as a 3D Slicer markups line.

use crate::patient::{CtPatient, Placement};
use crate::plan::Plan;
use crate::surface::mask_surface;
use collision::mesh::TriMesh;
use collision::render::{Image, draw_text};
use collision::scene::Scene;
use nalgebra::Vector3;
use std::path::{Path, PathBuf};

/// An axis-aligned LPS slice plane through a point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SlicePlane {
    /// z = const; image right = +x (the patient's left), down = +y (posterior).
    Axial,
    /// x = const; image right = +y (posterior), up = +z (head).
    Sagittal,
    /// y = const; image right = +x, up = +z.
    Coronal,
}

impl SlicePlane {
    /// (horizontal axis, vertical axis, normal axis, vertical flipped).
    fn axes(self) -> (usize, usize, usize, bool) {
        match self {
            SlicePlane::Axial => (0, 1, 2, false),
            SlicePlane::Sagittal => (1, 2, 0, true),
            SlicePlane::Coronal => (0, 2, 1, true),
        }
    }

    fn name(self) -> &'static str {
        match self {
            SlicePlane::Axial => "axial",
            SlicePlane::Sagittal => "sagittal",
            SlicePlane::Coronal => "coronal",
        }
    }
}

/// Renders one slice through `plan`'s target.
pub fn render_slice(p: &CtPatient, plan: &Plan, plane: SlicePlane) -> Image {
    let v = &p.volume;
    let (lo, hi) = v.grid.lps_bounds();
    let (ha, va, na, flip) = plane.axes();
    let step = v.grid.spacing.iter().cloned().fold(f64::INFINITY, f64::min);
    let w = ((hi[ha] - lo[ha]) / step).ceil() as usize + 1;
    let h = ((hi[va] - lo[va]) / step).ceil() as usize + 1;
    let target = Vector3::from(plan.target_lps_mm);
    let entry = Vector3::from(plan.entry_lps_mm);
    let mut img = Image::new(w, h, [0, 0, 0]);
    let to_px = |q: &Vector3<f64>| {
        let x = ((q[ha] - lo[ha]) / step).round() as i64;
        let y = ((q[va] - lo[va]) / step).round() as i64;
        (x, if flip { h as i64 - 1 - y } else { y })
    };
    for py in 0..h {
        for px in 0..w {
            let vy = if flip { h - 1 - py } else { py };
            let mut q = target;
            q[ha] = lo[ha] + px as f64 * step;
            q[va] = lo[va] + vy as f64 * step;
            q[na] = target[na];
            let hu = v.sample(&q, -1000.0) as f64;
            let g = (((hu + 500.0) / 1500.0 + 0.5).clamp(0.0, 1.0) * 255.0) as u8;
            let mut c = [g, g, g];
            if p.segmentation.bone.contains(&q) {
                c = [255, (g as u16 / 3) as u8, (g as u16 / 3) as u8];
            }
            for (n, r) in p.segmentation.organs_at_risk.iter().enumerate() {
                if r.mask.contains(&q) {
                    let k = structure_colour(n);
                    c = std::array::from_fn(|i| ((c[i] as u16 + k[i] as u16) / 2) as u8);
                }
            }
            img.put(px as i64, py as i64, c);
        }
    }
    // The needle from 2 cm before the entry to the target (projected on the plane).
    let d = Vector3::from(plan.direction);
    let start = entry - d * 20.0;
    let n = ((target - start).norm() / (step / 2.0)).ceil() as usize;
    for i in 0..=n {
        let q = start + (target - start) * (i as f64 / n.max(1) as f64);
        let (x, y) = to_px(&q);
        img.put(x, y, [0, 255, 0]);
    }
    let mark = |img: &mut Image, q: &Vector3<f64>, c: [u8; 3]| {
        let (x, y) = to_px(q);
        for a in -2..=2 {
            for b in -2..=2 {
                if a * a + b * b >= 3 {
                    img.put(x + a, y + b, c);
                }
            }
        }
    };
    mark(&mut img, &entry, [255, 255, 0]);
    mark(&mut img, &target, [0, 255, 255]);
    let label = format!(
        "{} {}",
        plane.name(),
        if plan.nominal {
            "NOMINAL"
        } else {
            "REGISTERED"
        }
    );
    draw_text(&mut img, 4, 4, &label, 1, [255, 255, 255]);
    img
}

/// The overlay colour of the planner's `n`-th structure.
pub fn structure_colour(n: usize) -> [u8; 3] {
    const C: [[u8; 3]; 10] = [
        [230, 25, 75],
        [60, 180, 75],
        [255, 225, 25],
        [0, 130, 200],
        [245, 130, 48],
        [145, 30, 180],
        [70, 240, 240],
        [240, 50, 230],
        [210, 245, 60],
        [250, 190, 212],
    ];
    C[n % C.len()]
}

/// The alternatives of a plan result, one row each with every factor.
pub fn plan_table(r: &crate::plan::PlanResult) -> String {
    let mut out = String::from(
        " # | entry (LPS mm)          | depth | lung | pleura | pl.inc | skin inc | bone | robot | vessel>=3 | vessel<3 | emph | fissure | PTX  | bleed | cost\n",
    );
    let near = |p: &Plan, name: &str| {
        p.clearances_mm
            .get(name)
            .map(|d| format!("{:.1}", (d - r.needle_radius_mm).max(0.0)))
            .unwrap_or("-".into())
    };
    for (i, p) in r.plans.iter().enumerate() {
        out.push_str(&format!(
            "{i:>2} | {:>7.1} {:>7.1} {:>7.1} | {:>5.1} | {:>4.1} | {:>6} | {:>6.0} | {:>8.0} | {:>4.1} | {:>5.1} | {:>9} | {:>8} | {:>4.0} | {:>7} | {:.2} | {:.2}  | {:.1}\n",
            p.entry_lps_mm[0],
            p.entry_lps_mm[1],
            p.entry_lps_mm[2],
            p.depth_mm,
            p.lung_mm,
            p.pleural_crossings,
            p.pleural_incidence_deg,
            p.incidence_deg,
            p.bone_clearance_mm,
            p.robot_clearance_mm,
            near(p, crate::anatomy::names::VESSELS_LARGE),
            near(p, crate::anatomy::names::VESSELS_SMALL),
            p.emphysema_mm,
            if p.crosses_fissure { "CROSSES" } else { "no" },
            p.risk.pneumothorax,
            p.risk.haemorrhage,
            p.cost
        ));
    }
    out.push_str(
        "(depth, lung mm; angles deg; bone, robot and vessel columns: clearance of the needle's surface, mm; emph: path mm within 10 mm of emphysema; PTX, bleed: risk indices 0..1)\n",
    );
    out
}

/// The plan as a 3D Slicer markups line (`.mrk.json`, schema 1.0.3): entry and target
/// in LPS mm, with its length.
pub fn markups_line(p: &Plan) -> serde_json::Value {
    let point = |id: &str, label: &str, v: &[f64; 3]| {
        serde_json::json!({
            "id": id,
            "label": label,
            "description": "",
            "associatedNodeID": "",
            "position": v,
            "orientation": [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0],
            "selected": true,
            "locked": true,
            "visibility": true,
            "positionStatus": "defined"
        })
    };
    serde_json::json!({
        "@schema": "https://raw.githubusercontent.com/slicer/slicer/main/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#",
        "markups": [{
            "type": "Line",
            "coordinateSystem": "LPS",
            "coordinateUnits": "mm",
            "locked": true,
            "fixedNumberOfControlPoints": true,
            "labelFormat": "needle path",
            "lastUsedControlPointNumber": 2,
            "controlPoints": [
                point("1", "entry", &p.entry_lps_mm),
                point("2", "target", &p.target_lps_mm)
            ],
            "measurements": [{
                "name": "length",
                "enabled": true,
                "value": p.depth_mm,
                "units": "mm",
                "printFormat": "%-#4.4g%s"
            }]
        }]
    })
}

fn prism(a: &Vector3<f64>, b: &Vector3<f64>, r: f64, sides: usize) -> TriMesh {
    let axis = (b - a).try_normalize(1e-12).unwrap_or(Vector3::z());
    let u = axis
        .cross(&if axis.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        })
        .normalize();
    let w = axis.cross(&u);
    let mut m = TriMesh::default();
    for end in [a, b] {
        for s in 0..sides {
            let t = std::f64::consts::TAU * s as f64 / sides as f64;
            m.vertices.push(end + (u * t.cos() + w * t.sin()) * r);
        }
    }
    let n = sides as u32;
    for s in 0..n {
        let s1 = (s + 1) % n;
        m.triangles.push([s, s1, n + s1]);
        m.triangles.push([s, n + s1, n + s]);
    }
    for s in 1..n - 1 {
        m.triangles.push([0, s + 1, s]);
        m.triangles.push([n, n + s, n + s + 1]);
    }
    m
}

/// Writes the PLY scene: body (grey), bone (ivory), path (green), robot (blue).
pub fn write_scene_ply(
    p: &CtPatient,
    scene: &Scene,
    plan: &Plan,
    path: &Path,
) -> std::io::Result<()> {
    let place: &Placement = &p.placement;
    let mut all = TriMesh::default();
    let mut colours: Vec<[u8; 3]> = Vec::new();
    let mut add = |m: &TriMesh, c: [u8; 3]| {
        all.append(m);
        colours.extend(std::iter::repeat_n(c, m.vertices.len()));
    };
    if let Some(skin) = p.structures.iter().find(|s| s.name == "skin") {
        add(&skin.mesh, [170, 170, 170]);
    }
    if let Ok((bone, _)) = mask_surface(&p.segmentation.bone, 4.0, |q| place.to_scene(q)) {
        add(&bone, [240, 230, 200]);
    }
    let e = place.to_scene(&Vector3::from(plan.entry_lps_mm));
    let t = place.to_scene(&Vector3::from(plan.target_lps_mm));
    add(&prism(&e, &t, 0.001, 6), [0, 220, 0]);
    let q = kinematics::JointVector::from_column_slice(&plan.q);
    let (caps, _) = scene.place(&q);
    for c in &caps {
        add(&prism(&c.a, &c.b, c.radius, 8), [60, 90, 230]);
    }
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    all.write_ply(&mut f, Some(&colours))
}

/// Writes `axial.png`, `sagittal.png`, `coronal.png` and `scene.ply` for `plan` into
/// `dir`; returns the files.
pub fn write_report(
    p: &CtPatient,
    scene: &Scene,
    plan: &Plan,
    dir: &Path,
) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut out = Vec::new();
    for plane in [SlicePlane::Axial, SlicePlane::Sagittal, SlicePlane::Coronal] {
        let f = dir.join(format!("{}.png", plane.name()));
        render_slice(p, plan, plane).write_png(&f)?;
        out.push(f);
    }
    let f = dir.join("scene.ply");
    write_scene_ply(p, scene, plan, &f).map_err(|e| format!("{}: {e}", f.display()))?;
    out.push(f);
    Ok(out)
}
