//! NRRD volumes (`.nrrd` with attached data, `.nhdr` with a detached `data file`):
//! 3D scalar, encodings raw, gzip and ascii, any endianness, the integer and floating
//! types. Geometry from `space` (LPS or RAS, converted to LPS), `space directions` and
//! `space origin`, or from `spacings` alone (axis-aligned, origin 0).
//!
//! [`read_nrrd_layers`] also reads 4D files whose first axis is a list (space direction
//! `none`), as 3D Slicer writes segmentations with overlapping segments (one layer per
//! slice of that axis), and keeps the header's `key:=value` pairs (Slicer's
//! `Segment<N>_Name` and friends).

use super::{ImportError, io_err};
use crate::volume::{Grid, Volume};
use flate2::read::GzDecoder;
use nalgebra::{Matrix3, Vector3};
use std::io::{Read, Write};
use std::path::Path;

fn parse_vec(s: &str) -> Option<Vector3<f64>> {
    let t = s.trim().strip_prefix('(')?.strip_suffix(')')?;
    let v: Vec<f64> = t
        .split(',')
        .map(|x| x.trim().parse().ok())
        .collect::<Option<_>>()?;
    (v.len() == 3 && v.iter().all(|x| x.is_finite())).then(|| Vector3::new(v[0], v[1], v[2]))
}

/// An NRRD file: its layers (one for a 3D file) and its `key:=value` pairs.
#[derive(Clone, Debug)]
pub struct NrrdFile {
    /// The 3D volumes: one, or one per entry of a 4D file's list axis.
    pub layers: Vec<Volume>,
    /// The header's `key:=value` pairs, keys as written.
    pub key_values: std::collections::BTreeMap<String, String>,
}

/// Reads an NRRD volume (values as stored, e.g. HU or label ids); a 4D file is refused.
pub fn read_nrrd(path: &Path) -> Result<Volume, ImportError> {
    let mut f = read_nrrd_layers(path)?;
    if f.layers.len() != 1 {
        return Err(ImportError::Format {
            path: path.to_path_buf(),
            message: format!(
                "NRRD: {} layers (a 4D file): a 3D scalar volume is expected",
                f.layers.len()
            ),
        });
    }
    Ok(f.layers.remove(0))
}

/// Reads an NRRD file with its layers and key/value pairs (see the module documentation).
pub fn read_nrrd_layers(path: &Path) -> Result<NrrdFile, ImportError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let bad = |m: String| ImportError::Format {
        path: path.to_path_buf(),
        message: format!("NRRD: {m}"),
    };
    if !bytes.starts_with(b"NRRD000") {
        return Err(bad("no NRRD000x magic line".into()));
    }
    // The header ends at the first empty line.
    let mut fields = std::collections::HashMap::new();
    let mut key_values = std::collections::BTreeMap::new();
    let mut pos = 0usize;
    let mut header_done = false;
    let mut first = true;
    while pos < bytes.len() {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|e| pos + e)
            .unwrap_or(bytes.len());
        let line = String::from_utf8_lossy(&bytes[pos..end])
            .trim_end_matches('\r')
            .to_string();
        pos = end + 1;
        if first {
            first = false;
            continue;
        }
        if line.is_empty() {
            header_done = true;
            break;
        }
        if line.starts_with('#') {
            continue;
        }
        if let Some((k, v)) = line.split_once(":=") {
            key_values.insert(k.trim().to_string(), v.trim().to_string());
        } else if let Some((k, v)) = line.split_once(": ") {
            fields.insert(k.trim().to_ascii_lowercase(), v.trim().to_string());
        } else {
            return Err(bad(format!("malformed header line {line:?}")));
        }
    }
    let get = |k: &str| fields.get(k).map(String::as_str);
    let dim: usize = get("dimension")
        .and_then(|d| d.parse().ok())
        .ok_or_else(|| bad("no dimension".into()))?;
    if dim != 3 && dim != 4 {
        return Err(bad(format!(
            "dimension {dim}: a 3D scalar volume (or a 4D list of them) is expected"
        )));
    }
    let all_sizes: Vec<usize> = get("sizes")
        .ok_or_else(|| bad("no sizes".into()))?
        .split_whitespace()
        .map(|s| s.parse().ok())
        .collect::<Option<_>>()
        .filter(|v: &Vec<usize>| v.len() == dim && !v.contains(&0))
        .ok_or_else(|| bad(format!("sizes must be {dim} positive integers")))?;
    // A 4D file: the first axis is the list of layers (space direction "none").
    let (n_layers, sizes) = if dim == 4 {
        (all_sizes[0], all_sizes[1..].to_vec())
    } else {
        (1, all_sizes)
    };
    let ty = get("type")
        .ok_or_else(|| bad("no type".into()))?
        .to_ascii_lowercase();
    let (width, kind) = match ty.as_str() {
        "signed char" | "int8" | "int8_t" | "char" => (1, 'i'),
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => (1, 'u'),
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
            (2, 'i')
        }
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => (2, 'u'),
        "int" | "signed int" | "int32" | "int32_t" => (4, 'i'),
        "uint" | "unsigned int" | "uint32" | "uint32_t" => (4, 'u'),
        "float" => (4, 'f'),
        "double" => (8, 'f'),
        other => return Err(bad(format!("type {other:?} is not supported"))),
    };
    let big = get("endian") == Some("big");
    let space = get("space").map(|s| s.to_ascii_lowercase());
    let flip = match space.as_deref() {
        None | Some("left-posterior-superior") | Some("lps") => false,
        Some("right-anterior-superior") | Some("ras") => true,
        Some(s) => return Err(bad(format!("space {s:?}: only LPS and RAS are supported"))),
    };
    let conv = |v: Vector3<f64>| {
        if flip {
            Vector3::new(-v.x, -v.y, v.z)
        } else {
            v
        }
    };
    let (spacing, direction) = if let Some(d) = get("space directions") {
        let d = if dim == 4 {
            d.trim()
                .strip_prefix("none")
                .ok_or_else(|| {
                    bad(format!(
                        "space directions {d:?}: a 4D file's first axis must be \"none\" (a list of layers)"
                    ))
                })?
                .trim()
        } else {
            d
        };
        let parts: Vec<&str> = d
            .split(')')
            .filter(|s| !s.trim().is_empty())
            .map(str::trim)
            .collect();
        let vs: Vec<Vector3<f64>> = parts
            .iter()
            .map(|p| parse_vec(&format!("{p})")))
            .collect::<Option<_>>()
            .filter(|v: &Vec<_>| v.len() == 3)
            .ok_or_else(|| bad(format!("space directions {d:?} are not three vectors")))?;
        let sp = [vs[0].norm(), vs[1].norm(), vs[2].norm()];
        if sp.iter().any(|s| s.is_nan() || *s <= 0.0) {
            return Err(bad("a space direction is zero".into()));
        }
        let cols: Vec<Vector3<f64>> = (0..3).map(|a| conv(vs[a] / sp[a])).collect();
        (sp, Matrix3::from_columns(&cols))
    } else {
        let sp: Vec<f64> = get("spacings")
            .map(|s| {
                s.split_whitespace()
                    .map(|x| x.parse().ok())
                    .collect::<Option<Vec<f64>>>()
            })
            .unwrap_or(Some(vec![1.0; 3]))
            .filter(|v| v.len() == 3)
            .ok_or_else(|| bad("spacings must be three numbers".into()))?;
        ([sp[0], sp[1], sp[2]], Matrix3::identity())
    };
    let origin = match get("space origin") {
        Some(o) => conv(parse_vec(o).ok_or_else(|| bad(format!("space origin {o:?}")))?),
        None => Vector3::zeros(),
    };
    let grid = Grid {
        dims: [sizes[0], sizes[1], sizes[2]],
        spacing,
        origin,
        direction,
    };
    grid.validate().map_err(bad)?;
    let raw = match get("data file").or(get("datafile")) {
        Some(f) => {
            let p = path.parent().unwrap_or(Path::new(".")).join(f);
            std::fs::read(&p).map_err(io_err(&p))?
        }
        None if header_done => bytes[pos.min(bytes.len())..].to_vec(),
        None => return Err(bad("no data after the header".into())),
    };
    let n = grid.len() * n_layers;
    let enc = get("encoding").unwrap_or("raw").to_ascii_lowercase();
    let data: Vec<f32> = match enc.as_str() {
        "raw" | "gzip" | "gz" => {
            let body = if enc == "raw" {
                raw
            } else {
                let mut out = Vec::with_capacity(n * width);
                GzDecoder::new(&raw[..])
                    .read_to_end(&mut out)
                    .map_err(|e| bad(format!("gzip: {e}")))?;
                out
            };
            if body.len() < n * width {
                return Err(bad(format!(
                    "{} data bytes, {} expected",
                    body.len(),
                    n * width
                )));
            }
            let body = &body[body.len() - n * width..];
            body.chunks_exact(width)
                .map(|c| decode(c, width, kind, big))
                .collect()
        }
        "ascii" | "text" | "txt" => {
            let t = String::from_utf8_lossy(&raw);
            let v: Vec<f32> = t
                .split_whitespace()
                .map(|x| x.parse::<f64>().ok().map(|v| v as f32))
                .collect::<Option<_>>()
                .ok_or_else(|| bad("non-numeric ascii data".into()))?;
            if v.len() != n {
                return Err(bad(format!("{} values, {n} expected", v.len())));
            }
            v
        }
        other => return Err(bad(format!("encoding {other:?} is not supported"))),
    };
    let layers = if n_layers == 1 {
        vec![Volume { grid, data }]
    } else {
        // The list axis is the fastest: layer l of voxel v is data[v * n_layers + l].
        (0..n_layers)
            .map(|l| Volume {
                grid: grid.clone(),
                data: data.iter().skip(l).step_by(n_layers).copied().collect(),
            })
            .collect()
    };
    Ok(NrrdFile { layers, key_values })
}

fn decode(c: &[u8], width: usize, kind: char, big: bool) -> f32 {
    let mut b = [0u8; 8];
    b[..width].copy_from_slice(c);
    if big {
        b[..width].reverse();
    }
    match (width, kind) {
        (1, 'i') => b[0] as i8 as f32,
        (1, _) => b[0] as f32,
        (2, 'i') => i16::from_le_bytes([b[0], b[1]]) as f32,
        (2, _) => u16::from_le_bytes([b[0], b[1]]) as f32,
        (4, 'i') => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        (4, 'u') => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        (4, _) => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        _ => f64::from_le_bytes(b) as f32,
    }
}

/// Writes `vol` as an attached NRRD (type float, little endian, space
/// left-posterior-superior), gzip-compressed when `gzip`.
pub fn write_nrrd(vol: &Volume, path: &Path, gzip: bool) -> Result<(), ImportError> {
    let g = &vol.grid;
    let dir = |a: usize| {
        let v = g.direction.column(a) * g.spacing[a];
        format!("({:.9},{:.9},{:.9})", v[0], v[1], v[2])
    };
    let header = format!(
        "NRRD0004\n# written by the ctbot imaging crate\ntype: float\ndimension: 3\nspace: left-posterior-superior\nsizes: {} {} {}\nspace directions: {} {} {}\nkinds: domain domain domain\nendian: little\nencoding: {}\nspace origin: ({:.9},{:.9},{:.9})\n\n",
        g.dims[0],
        g.dims[1],
        g.dims[2],
        dir(0),
        dir(1),
        dir(2),
        if gzip { "gzip" } else { "raw" },
        g.origin.x,
        g.origin.y,
        g.origin.z
    );
    let mut body = Vec::with_capacity(vol.data.len() * 4);
    for v in &vol.data {
        body.extend_from_slice(&v.to_le_bytes());
    }
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).map_err(io_err(path))?);
    f.write_all(header.as_bytes()).map_err(io_err(path))?;
    if gzip {
        let mut z = flate2::write::GzEncoder::new(f, flate2::Compression::fast());
        z.write_all(&body).map_err(io_err(path))?;
        z.finish()
            .map_err(io_err(path))?
            .flush()
            .map_err(io_err(path))?;
    } else {
        f.write_all(&body).map_err(io_err(path))?;
        f.flush().map_err(io_err(path))?;
    }
    Ok(())
}
