//! Reading mesh files (PLY, STL, OBJ) into a [`RawMesh`] and writing PLY.

use super::{MeshError, MeshLoadOptions, RawMesh, RepairReport, TriMesh};
use std::io::BufRead;
use std::path::Path;

impl TriMesh {
    /// Writes an ASCII PLY, optionally with per-vertex RGB colours.
    pub fn write_ply(
        &self,
        w: &mut impl std::io::Write,
        colours: Option<&[[u8; 3]]>,
    ) -> std::io::Result<()> {
        writeln!(w, "ply\nformat ascii 1.0\ncomment ctbot collision crate")?;
        writeln!(w, "element vertex {}", self.vertices.len())?;
        writeln!(w, "property float x\nproperty float y\nproperty float z")?;
        if colours.is_some() {
            writeln!(
                w,
                "property uchar red\nproperty uchar green\nproperty uchar blue"
            )?;
        }
        writeln!(
            w,
            "element face {}\nproperty list uchar int vertex_indices\nend_header",
            self.triangles.len()
        )?;
        for (i, v) in self.vertices.iter().enumerate() {
            match colours {
                Some(c) => writeln!(
                    w,
                    "{} {} {} {} {} {}",
                    v.x as f32, v.y as f32, v.z as f32, c[i][0], c[i][1], c[i][2]
                )?,
                None => writeln!(w, "{} {} {}", v.x as f32, v.y as f32, v.z as f32)?,
            }
        }
        for t in &self.triangles {
            writeln!(w, "3 {} {} {}", t[0], t[1], t[2])?;
        }
        Ok(())
    }
}

/// Loads and validates a mesh file (.ply, .stl, .obj; case-insensitive extension).
pub fn load_mesh(
    path: &Path,
    opts: &MeshLoadOptions,
) -> Result<(TriMesh, RepairReport), MeshError> {
    let raw = read_raw(path)?;
    TriMesh::from_raw(&raw, opts)
}

/// Reads the polygons of a mesh file without validating them.
pub fn read_raw(path: &Path) -> Result<RawMesh, MeshError> {
    let p = path.display().to_string();
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    let io = |source| MeshError::Io {
        path: p.clone(),
        source,
    };
    match ext.as_str() {
        "stl" => {
            let mut f = std::fs::File::open(path).map_err(io)?;
            let m = stl_io::read_stl(&mut f).map_err(|e| MeshError::Parse {
                path: p.clone(),
                message: e.to_string(),
            })?;
            Ok(RawMesh {
                vertices: m
                    .vertices
                    .iter()
                    .map(|v| [v[0] as f64, v[1] as f64, v[2] as f64])
                    .collect(),
                polygons: m
                    .faces
                    .iter()
                    .map(|f| f.vertices.iter().map(|&i| i as u64).collect())
                    .collect(),
            })
        }
        "obj" => {
            let opts = tobj::LoadOptions {
                triangulate: false,
                single_index: false,
                ..Default::default()
            };
            let (models, _) = tobj::load_obj(path, &opts).map_err(|e| MeshError::Parse {
                path: p.clone(),
                message: e.to_string(),
            })?;
            let mut raw = RawMesh::default();
            for m in models {
                let off = raw.vertices.len() as u64;
                let pos = &m.mesh.positions;
                for c in pos.chunks_exact(3) {
                    raw.vertices.push([c[0] as f64, c[1] as f64, c[2] as f64]);
                }
                let idx = &m.mesh.indices;
                if m.mesh.face_arities.is_empty() {
                    for t in idx.chunks_exact(3) {
                        raw.polygons
                            .push(t.iter().map(|&i| i as u64 + off).collect());
                    }
                } else {
                    let mut k = 0usize;
                    for &a in &m.mesh.face_arities {
                        let a = a as usize;
                        raw.polygons
                            .push(idx[k..k + a].iter().map(|&i| i as u64 + off).collect());
                        k += a;
                    }
                }
            }
            Ok(raw)
        }
        "ply" => {
            let f = std::fs::File::open(path).map_err(io)?;
            read_ply(std::io::BufReader::new(f))
                .map_err(|message| MeshError::Parse { path: p, message })
        }
        _ => Err(MeshError::UnknownFormat(p)),
    }
}

#[derive(Clone, Copy, PartialEq)]
enum PlyFormat {
    Ascii,
    Le,
    Be,
}

#[derive(Clone, Copy)]
enum PlyType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl PlyType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }
}

enum PlyProp {
    Scalar(String, PlyType),
    List(String, PlyType, PlyType),
}

struct PlyElement {
    name: String,
    count: usize,
    props: Vec<PlyProp>,
}

/// Minimal PLY reader: `vertex` x/y/z and `face` vertex_indices (or vertex_index); other
/// elements and properties are skipped. ASCII and binary (both endiannesses).
pub fn read_ply(mut r: impl BufRead) -> Result<RawMesh, String> {
    let mut line = String::new();
    let next_line = |r: &mut dyn BufRead, line: &mut String| -> Result<(), String> {
        line.clear();
        let n = r.read_line(line).map_err(|e| e.to_string())?;
        if n == 0 {
            return Err("unexpected end of header".into());
        }
        Ok(())
    };
    next_line(&mut r, &mut line)?;
    if line.trim() != "ply" {
        return Err("missing 'ply' magic".into());
    }
    let mut format = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    loop {
        next_line(&mut r, &mut line)?;
        let toks: Vec<&str> = line.split_whitespace().collect();
        match toks.first().copied() {
            Some("format") => {
                format = Some(match toks.get(1).copied() {
                    Some("ascii") => PlyFormat::Ascii,
                    Some("binary_little_endian") => PlyFormat::Le,
                    Some("binary_big_endian") => PlyFormat::Be,
                    other => return Err(format!("unknown PLY format {other:?}")),
                })
            }
            Some("element") => {
                let name = toks.get(1).ok_or("element without name")?.to_string();
                let count = toks
                    .get(2)
                    .and_then(|c| c.parse().ok())
                    .ok_or("element without count")?;
                elements.push(PlyElement {
                    name,
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or("property before element")?;
                if toks.get(1) == Some(&"list") {
                    let ct = toks
                        .get(2)
                        .and_then(|t| PlyType::parse(t))
                        .ok_or("bad list count type")?;
                    let it = toks
                        .get(3)
                        .and_then(|t| PlyType::parse(t))
                        .ok_or("bad list item type")?;
                    el.props.push(PlyProp::List(
                        toks.get(4).unwrap_or(&"").to_string(),
                        ct,
                        it,
                    ));
                } else {
                    let t = toks
                        .get(1)
                        .and_then(|t| PlyType::parse(t))
                        .ok_or("bad property type")?;
                    el.props
                        .push(PlyProp::Scalar(toks.get(2).unwrap_or(&"").to_string(), t));
                }
            }
            Some("end_header") => break,
            Some("comment") | Some("obj_info") | None => {}
            Some(other) => return Err(format!("unknown header line '{other}'")),
        }
    }
    let format = format.ok_or("missing format line")?;
    let mut raw = RawMesh::default();
    let mut ascii_tokens: Vec<String> = Vec::new();
    let mut ascii_pos = 0usize;
    if format == PlyFormat::Ascii {
        let mut rest = String::new();
        r.read_to_string(&mut rest).map_err(|e| e.to_string())?;
        ascii_tokens = rest.split_whitespace().map(str::to_string).collect();
    }
    let mut read_value = |r: &mut dyn BufRead, t: PlyType| -> Result<f64, String> {
        match format {
            PlyFormat::Ascii => {
                let tok = ascii_tokens
                    .get(ascii_pos)
                    .ok_or("unexpected end of PLY data")?;
                ascii_pos += 1;
                tok.parse::<f64>()
                    .map_err(|_| format!("bad number '{tok}'"))
            }
            _ => {
                let mut b = [0u8; 8];
                let n = t.size();
                r.read_exact(&mut b[..n])
                    .map_err(|_| "unexpected end of PLY data".to_string())?;
                if format == PlyFormat::Be {
                    b[..n].reverse();
                }
                Ok(match t {
                    PlyType::I8 => b[0] as i8 as f64,
                    PlyType::U8 => b[0] as f64,
                    PlyType::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                    PlyType::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                    PlyType::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    PlyType::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    PlyType::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    PlyType::F64 => f64::from_le_bytes(b),
                })
            }
        }
    };
    for el in &elements {
        for _ in 0..el.count {
            let mut xyz = [f64::NAN; 3];
            for p in &el.props {
                match p {
                    PlyProp::Scalar(name, t) => {
                        let v = read_value(&mut r, *t)?;
                        if el.name == "vertex" {
                            match name.as_str() {
                                "x" => xyz[0] = v,
                                "y" => xyz[1] = v,
                                "z" => xyz[2] = v,
                                _ => {}
                            }
                        }
                    }
                    PlyProp::List(name, ct, it) => {
                        let n = read_value(&mut r, *ct)?;
                        if !(0.0..=1e6).contains(&n) {
                            return Err(format!("bad list length {n}"));
                        }
                        let mut list = Vec::with_capacity(n as usize);
                        for _ in 0..n as usize {
                            list.push(read_value(&mut r, *it)?);
                        }
                        if el.name == "face" && (name == "vertex_indices" || name == "vertex_index")
                        {
                            if list.iter().any(|&i| i < 0.0 || i.fract() != 0.0) {
                                return Err("negative or fractional vertex index".into());
                            }
                            raw.polygons.push(list.iter().map(|&i| i as u64).collect());
                        }
                    }
                }
            }
            if el.name == "vertex" {
                raw.vertices.push(xyz);
            }
        }
    }
    Ok(raw)
}
