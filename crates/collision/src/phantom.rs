//! The MIRD-5 adult phantom (Snyder et al., MIRD Pamphlet 5 revised; Cristy & Eckerman)
//! generated as closed triangle meshes from the equations in `PATIENT.md`.
//!
//! Frame: origin at the centre of the base of the trunk, +x = the phantom's left,
//! +y = posterior, +z = toward the head (DICOM LPS axes). The equations are in cm; the
//! meshes are in metres.
//!
//! - trunk (skin), ribs, spine and scapulae are simple extrusions and are meshed exactly
//!   on a parametric lattice (side length about `resolution`);
//! - lungs and heart (ellipsoids with cuts) are meshed by marching tetrahedra of a
//!   signed implicit function on a cubic grid of step `organ_resolution`.
//!
//! Every mesh passes [`TriMesh::from_raw`], so it is closed, manifold and outward.

use crate::math::Vector3;
use crate::mesh::{MeshError, MeshLoadOptions, MeshUnits, RawMesh, TriMesh};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// What a structure is, which decides who may enter it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StructureKind {
    /// The body surface. Only the needle may be inside.
    Skin,
    /// A lung (the needle's target; the needle may be inside).
    Lung,
    /// Ribs (never allowed).
    Rib,
    /// Spine (never allowed).
    Spine,
    /// Heart (never allowed).
    Heart,
    /// Scapulae (never allowed).
    Scapula,
    /// Another structure from a user file; the needle may not enter it.
    Other,
}

impl StructureKind {
    /// Whether the needle (tip and shaft) may be inside this structure.
    pub fn needle_allowed(self) -> bool {
        matches!(self, StructureKind::Skin | StructureKind::Lung)
    }
}

/// A named closed mesh of the patient.
#[derive(Clone, Debug)]
pub struct Structure {
    /// Name ("skin", "left lung", ...).
    pub name: String,
    /// Kind (decides the allowed-inside rules).
    pub kind: StructureKind,
    /// The closed, outward-oriented mesh (m, phantom frame).
    pub mesh: TriMesh,
}

/// Resolution of the generated phantom.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhantomConfig {
    /// Grid step of the marching-tetrahedra organs (lungs, heart) and the edge length
    /// along ribs, spine and scapulae (m). Default 0.004 m (lung volume within 1% of
    /// the analytic value).
    pub organ_resolution: f64,
    /// Edge length of the skin (trunk) mesh (m). Default 0.01 m; the workspace analysis
    /// bins tip poses at its vertices.
    pub skin_resolution: f64,
}

impl Default for PhantomConfig {
    fn default() -> Self {
        Self {
            organ_resolution: 0.004,
            skin_resolution: 0.01,
        }
    }
}

const CM: f64 = 0.01;

/// MIRD trunk: `(x/20)^2 + (y/10)^2 <= 1, 0 <= z <= 70` (cm).
pub fn inside_trunk(p: &Vector3) -> bool {
    let (x, y, z) = (p.x / CM, p.y / CM, p.z / CM);
    (x / 20.0).powi(2) + (y / 10.0).powi(2) <= 1.0 && (0.0..=70.0).contains(&z)
}

/// MIRD lung (left for `left = true`, centre x = +8.5 cm), with the medial cut-out.
pub fn inside_lung(p: &Vector3, left: bool) -> bool {
    lung_fn(p, left) <= 0.0
}

/// MIRD rib `n` (1..12) or, for `n = 0`, any rib.
pub fn inside_rib(p: &Vector3, n: usize) -> bool {
    let (x, y, z) = (p.x / CM, p.y / CM, p.z / CM);
    let ring = (x / 17.0).powi(2) + (y / 9.8).powi(2) <= 1.0
        && (x / 16.4).powi(2) + (y / 9.2).powi(2) >= 1.0;
    if !ring {
        return false;
    }
    let hit = |k: usize| {
        let z0 = rib_bottom_cm(k);
        z >= z0 && z <= z0 + 1.4
    };
    if n == 0 { (1..=12).any(hit) } else { hit(n) }
}

/// Bottom of rib `n` (1..12) in cm: `35.3 + 2.8 (n - 1)`; each rib is 1.4 cm tall.
pub fn rib_bottom_cm(n: usize) -> f64 {
    35.3 + 2.8 * (n as f64 - 1.0)
}

fn ell(p: &Vector3, c: [f64; 3], a: [f64; 3]) -> f64 {
    let q = ((p.x - c[0]) / a[0]).powi(2)
        + ((p.y - c[1]) / a[1]).powi(2)
        + ((p.z - c[2]) / a[2]).powi(2);
    (q.sqrt() - 1.0) * a[0].min(a[1]).min(a[2])
}

/// Signed implicit function of a lung (negative inside; metres, approximately a distance).
fn lung_fn(p: &Vector3, left: bool) -> f64 {
    let s = if left { 1.0 } else { -1.0 };
    let e1 = ell(
        p,
        [s * 8.5 * CM, 0.0, 43.5 * CM],
        [5.0 * CM, 7.5 * CM, 24.0 * CM],
    );
    let e2 = ell(
        p,
        [s * 2.5 * CM, 0.0, 43.5 * CM],
        [5.0 * CM, 7.5 * CM, 24.0 * CM],
    );
    let cut = p.y.max(e2);
    e1.max(43.5 * CM - p.z).max(-cut)
}

/// Heart: half-ellipsoid (4, 4, 7 cm; local z' in -7..0) joined to a hemisphere
/// (r = 3.99 cm, z' in 0..3.99), rotated 25 deg about y so the apex points to the
/// phantom's left and down, centred at (0, -3, 50.32) cm.
fn heart_fn(p: &Vector3) -> f64 {
    let c = Vector3::new(0.0, -3.0 * CM, 50.32 * CM);
    let r = nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), -25f64.to_radians());
    let l = r.inverse() * (p - c);
    let e = ell(&l, [0.0; 3], [4.0 * CM, 4.0 * CM, 7.0 * CM]).max(l.z);
    let h = (l.norm() - 3.99 * CM).max(-l.z);
    e.min(h)
}

/// Whether `p` is inside the (simplified) MIRD heart.
pub fn inside_heart(p: &Vector3) -> bool {
    heart_fn(p) <= 0.0
}

/// Generates all structures: skin, left lung, right lung, ribs, spine, heart, scapulae.
pub fn mird_structures(cfg: &PhantomConfig) -> Result<Vec<Structure>, MeshError> {
    let h = cfg.organ_resolution;
    let s = |name: &str, kind, mesh| Structure {
        name: name.to_string(),
        kind,
        mesh,
    };
    Ok(vec![
        s(
            "skin",
            StructureKind::Skin,
            trunk_mesh(cfg.skin_resolution)?,
        ),
        s("left lung", StructureKind::Lung, lung_mesh(true, h)?),
        s("right lung", StructureKind::Lung, lung_mesh(false, h)?),
        s("ribs", StructureKind::Rib, ribs_mesh(h)?),
        s("spine", StructureKind::Spine, spine_mesh(h)?),
        s("heart", StructureKind::Heart, heart_mesh(h)?),
        s("scapulae", StructureKind::Scapula, scapulae_mesh(h)?),
    ])
}

fn finish(raw: RawMesh) -> Result<TriMesh, MeshError> {
    let opts = MeshLoadOptions {
        units: MeshUnits::Metres,
        weld_tolerance: 1e-9,
        ..Default::default()
    };
    Ok(TriMesh::from_raw(&raw, &opts)?.0)
}

/// The boundary of a parametric solid `f(u, v, w)`, `u, v, w` in [0, 1], on an
/// `nu x nv x nw` lattice; `periodic_v` closes the v direction. Collapsed faces
/// (e.g. `u = 0` on an axis) are removed by the validator.
fn param_solid(
    raw: &mut RawMesh,
    nu: usize,
    nv: usize,
    nw: usize,
    periodic_v: bool,
    f: impl Fn(f64, f64, f64) -> Vector3,
) {
    let mut ids: HashMap<(usize, usize, usize), u64> = HashMap::new();
    let mut id = |raw: &mut RawMesh, i: usize, j: usize, k: usize| -> u64 {
        let j = if periodic_v { j % nv } else { j };
        *ids.entry((i, j, k)).or_insert_with(|| {
            let p = f(
                i as f64 / nu as f64,
                j as f64 / nv as f64,
                k as f64 / nw as f64,
            );
            raw.vertices.push([p.x, p.y, p.z]);
            (raw.vertices.len() - 1) as u64
        })
    };
    let mut quad = |raw: &mut RawMesh, c: [(usize, usize, usize); 4]| {
        let q: Vec<u64> = c.iter().map(|&(i, j, k)| id(raw, i, j, k)).collect();
        raw.polygons.push(vec![q[0], q[1], q[2]]);
        raw.polygons.push(vec![q[0], q[2], q[3]]);
    };
    for &i in &[0, nu] {
        for j in 0..nv {
            for k in 0..nw {
                quad(
                    raw,
                    [(i, j, k), (i, j + 1, k), (i, j + 1, k + 1), (i, j, k + 1)],
                );
            }
        }
    }
    for &k in &[0, nw] {
        for i in 0..nu {
            for j in 0..nv {
                quad(
                    raw,
                    [(i, j, k), (i + 1, j, k), (i + 1, j + 1, k), (i, j + 1, k)],
                );
            }
        }
    }
    if !periodic_v {
        for &j in &[0, nv] {
            for i in 0..nu {
                for k in 0..nw {
                    quad(
                        raw,
                        [(i, j, k), (i + 1, j, k), (i + 1, j, k + 1), (i, j, k + 1)],
                    );
                }
            }
        }
    }
}

fn segs(length: f64, h: f64, min: usize) -> usize {
    ((length / h).ceil() as usize).max(min)
}

/// Solid elliptic cylinder: centre (cx, cy), semi-axes (a, b), z in [z0, z1] (m).
fn elliptic_cylinder(raw: &mut RawMesh, c: [f64; 2], ab: [f64; 2], z: [f64; 2], h: f64) {
    let perim = std::f64::consts::PI
        * (3.0 * (ab[0] + ab[1]) - ((3.0 * ab[0] + ab[1]) * (ab[0] + 3.0 * ab[1])).sqrt());
    let nv = segs(perim, h, 16);
    let nw = segs(z[1] - z[0], h, 1);
    let nu = segs(ab[0].min(ab[1]), h, 1);
    param_solid(raw, nu, nv, nw, true, |u, v, w| {
        let t = v * std::f64::consts::TAU;
        Vector3::new(
            c[0] + u * ab[0] * t.cos(),
            c[1] + u * ab[1] * t.sin(),
            z[0] + w * (z[1] - z[0]),
        )
    });
}

/// The trunk (skin) mesh.
pub fn trunk_mesh(h: f64) -> Result<TriMesh, MeshError> {
    let mut raw = RawMesh::default();
    elliptic_cylinder(
        &mut raw,
        [0.0, 0.0],
        [20.0 * CM, 10.0 * CM],
        [0.0, 70.0 * CM],
        h,
    );
    finish(raw)
}

/// The spine mesh: `(x/2)^2 + ((y-5.5)/2.5)^2 <= 1, 22 <= z <= 70` (cm).
pub fn spine_mesh(h: f64) -> Result<TriMesh, MeshError> {
    let mut raw = RawMesh::default();
    elliptic_cylinder(
        &mut raw,
        [0.0, 5.5 * CM],
        [2.0 * CM, 2.5 * CM],
        [22.0 * CM, 70.0 * CM],
        h,
    );
    finish(raw)
}

/// The twelve ribs (one mesh, twelve closed components).
pub fn ribs_mesh(h: f64) -> Result<TriMesh, MeshError> {
    let mut raw = RawMesh::default();
    for n in 1..=12 {
        let z0 = rib_bottom_cm(n) * CM;
        let nv = segs(0.85, h, 48);
        param_solid(&mut raw, 1, nv, segs(0.014, h, 2), true, |u, v, w| {
            let t = v * std::f64::consts::TAU;
            let a = (16.4 + 0.6 * u) * CM;
            let b = (9.2 + 0.6 * u) * CM;
            Vector3::new(a * t.cos(), b * t.sin(), z0 + w * 1.4 * CM)
        });
    }
    finish(raw)
}

/// The two scapulae: between the ellipses (17, 9.8) and (19, 9.8) cm, y > 0,
/// 0.25 <= y/|x| <= 1.25, 50.9 <= z <= 67.3 cm.
pub fn scapulae_mesh(h: f64) -> Result<TriMesh, MeshError> {
    let mut raw = RawMesh::default();
    let (p0, p1) = (0.25f64.atan(), 1.25f64.atan());
    let r =
        |a: f64, b: f64, phi: f64| 1.0 / ((phi.cos() / a).powi(2) + (phi.sin() / b).powi(2)).sqrt();
    for side in [1.0, -1.0] {
        param_solid(
            &mut raw,
            1,
            segs(0.12, h, 12),
            segs(0.164, h, 4),
            false,
            |u, v, w| {
                let phi = p0 + v * (p1 - p0);
                let rr = r(17.0, 9.8, phi) + u * (r(19.0, 9.8, phi) - r(17.0, 9.8, phi));
                Vector3::new(
                    side * rr * phi.cos() * CM,
                    rr * phi.sin() * CM,
                    (50.9 + w * 16.4) * CM,
                )
            },
        );
    }
    finish(raw)
}

/// A lung by marching tetrahedra at grid step `h`.
pub fn lung_mesh(left: bool, h: f64) -> Result<TriMesh, MeshError> {
    let s = if left { 1.0 } else { -1.0 };
    let (a, b) = (
        Vector3::new(s * 3.5 * CM, -7.5 * CM, 43.5 * CM),
        Vector3::new(s * 13.5 * CM, 7.5 * CM, 67.5 * CM),
    );
    let lo = a.inf(&b);
    let hi = a.sup(&b);
    finish(marching_tetrahedra(|p| lung_fn(p, left), lo, hi, h))
}

/// The heart by marching tetrahedra at grid step `h`.
pub fn heart_mesh(h: f64) -> Result<TriMesh, MeshError> {
    let lo = Vector3::new(-9.0 * CM, -9.0 * CM, 41.0 * CM);
    let hi = Vector3::new(9.0 * CM, 3.0 * CM, 58.0 * CM);
    finish(marching_tetrahedra(heart_fn, lo, hi, h))
}

/// Marching tetrahedra (Kuhn 6-tetrahedra split of each cube, consistent across cubes)
/// of the zero level set of `f` (negative inside) over `[lo, hi]` padded by two cells.
/// Edge vertices are shared, so the output is closed and manifold; each triangle is
/// oriented with its normal toward the positive side.
pub fn marching_tetrahedra(
    f: impl Fn(&Vector3) -> f64,
    lo: Vector3,
    hi: Vector3,
    h: f64,
) -> RawMesh {
    let lo = lo - Vector3::repeat(2.0 * h);
    let n = ((hi - lo) / h).map(|v| v.ceil() as usize + 3);
    let (nx, ny, nz) = (n.x, n.y, n.z);
    let idx = |i: usize, j: usize, k: usize| (k * ny + j) * nx + i;
    let pos = |i: usize, j: usize, k: usize| lo + Vector3::new(i as f64, j as f64, k as f64) * h;
    let mut vals = vec![0.0; nx * ny * nz];
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let mut v = f(&pos(i, j, k));
                // Keep edge vertices off the grid nodes (no zero-length edges).
                if v.abs() < 1e-4 * h {
                    v = if v < 0.0 { -1e-4 * h } else { 1e-4 * h };
                }
                vals[idx(i, j, k)] = v;
            }
        }
    }
    let mut raw = RawMesh::default();
    let mut edge_ids: HashMap<(usize, usize), u64> = HashMap::new();
    let node_pos = |id: usize| {
        let i = id % nx;
        let j = (id / nx) % ny;
        let k = id / (nx * ny);
        pos(i, j, k)
    };
    let mut edge_vertex = |raw: &mut RawMesh, a: usize, b: usize| -> u64 {
        let key = (a.min(b), a.max(b));
        *edge_ids.entry(key).or_insert_with(|| {
            let (fa, fb) = (vals[a], vals[b]);
            let t = fa / (fa - fb);
            let p = node_pos(a) + (node_pos(b) - node_pos(a)) * t;
            raw.vertices.push([p.x, p.y, p.z]);
            (raw.vertices.len() - 1) as u64
        })
    };
    const PERMS: [[usize; 3]; 6] = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    for k in 0..nz - 1 {
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                // Quick reject: all eight corners on one side.
                let mut neg = 0;
                for c in 0..8 {
                    if vals[idx(i + (c & 1), j + ((c >> 1) & 1), k + (c >> 2))] < 0.0 {
                        neg += 1;
                    }
                }
                if neg == 0 || neg == 8 {
                    continue;
                }
                for perm in PERMS {
                    let mut c = [0usize; 3];
                    let mut tet = [idx(i, j, k); 4];
                    for (s, &ax) in perm.iter().enumerate() {
                        c[ax] += 1;
                        tet[s + 1] = idx(i + c[0], j + c[1], k + c[2]);
                    }
                    let inside: Vec<usize> =
                        tet.iter().copied().filter(|&v| vals[v] < 0.0).collect();
                    let outside: Vec<usize> =
                        tet.iter().copied().filter(|&v| vals[v] >= 0.0).collect();
                    let polys: Vec<Vec<u64>> = match inside.len() {
                        1 => vec![
                            outside
                                .iter()
                                .map(|&o| edge_vertex(&mut raw, inside[0], o))
                                .collect(),
                        ],
                        3 => vec![
                            inside
                                .iter()
                                .map(|&v| edge_vertex(&mut raw, v, outside[0]))
                                .collect(),
                        ],
                        2 => {
                            let (i0, i1, o0, o1) = (inside[0], inside[1], outside[0], outside[1]);
                            let q = [
                                edge_vertex(&mut raw, i0, o0),
                                edge_vertex(&mut raw, i0, o1),
                                edge_vertex(&mut raw, i1, o1),
                                edge_vertex(&mut raw, i1, o0),
                            ];
                            vec![vec![q[0], q[1], q[2]], vec![q[0], q[2], q[3]]]
                        }
                        _ => continue,
                    };
                    let cin =
                        inside.iter().map(|&v| node_pos(v)).sum::<Vector3>() / inside.len() as f64;
                    let cout = outside.iter().map(|&v| node_pos(v)).sum::<Vector3>()
                        / outside.len() as f64;
                    for mut t in polys {
                        let p: Vec<Vector3> = t
                            .iter()
                            .map(|&v| Vector3::from(raw.vertices[v as usize]))
                            .collect();
                        let nrm = (p[1] - p[0]).cross(&(p[2] - p[0]));
                        if nrm.dot(&(cout - cin)) < 0.0 {
                            t.swap(1, 2);
                        }
                        raw.polygons.push(t);
                    }
                }
            }
        }
    }
    raw
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn analytic_inside_tests() {
        assert!(inside_trunk(&Vector3::new(0.0, 0.0, 0.35)));
        assert!(!inside_trunk(&Vector3::new(0.21, 0.0, 0.35)));
        assert!(inside_lung(&Vector3::new(0.10, 0.0, 0.50), true));
        assert!(!inside_lung(&Vector3::new(0.10, 0.0, 0.50), false));
        assert!(inside_lung(&Vector3::new(-0.10, 0.0, 0.50), false));
        assert!(inside_rib(&Vector3::new(0.167, 0.0, 0.36), 1));
        assert!(!inside_rib(&Vector3::new(0.167, 0.0, 0.372), 0));
        assert!(inside_heart(&Vector3::new(0.0, -0.03, 0.5032)));
    }

    #[test]
    fn trunk_mesh_is_closed_with_the_elliptic_cylinder_volume() {
        let m = trunk_mesh(0.02).expect("trunk");
        let v = m.signed_volume();
        let exact = std::f64::consts::PI * 0.2 * 0.1 * 0.7;
        // A polygon inscribed in the ellipse loses (2 pi / n)^2 / 6 of the area.
        assert!((v - exact).abs() / exact < 0.01, "{v} vs {exact}");
    }
}
