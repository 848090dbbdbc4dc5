//! Closed triangle meshes: the data type, validation with repair reports, loading from
//! PLY (ASCII or binary little/big endian), STL (ASCII or binary) and OBJ, and writing PLY.
//!
//! Every structure of the scene is a [`TriMesh`] in metres in the scene (phantom) frame.
//! Inside/outside is only defined for a closed, consistently oriented two-manifold, so
//! [`TriMesh::from_raw`] either repairs a mesh (and says what it did in a
//! [`RepairReport`]) or refuses it with a [`MeshError`]; it never passes a mesh on which
//! inside/outside would be silently wrong.

use crate::math::{Vector3, bbox_of};
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, VecDeque};

mod read;

pub use read::{load_mesh, read_ply, read_raw};

/// An indexed triangle mesh (metres). Triangles are counter-clockwise seen from outside
/// (normals `(b - a) x (c - a)` point out) once validated.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions (m).
    pub vertices: Vec<Vector3>,
    /// Triangles as indices into `vertices`.
    pub triangles: Vec<[u32; 3]>,
}

/// Length unit of the numbers in a mesh file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum MeshUnits {
    /// Metres (scale 1).
    Metres,
    /// Centimetres (scale 0.01).
    Centimetres,
    /// Millimetres (scale 0.001), the usual unit of CT segmentations.
    Millimetres,
    /// Guess from the size: a body is 0.1..3 m long; a bounding-box diagonal above 30
    /// is read as millimetres, 3..30 as centimetres... the guess is reported.
    #[default]
    Auto,
}

/// Why a mesh was refused.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be read.
    #[error("mesh file {path}: {source}")]
    Io {
        /// File path.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a valid mesh of its format.
    #[error("mesh file {path}: parse error: {message}")]
    Parse {
        /// File path.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// The file extension is not .ply, .stl or .obj.
    #[error("mesh file {0}: unknown format (expected .ply, .stl or .obj)")]
    UnknownFormat(String),
    /// No triangles (after removing degenerate ones).
    #[error("mesh is empty (no usable triangles)")]
    Empty,
    /// A coordinate is NaN or infinite.
    #[error("mesh vertex {vertex} has a non-finite coordinate")]
    NonFinite {
        /// Vertex index.
        vertex: usize,
    },
    /// A triangle refers to a vertex that does not exist.
    #[error("triangle {triangle} refers to vertex {index} but the mesh has {n_vertices} vertices")]
    BadIndex {
        /// Triangle index.
        triangle: usize,
        /// The bad index.
        index: u64,
        /// Number of vertices.
        n_vertices: usize,
    },
    /// The size does not fit the stated units (a body in metres is 0.05..5 m across).
    #[error(
        "mesh bounding-box diagonal is {diagonal} m with units {units:?}: wrong units? (expected 0.05..5 m; set units = \"millimetres\" or a scale)"
    )]
    WrongUnits {
        /// Diagonal after scaling (m).
        diagonal: f64,
        /// The units that were applied.
        units: MeshUnits,
    },
    /// Edges used by one triangle only: the surface has holes.
    #[error(
        "mesh is not closed: {boundary_edges} boundary edges (holes); inside/outside is undefined"
    )]
    NotClosed {
        /// Number of edges with a single triangle.
        boundary_edges: usize,
    },
    /// Edges shared by more than two triangles.
    #[error("mesh is not a manifold: {edges} edges are shared by more than two triangles")]
    NonManifold {
        /// Number of such edges.
        edges: usize,
    },
    /// The orientation of the triangles cannot be made consistent (non-orientable).
    #[error("mesh triangles cannot be oriented consistently (non-orientable surface)")]
    NonOrientable,
}

/// What [`TriMesh::from_raw`] changed. Empty when the mesh was already clean.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RepairReport {
    /// Polygons with more than three corners that were fan-triangulated.
    pub polygons_triangulated: usize,
    /// Vertices at the same position that were merged (STL stores every corner apart).
    pub vertices_merged: usize,
    /// Vertices no triangle used, removed.
    pub unreferenced_vertices_removed: usize,
    /// Triangles with (near) zero area or repeated corners, removed.
    pub degenerate_triangles_removed: usize,
    /// Exact duplicate triangles removed.
    pub duplicate_triangles_removed: usize,
    /// Triangles flipped to agree with their neighbours.
    pub triangles_reoriented: usize,
    /// The whole mesh was inside-out (negative volume) and was flipped.
    pub flipped_inside_out: bool,
    /// The scale applied to the file's numbers (1 for metres).
    pub scale_applied: f64,
    /// Units guessed by [`MeshUnits::Auto`], if a guess was made.
    pub units_guessed: Option<MeshUnits>,
    /// Number of connected components (closed shells).
    pub components: usize,
}

impl RepairReport {
    /// Whether anything was changed (other than a unit scale).
    pub fn changed(&self) -> bool {
        self.polygons_triangulated > 0
            || self.vertices_merged > 0
            || self.unreferenced_vertices_removed > 0
            || self.degenerate_triangles_removed > 0
            || self.duplicate_triangles_removed > 0
            || self.triangles_reoriented > 0
            || self.flipped_inside_out
    }
}

impl std::fmt::Display for MeshUnits {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Metres => "metres",
            Self::Centimetres => "centimetres",
            Self::Millimetres => "millimetres",
            Self::Auto => "auto",
        })
    }
}

/// One line for people: what was repaired, the units and the shells, e.g. `34 vertices
/// merged, 2 triangles reoriented; units millimetres (guessed), scale 0.001; 1 shell`.
impl std::fmt::Display for RepairReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let counts = [
            (self.polygons_triangulated, "polygons triangulated"),
            (self.vertices_merged, "vertices merged"),
            (
                self.unreferenced_vertices_removed,
                "unused vertices removed",
            ),
            (
                self.degenerate_triangles_removed,
                "degenerate triangles removed",
            ),
            (
                self.duplicate_triangles_removed,
                "duplicate triangles removed",
            ),
            (self.triangles_reoriented, "triangles reoriented"),
        ];
        let mut parts: Vec<String> = counts
            .iter()
            .filter(|(n, _)| *n > 0)
            .map(|(n, what)| format!("{n} {what}"))
            .collect();
        if self.flipped_inside_out {
            parts.push("flipped (was inside out)".into());
        }
        if parts.is_empty() {
            parts.push("no repairs".into());
        }
        write!(f, "{}", parts.join(", "))?;
        match self.units_guessed {
            Some(u) => write!(f, "; units {u} (guessed)")?,
            None => write!(f, "; units as given")?,
        }
        write!(
            f,
            ", scale {}; {} shell{}",
            self.scale_applied,
            self.components,
            if self.components == 1 { "" } else { "s" }
        )
    }
}

/// Options for loading a user's mesh.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MeshLoadOptions {
    /// Units of the numbers in the file. Default [`MeshUnits::Auto`].
    pub units: MeshUnits,
    /// Extra scale applied after the unit scale (default 1).
    pub scale: f64,
    /// Translation (m) applied after scaling, into the scene (phantom) frame.
    pub translation: [f64; 3],
    /// Rotation about x, y, z (rad, applied in that order, before the translation).
    pub rotation_xyz: [f64; 3],
    /// Vertices closer than this (m) are merged (default 1e-6 m).
    pub weld_tolerance: f64,
}

impl Default for MeshLoadOptions {
    fn default() -> Self {
        Self {
            units: MeshUnits::Auto,
            scale: 1.0,
            translation: [0.0; 3],
            rotation_xyz: [0.0; 3],
            weld_tolerance: 1e-6,
        }
    }
}

/// Raw polygons as read from a file, before validation.
#[derive(Clone, Debug, Default)]
pub struct RawMesh {
    /// Vertex positions in file units.
    pub vertices: Vec<[f64; 3]>,
    /// Polygons (3 or more corners) as indices (unchecked).
    pub polygons: Vec<Vec<u64>>,
}

impl RawMesh {
    /// The axis-aligned box `[lo, hi]`: 8 corners and 6 outward quads (a closed body
    /// for tests and simple obstacles).
    pub fn cuboid(lo: [f64; 3], hi: [f64; 3]) -> RawMesh {
        const CORNERS: [[usize; 3]; 8] = [
            [0, 0, 0],
            [1, 0, 0],
            [1, 1, 0],
            [0, 1, 0],
            [0, 0, 1],
            [1, 0, 1],
            [1, 1, 1],
            [0, 1, 1],
        ];
        const QUADS: [[u64; 4]; 6] = [
            [0, 3, 2, 1],
            [4, 5, 6, 7],
            [0, 1, 5, 4],
            [1, 2, 6, 5],
            [2, 3, 7, 6],
            [3, 0, 4, 7],
        ];
        let ends = [lo, hi];
        RawMesh {
            vertices: CORNERS
                .iter()
                .map(|c| core::array::from_fn(|a| ends[c[a]][a]))
                .collect(),
            polygons: QUADS.iter().map(|q| q.to_vec()).collect(),
        }
    }
}

impl TriMesh {
    /// Number of triangles.
    pub fn len(&self) -> usize {
        self.triangles.len()
    }

    /// Whether there are no triangles.
    pub fn is_empty(&self) -> bool {
        self.triangles.is_empty()
    }

    /// The three corners of triangle `t`.
    #[inline]
    pub fn corners(&self, t: usize) -> [Vector3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }

    /// Enclosed volume (m^3) by the divergence theorem; positive for outward normals.
    pub fn signed_volume(&self) -> f64 {
        (0..self.len())
            .map(|t| {
                let [a, b, c] = self.corners(t);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    /// Surface area (m^2).
    pub fn area(&self) -> f64 {
        (0..self.len())
            .map(|t| {
                let [a, b, c] = self.corners(t);
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .sum()
    }

    /// Axis-aligned bounding box (min, max).
    pub fn bbox(&self) -> (Vector3, Vector3) {
        bbox_of(self.vertices.iter())
    }

    /// Appends another mesh (as separate components).
    pub fn append(&mut self, other: &TriMesh) {
        let off = self.vertices.len() as u32;
        self.vertices.extend_from_slice(&other.vertices);
        self.triangles.extend(
            other
                .triangles
                .iter()
                .map(|t| [t[0] + off, t[1] + off, t[2] + off]),
        );
    }

    /// Area-weighted vertex normals (unit, outward).
    pub fn vertex_normals(&self) -> Vec<Vector3> {
        let mut n = vec![Vector3::zeros(); self.vertices.len()];
        for t in 0..self.len() {
            let [a, b, c] = self.corners(t);
            let f = (b - a).cross(&(c - a));
            for &i in &self.triangles[t] {
                n[i as usize] += f;
            }
        }
        for v in &mut n {
            let l = v.norm();
            if l > 0.0 {
                *v /= l;
            }
        }
        n
    }

    /// Builds a validated mesh from raw polygons: triangulates polygons, checks finite
    /// coordinates and indices, applies units/scale/transform, merges coincident vertices,
    /// removes degenerate, duplicate and unreferenced elements, orients the triangles
    /// consistently and outward, and refuses open or non-manifold surfaces.
    pub fn from_raw(
        raw: &RawMesh,
        opts: &MeshLoadOptions,
    ) -> Result<(TriMesh, RepairReport), MeshError> {
        let mut report = RepairReport::default();
        for (i, v) in raw.vertices.iter().enumerate() {
            if !v.iter().all(|c| c.is_finite()) {
                return Err(MeshError::NonFinite { vertex: i });
            }
        }
        let n = raw.vertices.len();
        let mut tris: Vec<[u32; 3]> = Vec::with_capacity(raw.polygons.len());
        for (pi, p) in raw.polygons.iter().enumerate() {
            for &i in p {
                if i as usize >= n {
                    return Err(MeshError::BadIndex {
                        triangle: pi,
                        index: i,
                        n_vertices: n,
                    });
                }
            }
            if p.len() < 3 {
                report.degenerate_triangles_removed += 1;
                continue;
            }
            if p.len() > 3 {
                report.polygons_triangulated += 1;
            }
            for k in 1..p.len() - 1 {
                tris.push([p[0] as u32, p[k] as u32, p[k + 1] as u32]);
            }
        }
        if tris.is_empty() {
            return Err(MeshError::Empty);
        }
        // Units.
        let (lo, hi) = bbox_of(
            raw.vertices
                .iter()
                .map(|v| Vector3::new(v[0], v[1], v[2]))
                .collect::<Vec<_>>()
                .iter(),
        );
        let diag_file = (hi - lo).norm() * opts.scale;
        let unit_scale = match opts.units {
            MeshUnits::Metres => 1.0,
            MeshUnits::Centimetres => 0.01,
            MeshUnits::Millimetres => 0.001,
            MeshUnits::Auto => {
                let (u, s) = if diag_file > 30.0 {
                    (MeshUnits::Millimetres, 0.001)
                } else if diag_file > 5.0 {
                    (MeshUnits::Centimetres, 0.01)
                } else {
                    (MeshUnits::Metres, 1.0)
                };
                report.units_guessed = Some(u);
                s
            }
        };
        let scale = unit_scale * opts.scale;
        report.scale_applied = scale;
        let diag = diag_file * unit_scale;
        if !(0.05..=5.0).contains(&diag) {
            return Err(MeshError::WrongUnits {
                diagonal: diag,
                units: opts.units,
            });
        }
        let rot = nalgebra::Rotation3::from_euler_angles(
            opts.rotation_xyz[0],
            opts.rotation_xyz[1],
            opts.rotation_xyz[2],
        );
        let tr = Vector3::from(opts.translation);
        let verts: Vec<Vector3> = raw
            .vertices
            .iter()
            .map(|v| rot * (Vector3::new(v[0], v[1], v[2]) * scale) + tr)
            .collect();
        // Weld coincident vertices (grid hashing with the tolerance as cell size).
        let tol = opts.weld_tolerance.max(1e-12);
        let mut remap = vec![0u32; verts.len()];
        let mut cells: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
        let mut welded: Vec<Vector3> = Vec::new();
        for (i, v) in verts.iter().enumerate() {
            let key = [
                (v.x / tol).floor() as i64,
                (v.y / tol).floor() as i64,
                (v.z / tol).floor() as i64,
            ];
            let mut found = None;
            'search: for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        if let Some(list) = cells.get(&[key[0] + dx, key[1] + dy, key[2] + dz]) {
                            for &j in list {
                                if (welded[j as usize] - v).norm() <= tol {
                                    found = Some(j);
                                    break 'search;
                                }
                            }
                        }
                    }
                }
            }
            remap[i] = match found {
                Some(j) => j,
                None => {
                    welded.push(*v);
                    let j = (welded.len() - 1) as u32;
                    cells.entry(key).or_default().push(j);
                    j
                }
            };
        }
        // Merged = vertices that collapsed onto another one and were referenced.
        let distinct_before = verts.len();
        // Degenerate and duplicate triangles.
        let mut seen = HashMap::new();
        let mut clean = Vec::with_capacity(tris.len());
        for t in tris {
            let t = [
                remap[t[0] as usize],
                remap[t[1] as usize],
                remap[t[2] as usize],
            ];
            if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                report.degenerate_triangles_removed += 1;
                continue;
            }
            let (a, b, c) = (
                welded[t[0] as usize],
                welded[t[1] as usize],
                welded[t[2] as usize],
            );
            let cr = (b - a).cross(&(c - a)).norm();
            let longest = (b - a).norm().max((c - b).norm()).max((a - c).norm());
            // Zero area relative to the longest edge (a needle or a point).
            if cr <= 1e-9 * longest * longest || cr < 1e-16 {
                report.degenerate_triangles_removed += 1;
                continue;
            }
            let mut key = t;
            key.sort_unstable();
            if seen.insert(key, ()).is_some() {
                report.duplicate_triangles_removed += 1;
                continue;
            }
            clean.push(t);
        }
        if clean.is_empty() {
            return Err(MeshError::Empty);
        }
        // Unreferenced vertices.
        let mut used = vec![u32::MAX; welded.len()];
        let mut out_v = Vec::new();
        for t in &mut clean {
            for i in t.iter_mut() {
                if used[*i as usize] == u32::MAX {
                    used[*i as usize] = out_v.len() as u32;
                    out_v.push(welded[*i as usize]);
                }
                *i = used[*i as usize];
            }
        }
        // Vertices referenced by the raw polygons.
        let mut raw_used = vec![false; distinct_before];
        for p in &raw.polygons {
            for &i in p {
                raw_used[i as usize] = true;
            }
        }
        let raw_referenced = raw_used.iter().filter(|&&u| u).count();
        report.unreferenced_vertices_removed = distinct_before - raw_referenced;
        report.vertices_merged = raw_referenced.saturating_sub(out_v.len());
        let mut mesh = TriMesh {
            vertices: out_v,
            triangles: clean,
        };
        let (reoriented, components, inside_out) = mesh.orient()?;
        report.triangles_reoriented = reoriented;
        report.components = components;
        report.flipped_inside_out = inside_out;
        Ok((mesh, report))
    }

    /// Flips every triangle.
    pub fn flip(&mut self) {
        for t in &mut self.triangles {
            t.swap(1, 2);
        }
    }

    /// Checks closedness and manifoldness, then orients each connected component
    /// consistently (breadth-first over shared edges) and outward (positive volume per
    /// component). Returns (triangles flipped relative to the majority, components,
    /// whether some component was inside-out).
    fn orient(&mut self) -> Result<(usize, usize, bool), MeshError> {
        let mut edges: HashMap<(u32, u32), Vec<u32>> = HashMap::new();
        for (ti, t) in self.triangles.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                edges
                    .entry((a.min(b), a.max(b)))
                    .or_default()
                    .push(ti as u32);
            }
        }
        let boundary = edges.values().filter(|v| v.len() == 1).count();
        let non_manifold = edges.values().filter(|v| v.len() > 2).count();
        if non_manifold > 0 {
            return Err(MeshError::NonManifold {
                edges: non_manifold,
            });
        }
        if boundary > 0 {
            return Err(MeshError::NotClosed {
                boundary_edges: boundary,
            });
        }
        let nt = self.triangles.len();
        let mut state = vec![0u8; nt]; // 0 unvisited, 1 keep, 2 flip
        let mut components = 0;
        let mut flipped_total = 0;
        let mut inside_out = false;
        for seed in 0..nt {
            if state[seed] != 0 {
                continue;
            }
            components += 1;
            let mut comp = vec![seed];
            state[seed] = 1;
            let mut queue = VecDeque::from([seed]);
            while let Some(ti) = queue.pop_front() {
                let t = self.oriented(ti, state[ti]);
                for k in 0..3 {
                    let (a, b) = (t[k], t[(k + 1) % 3]);
                    for &nj in &edges[&(a.min(b), a.max(b))] {
                        let nj = nj as usize;
                        if nj == ti {
                            continue;
                        }
                        // The neighbour must traverse the edge as b -> a.
                        let u = self.triangles[nj];
                        let same_dir = (0..3).any(|m| u[m] == a && u[(m + 1) % 3] == b);
                        let want = if same_dir { 2 } else { 1 };
                        if state[nj] == 0 {
                            state[nj] = want;
                            comp.push(nj);
                            queue.push_back(nj);
                        } else if state[nj] != want {
                            return Err(MeshError::NonOrientable);
                        }
                    }
                }
            }
            let flips = comp.iter().filter(|&&i| state[i] == 2).count();
            // Report the minority as "reoriented".
            flipped_total += flips.min(comp.len() - flips);
            for &i in &comp {
                if state[i] == 2 {
                    self.triangles[i].swap(1, 2);
                }
            }
            // Outward per component.
            let vol: f64 = comp
                .iter()
                .map(|&i| {
                    let [a, b, c] = self.corners(i);
                    a.dot(&b.cross(&c))
                })
                .sum();
            if vol < 0.0 {
                inside_out = true;
                for &i in &comp {
                    self.triangles[i].swap(1, 2);
                }
            }
        }
        Ok((flipped_total, components, inside_out))
    }

    fn oriented(&self, ti: usize, state: u8) -> [u32; 3] {
        let t = self.triangles[ti];
        if state == 2 { [t[0], t[2], t[1]] } else { t }
    }
}
