//! Structures from files: label maps (`.nrrd`, `.nii`), DICOM SEG (binary and
//! fractional), DICOM RTSTRUCT and 3D Slicer segmentations (`.seg.nrrd`), as organs at
//! risk or as the target, mapped onto the CT's grid by physical extent.
//!
//! A structure is named `FILE[:NAME]` ([`StructureSpec`]): NAME is the SEG's
//! SegmentLabel, the RTSTRUCT's ROIName, the Slicer segment's name (`Segment<N>_Name`)
//! or, for a plain label map, the label number. Segments are found by name, never by
//! position; without NAME every segment of the file is taken. A SEG or RTSTRUCT must be
//! on the CT's FrameOfReferenceUID (when the CT is a DICOM series); otherwise it is
//! refused, with both UIDs in the message.
//!
//! **Mapping by physical extent.** Every source is first an occupancy on its own grid
//! (0..=255: binary segments and label maps 0 or 255, a fractional SEG 255 where its
//! fraction is at least 0.5 (a voxel mostly inside); an RTSTRUCT is drawn on the CT
//! grid directly: a voxel is inside where its centre is inside the contours, over the
//! slab of each contour plane). The CT voxel's *coverage* is the occupancy averaged over the
//! CT voxel's box: for grids with the same axes (up to order and sign, the usual case)
//! exactly, from the 1D overlaps of the boxes along each axis; otherwise from 4 x 4 x 4
//! point samples. The organ-at-risk mask is every CT voxel with coverage above 10^-3 (a
//! voxel the structure touches counts; a box that only shares a face does not), and a
//! target is the coverage-weighted centroid. Both change continuously with the grids'
//! positions: no rounding decides on which side of a boundary a voxel falls. When the
//! source grid is coarser than the CT's along an axis, [`Loaded::notes`] says so: the
//! structure's edges are known no better than its grid.

use crate::io::dicom::{floats, text};
use crate::io::nrrd::read_nrrd_layers;
use crate::io::{ImportError, load_labels};
use crate::volume::{Grid, Mask, Volume};
use dicom_core::Tag;
use dicom_dictionary_std::tags;
use dicom_object::{InMemDicomObject, OpenFileOptions};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A structure in a file: `FILE` or `FILE:NAME`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StructureSpec {
    /// The file.
    pub path: PathBuf,
    /// The segment's name (SEG SegmentLabel, RTSTRUCT ROIName, Slicer segment name) or,
    /// for a label map, its number; `None`: every segment.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segment: Option<String>,
}

impl std::str::FromStr for StructureSpec {
    type Err = String;

    /// `FILE` when the whole string names an existing file, else `FILE:NAME` split at
    /// the last colon.
    fn from_str(s: &str) -> Result<Self, String> {
        if s.is_empty() {
            return Err("an empty structure name: give FILE or FILE:NAME".into());
        }
        if Path::new(s).exists() {
            return Ok(Self {
                path: s.into(),
                segment: None,
            });
        }
        match s.rsplit_once(':') {
            Some((p, n)) if !p.is_empty() && !n.is_empty() && !n.contains('/') => Ok(Self {
                path: p.into(),
                segment: Some(n.to_string()),
            }),
            _ => Ok(Self {
                path: s.into(),
                segment: None,
            }),
        }
    }
}

impl std::fmt::Display for StructureSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.segment {
            Some(n) => write!(f, "{}:{n}", self.path.display()),
            None => write!(f, "{}", self.path.display()),
        }
    }
}

/// Why a structure could not be loaded. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    /// The file could not be read as a volume.
    #[error(transparent)]
    Import(#[from] ImportError),
    /// No segment of that name.
    #[error("{path}: no segment named {asked:?}; the file has: {available}")]
    UnknownSegment {
        /// The file.
        path: PathBuf,
        /// The name asked for.
        asked: String,
        /// The names the file has.
        available: String,
    },
    /// A SEG or RTSTRUCT on another frame of reference than the CT.
    #[error(
        "{path}: frame of reference {file} is not the CT's ({ct}): the segmentation was made on another scan (or another registration of it); export it on this CT"
    )]
    FrameOfReference {
        /// The file.
        path: PathBuf,
        /// Its FrameOfReferenceUID.
        file: String,
        /// The CT's.
        ct: String,
    },
    /// A segment without a voxel inside the CT.
    #[error("{path}: segment {name:?} has no voxel inside the CT")]
    Empty {
        /// The file.
        path: PathBuf,
        /// The segment.
        name: String,
    },
    /// Several segments where one is needed (a target).
    #[error("{path}: {count} segments ({names}); name the target's, e.g. {path}:NAME")]
    Ambiguous {
        /// The file.
        path: PathBuf,
        /// How many.
        count: usize,
        /// Their names.
        names: String,
    },
    /// Malformed content.
    #[error("{path}: {message}")]
    Malformed {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// One structure on the CT grid.
#[derive(Clone, Debug)]
pub struct Loaded {
    /// Its name in the file (a label map's: the label number).
    pub name: String,
    /// The CT voxels it touches (coverage above 10^-3).
    pub mask: Mask,
    /// Coverage-weighted centroid (LPS mm).
    pub centroid: Vector3<f64>,
    /// Occupied volume (ml, the sum of coverages).
    pub volume_ml: f64,
    /// What the user should know (e.g. a grid coarser than the CT's).
    pub notes: Vec<String>,
}

/// An occupancy on the source's own grid (255 = fully inside).
struct Occupancy {
    grid: Grid,
    data: Vec<u8>,
}

/// A segment as read, before it meets the CT grid.
enum Source {
    Grid(Occupancy),
    /// Closed planar contours (LPS mm) of an RTSTRUCT ROI.
    Contours(Vec<Vec<Vector3<f64>>>),
}

fn malformed(path: &Path, m: impl Into<String>) -> LabelError {
    LabelError::Malformed {
        path: path.to_path_buf(),
        message: m.into(),
    }
}

/// Loads the structures `spec` names onto `ct` (`ct_frame`: the CT's
/// FrameOfReferenceUID, `None` when it has none).
pub fn load_structures(
    spec: &StructureSpec,
    ct: &Grid,
    ct_frame: Option<&str>,
) -> Result<Vec<Loaded>, LabelError> {
    let path = &spec.path;
    if !path.exists() {
        return Err(ImportError::Io {
            path: path.clone(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        }
        .into());
    }
    let segments = read_segments(path, ct_frame)?;
    let names: Vec<&str> = segments.iter().map(|(n, _)| n.as_str()).collect();
    let chosen: Vec<&(String, Source)> = match &spec.segment {
        Some(asked) => {
            let hit: Vec<_> = segments.iter().filter(|(n, _)| n == asked).collect();
            if hit.is_empty() {
                return Err(LabelError::UnknownSegment {
                    path: path.clone(),
                    asked: asked.clone(),
                    available: names.join(", "),
                });
            }
            hit
        }
        None => segments.iter().collect(),
    };
    chosen
        .into_par_iter()
        .map(|(name, src)| {
            let (cov, notes) = match src {
                Source::Grid(o) => (coverage(o, ct), coarser_notes(&o.grid, ct)),
                Source::Contours(c) => contour_coverage(c, ct, path)?,
            };
            let voxel_ml = ct.spacing.iter().product::<f64>() * 1e-3;
            let mut sum = 0.0;
            let mut c = Vector3::zeros();
            let mut data = vec![0u8; ct.len()];
            for (idx, &w) in cov.iter().enumerate() {
                if w > 1e-3 {
                    data[idx] = 1;
                    let [i, j, k] = ct.ijk(idx);
                    c += Vector3::new(i as f64, j as f64, k as f64) * w as f64;
                    sum += w as f64;
                }
            }
            if sum == 0.0 {
                return Err(LabelError::Empty {
                    path: path.clone(),
                    name: name.clone(),
                });
            }
            Ok(Loaded {
                name: name.clone(),
                mask: Mask {
                    grid: ct.clone(),
                    data,
                },
                centroid: ct.to_lps(&(c / sum)),
                volume_ml: sum * voxel_ml,
                notes,
            })
        })
        .collect()
}

/// The target a structure names: the coverage-weighted centroid of its one segment (a
/// file of several segments needs NAME).
pub fn target_point(
    spec: &StructureSpec,
    ct: &Grid,
    ct_frame: Option<&str>,
) -> Result<Loaded, LabelError> {
    let mut v = load_structures(spec, ct, ct_frame)?;
    if v.len() > 1 {
        return Err(LabelError::Ambiguous {
            path: spec.path.clone(),
            count: v.len(),
            names: v
                .iter()
                .map(|l| l.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        });
    }
    Ok(v.remove(0))
}

/// The file's segments by name, in file order.
fn read_segments(path: &Path, ct_frame: Option<&str>) -> Result<Vec<(String, Source)>, LabelError> {
    let lower = path.to_string_lossy().to_ascii_lowercase();
    if lower.ends_with(".nrrd") || lower.ends_with(".nhdr") {
        let f = read_nrrd_layers(path)?;
        if f.key_values.keys().any(|k| k.starts_with("Segment")) {
            return slicer_segments(path, f);
        }
        if f.layers.len() != 1 {
            return Err(malformed(
                path,
                "a 4D NRRD without Slicer segment keys: not a label map",
            ));
        }
        return Ok(label_segments(&f.layers[0]));
    }
    if lower.ends_with(".nii") || lower.ends_with(".nii.gz") {
        return Ok(label_segments(&load_labels(path)?));
    }
    let obj = OpenFileOptions::new()
        .open_file(path)
        .map_err(|e| ImportError::Dicom {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    let obj: &InMemDicomObject = &obj;
    let modality = text(obj, tags::MODALITY).unwrap_or_default();
    match modality.as_str() {
        "SEG" => {
            check_frame(path, text(obj, tags::FRAME_OF_REFERENCE_UID), ct_frame)?;
            seg_segments(path, obj)
        }
        "RTSTRUCT" => rtstruct_segments(path, obj, ct_frame),
        m => Err(malformed(
            path,
            format!(
                "modality {m:?}: expected a DICOM SEG or RTSTRUCT (or a .nrrd, .seg.nrrd, .nii label map)"
            ),
        )),
    }
}

fn check_frame(path: &Path, file: Option<String>, ct: Option<&str>) -> Result<(), LabelError> {
    match (file, ct) {
        (Some(f), Some(c)) if f != c => Err(LabelError::FrameOfReference {
            path: path.to_path_buf(),
            file: f,
            ct: c.to_string(),
        }),
        _ => Ok(()),
    }
}

/// A label map's segments: every non-zero integer value, named by its number.
fn label_segments(v: &Volume) -> Vec<(String, Source)> {
    let mut ids: Vec<i64> = v
        .data
        .par_iter()
        .filter(|x| x.round() != 0.0)
        .map(|x| x.round() as i64)
        .collect::<std::collections::BTreeSet<i64>>()
        .into_iter()
        .collect();
    ids.sort_unstable();
    ids.into_iter()
        .map(|id| {
            let data = v
                .data
                .par_iter()
                .map(|x| if x.round() as i64 == id { 255 } else { 0 })
                .collect();
            (
                id.to_string(),
                Source::Grid(Occupancy {
                    grid: v.grid.clone(),
                    data,
                }),
            )
        })
        .collect()
}

/// A Slicer segmentation's segments: `Segment<N>_Name`, `_LabelValue` (default 1) and
/// `_Layer` (default 0 for a 3D file, N for a 4D one without the key).
fn slicer_segments(
    path: &Path,
    f: crate::io::nrrd::NrrdFile,
) -> Result<Vec<(String, Source)>, LabelError> {
    let mut out = Vec::new();
    for n in 0.. {
        let key = |k: &str| f.key_values.get(&format!("Segment{n}_{k}"));
        let Some(name) = key("Name") else { break };
        let parse = |k: &str, default: usize| -> Result<usize, LabelError> {
            match key(k) {
                None => Ok(default),
                Some(v) => v
                    .trim()
                    .parse()
                    .map_err(|_| malformed(path, format!("Segment{n}_{k} {v:?} is not a number"))),
            }
        };
        let label = parse("LabelValue", 1)?;
        let layer = parse("Layer", if f.layers.len() > 1 { n } else { 0 })?;
        let vol = f.layers.get(layer).ok_or_else(|| {
            malformed(
                path,
                format!(
                    "Segment{n}_Layer {layer}, the file has {} layer(s)",
                    f.layers.len()
                ),
            )
        })?;
        let data = vol
            .data
            .par_iter()
            .map(|x| {
                if x.round() as i64 == label as i64 {
                    255
                } else {
                    0
                }
            })
            .collect();
        out.push((
            name.clone(),
            Source::Grid(Occupancy {
                grid: vol.grid.clone(),
                data,
            }),
        ));
    }
    if out.is_empty() {
        return Err(malformed(path, "Slicer segment keys without Segment0_Name"));
    }
    Ok(out)
}

fn seq(obj: &InMemDicomObject, tag: Tag) -> &[InMemDicomObject] {
    obj.element(tag).ok().and_then(|e| e.items()).unwrap_or(&[])
}

/// The first item of a functional group `group` in the per-frame item, else in the
/// shared groups.
fn group<'a>(
    frame: Option<&'a InMemDicomObject>,
    shared: Option<&'a InMemDicomObject>,
    group: Tag,
) -> Option<&'a InMemDicomObject> {
    frame
        .and_then(|f| seq(f, group).first())
        .or_else(|| shared.and_then(|s| seq(s, group).first()))
}

/// A DICOM SEG's segments (binary or fractional) on the SEG's own grid.
fn seg_segments(path: &Path, obj: &InMemDicomObject) -> Result<Vec<(String, Source)>, LabelError> {
    let uint = |tag: Tag, name: &str| -> Result<usize, LabelError> {
        obj.element(tag)
            .ok()
            .and_then(|e| e.to_int::<i64>().ok())
            .filter(|&v| v > 0)
            .map(|v| v as usize)
            .ok_or_else(|| malformed(path, format!("{name} is missing or malformed")))
    };
    let rows = uint(tags::ROWS, "Rows")?;
    let cols = uint(tags::COLUMNS, "Columns")?;
    let frames = uint(tags::NUMBER_OF_FRAMES, "NumberOfFrames")?;
    let bits = uint(tags::BITS_ALLOCATED, "BitsAllocated")?;
    let kind = text(obj, tags::SEGMENTATION_TYPE).unwrap_or_default();
    let max_frac = match kind.as_str() {
        "BINARY" if bits == 1 => 1.0,
        "FRACTIONAL" if bits == 8 => obj
            .element(tags::MAXIMUM_FRACTIONAL_VALUE)
            .ok()
            .and_then(|e| e.to_int::<i64>().ok())
            .filter(|&v| v > 0)
            .unwrap_or(255) as f64,
        _ => {
            return Err(malformed(
                path,
                format!(
                    "SegmentationType {kind:?} with BitsAllocated {bits}: expected BINARY (1 bit) or FRACTIONAL (8 bits)"
                ),
            ));
        }
    };
    let segments: Vec<(u16, String)> = seq(obj, tags::SEGMENT_SEQUENCE)
        .iter()
        .map(|s| {
            let n = s
                .element(tags::SEGMENT_NUMBER)
                .ok()
                .and_then(|e| e.to_int::<u16>().ok())
                .ok_or_else(|| malformed(path, "a segment without SegmentNumber"))?;
            let label = text(s, tags::SEGMENT_LABEL).unwrap_or(format!("segment {n}"));
            Ok((n, label))
        })
        .collect::<Result<_, LabelError>>()?;
    if segments.is_empty() {
        return Err(malformed(path, "SegmentSequence is empty"));
    }
    let shared = seq(obj, tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE).first();
    let per_frame = seq(obj, tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE);
    if per_frame.len() != frames {
        return Err(malformed(
            path,
            format!(
                "{} per-frame functional groups for {frames} frames",
                per_frame.len()
            ),
        ));
    }
    let pixels = obj
        .element(tags::PIXEL_DATA)
        .ok()
        .and_then(|e| e.to_bytes().ok())
        .ok_or_else(|| malformed(path, "no PixelData"))?;
    let plane = rows * cols;
    let need = if bits == 1 {
        (plane * frames).div_ceil(8)
    } else {
        plane * frames
    };
    if pixels.len() < need {
        return Err(malformed(
            path,
            format!("{} pixel bytes, {need} expected", pixels.len()),
        ));
    }
    // Frame geometry: orientation, spacing, position and segment.
    let mut frame_info = Vec::with_capacity(frames);
    for (f, item) in per_frame.iter().enumerate() {
        let ori = group(Some(item), shared, tags::PLANE_ORIENTATION_SEQUENCE)
            .ok_or_else(|| malformed(path, format!("frame {f}: no PlaneOrientationSequence")))?;
        let iop = floats(
            ori,
            tags::IMAGE_ORIENTATION_PATIENT,
            path,
            "ImageOrientationPatient",
            6,
        )?;
        let pm = group(Some(item), shared, tags::PIXEL_MEASURES_SEQUENCE)
            .ok_or_else(|| malformed(path, format!("frame {f}: no PixelMeasuresSequence")))?;
        let ps = floats(pm, tags::PIXEL_SPACING, path, "PixelSpacing", 2)?;
        let thick = floats(pm, tags::SLICE_THICKNESS, path, "SliceThickness", 1)
            .ok()
            .or_else(|| floats(pm, tags::SPACING_BETWEEN_SLICES, path, "x", 1).ok())
            .map(|v| v[0]);
        let pos = group(Some(item), shared, tags::PLANE_POSITION_SEQUENCE)
            .ok_or_else(|| malformed(path, format!("frame {f}: no PlanePositionSequence")))?;
        let ipp = floats(
            pos,
            tags::IMAGE_POSITION_PATIENT,
            path,
            "ImagePositionPatient",
            3,
        )?;
        let seg = group(Some(item), None, tags::SEGMENT_IDENTIFICATION_SEQUENCE)
            .and_then(|s| s.element(tags::REFERENCED_SEGMENT_NUMBER).ok())
            .and_then(|e| e.to_int::<u16>().ok())
            .ok_or_else(|| malformed(path, format!("frame {f}: no ReferencedSegmentNumber")))?;
        frame_info.push((iop, ps, thick, Vector3::new(ipp[0], ipp[1], ipp[2]), seg));
    }
    let (iop, ps, thick) = (&frame_info[0].0, frame_info[0].1.clone(), frame_info[0].2);
    if frame_info
        .iter()
        .any(|f| (0..6).any(|a| (f.0[a] - iop[a]).abs() > 1e-4))
    {
        return Err(malformed(path, "frames of different orientations"));
    }
    let r = Vector3::new(iop[0], iop[1], iop[2]);
    let c = Vector3::new(iop[3], iop[4], iop[5]);
    let n = r.cross(&c);
    // One grid for every frame: positions along the normal, on a regular spacing.
    let mut along: Vec<f64> = frame_info.iter().map(|f| f.3.dot(&n)).collect();
    along.sort_by(f64::total_cmp);
    along.dedup_by(|a, b| (*a - *b).abs() < 1e-3);
    let dz = along
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::INFINITY, f64::min);
    let dz = if dz.is_finite() {
        dz
    } else {
        thick.unwrap_or(ps[0])
    };
    let z0 = along[0];
    let origin_frame = frame_info
        .iter()
        .min_by(|a, b| a.3.dot(&n).total_cmp(&b.3.dot(&n)))
        .map(|f| f.3)
        .unwrap_or_default();
    let nk = ((along[along.len() - 1] - z0) / dz).round() as usize + 1;
    let grid = Grid {
        dims: [cols, rows, nk],
        spacing: [ps[1], ps[0], dz],
        origin: origin_frame,
        direction: Matrix3::from_columns(&[r, c, n]),
    };
    grid.validate().map_err(|m| malformed(path, m))?;
    let mut occ: Vec<(u16, Vec<u8>)> = segments
        .iter()
        .map(|(s, _)| (*s, vec![0u8; grid.len()]))
        .collect();
    for (f, (_, _, _, ipp, seg)) in frame_info.iter().enumerate() {
        let off = ipp - origin_frame;
        let kf = off.dot(&n) / dz;
        let k = kf.round();
        if (kf - k).abs() > 1e-2 || (off - n * off.dot(&n)).norm() > 1e-2 {
            return Err(malformed(
                path,
                format!("frame {f} is not on the grid of the other frames"),
            ));
        }
        let Some((_, data)) = occ.iter_mut().find(|(s, _)| s == seg) else {
            return Err(malformed(
                path,
                format!("frame {f} refers to segment {seg}, not in SegmentSequence"),
            ));
        };
        let base = k as usize * plane;
        for p in 0..plane {
            let v = if bits == 1 {
                let b = f * plane + p;
                if pixels[b / 8] >> (b % 8) & 1 == 1 {
                    255
                } else {
                    0
                }
            } else if pixels[f * plane + p] as f64 >= 0.5 * max_frac {
                255
            } else {
                0
            };
            data[base + p] = data[base + p].max(v);
        }
    }
    Ok(segments
        .into_iter()
        .zip(occ)
        .map(|((_, name), (_, data))| {
            (
                name,
                Source::Grid(Occupancy {
                    grid: grid.clone(),
                    data,
                }),
            )
        })
        .collect())
}

/// An RTSTRUCT's ROIs: their closed planar contours.
fn rtstruct_segments(
    path: &Path,
    obj: &InMemDicomObject,
    ct_frame: Option<&str>,
) -> Result<Vec<(String, Source)>, LabelError> {
    for f in seq(obj, tags::REFERENCED_FRAME_OF_REFERENCE_SEQUENCE) {
        check_frame(path, text(f, tags::FRAME_OF_REFERENCE_UID), ct_frame)?;
    }
    let mut rois = Vec::new();
    for roi in seq(obj, tags::STRUCTURE_SET_ROI_SEQUENCE) {
        check_frame(
            path,
            text(roi, tags::REFERENCED_FRAME_OF_REFERENCE_UID),
            ct_frame,
        )?;
        let num = roi
            .element(tags::ROI_NUMBER)
            .ok()
            .and_then(|e| e.to_int::<i64>().ok())
            .ok_or_else(|| malformed(path, "an ROI without ROINumber"))?;
        let name = text(roi, tags::ROI_NAME).unwrap_or(format!("ROI {num}"));
        rois.push((num, name));
    }
    let mut out = Vec::new();
    for (num, name) in rois {
        let mut contours = Vec::new();
        for rc in seq(obj, tags::ROI_CONTOUR_SEQUENCE).iter().filter(|rc| {
            rc.element(tags::REFERENCED_ROI_NUMBER)
                .ok()
                .and_then(|e| e.to_int::<i64>().ok())
                == Some(num)
        }) {
            for c in seq(rc, tags::CONTOUR_SEQUENCE) {
                let ty = text(c, tags::CONTOUR_GEOMETRIC_TYPE).unwrap_or_default();
                if ty != "CLOSED_PLANAR" {
                    continue;
                }
                let v = c
                    .element(tags::CONTOUR_DATA)
                    .ok()
                    .and_then(|e| e.to_multi_float64().ok())
                    .filter(|v| v.len() >= 9 && v.len() % 3 == 0)
                    .ok_or_else(|| malformed(path, format!("ROI {name:?}: bad ContourData")))?;
                contours.push(
                    v.chunks_exact(3)
                        .map(|p| Vector3::new(p[0], p[1], p[2]))
                        .collect(),
                );
            }
        }
        out.push((name, Source::Contours(contours)));
    }
    if out.is_empty() {
        return Err(malformed(path, "StructureSetROISequence is empty"));
    }
    Ok(out)
}

/// Notes for a source grid coarser than the CT's along an axis.
fn coarser_notes(src: &Grid, ct: &Grid) -> Vec<String> {
    let mut out = Vec::new();
    for a in 0..3 {
        let d = ct.direction.column(a);
        // The source's step along the CT axis `a`: its spacing along its most parallel axis.
        let (b, _) = (0..3)
            .map(|b| (b, src.direction.column(b).dot(&d).abs()))
            .fold((0, -1.0), |m, x| if x.1 > m.1 { x } else { m });
        if src.spacing[b] > 1.5 * ct.spacing[a] {
            out.push(format!(
                "its grid is coarser than the CT's along {} ({:.2} mm vs {:.2} mm): its edges are known to {:.1} mm",
                ["i", "j", "k"][a],
                src.spacing[b],
                ct.spacing[a],
                src.spacing[b]
            ));
        }
    }
    out
}

/// The signed permutation mapping CT axes to source axes when the grids share their
/// axes: `perm[a] = b` with `|D_src[:, b] . D_ct[:, a]| = 1`.
fn shared_axes(src: &Grid, ct: &Grid) -> Option<[usize; 3]> {
    let m = src.direction.transpose() * ct.direction;
    let mut perm = [0; 3];
    for a in 0..3 {
        let b = (0..3).find(|&b| (m[(b, a)].abs() - 1.0).abs() < 1e-6)?;
        perm[a] = b;
    }
    (perm[0] != perm[1] && perm[1] != perm[2] && perm[0] != perm[2]).then_some(perm)
}

/// Overlap weights of the interval `[u - hw, u + hw]` with the unit cells `[m - 0.5, m +
/// 0.5]`, `m` in `0..n`, normalised by the interval's length.
fn weights_1d(u: f64, hw: f64, n: usize) -> Vec<(usize, f64)> {
    let (lo, hi) = (u - hw, u + hw);
    let m0 = (lo + 0.5).floor().max(0.0) as i64;
    let m1 = ((hi + 0.5).floor() as i64).min(n as i64 - 1);
    (m0..=m1)
        .filter_map(|m| {
            let o = (hi.min(m as f64 + 0.5) - lo.max(m as f64 - 0.5)).max(0.0) / (hi - lo);
            (o > 0.0).then_some((m as usize, o))
        })
        .collect()
}

/// The coverage of every CT voxel by an occupancy (see the module documentation).
fn coverage(o: &Occupancy, ct: &Grid) -> Vec<f32> {
    let mut out = vec![0f32; ct.len()];
    // Only the CT voxels near the occupied source box.
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    for (idx, &v) in o.data.iter().enumerate() {
        if v > 0 {
            let ijk = o.grid.ijk(idx);
            for a in 0..3 {
                lo[a] = lo[a].min(ijk[a]);
                hi[a] = hi[a].max(ijk[a]);
            }
        }
    }
    if lo[0] == usize::MAX {
        return out;
    }
    let (mut clo, mut chi) = (
        Vector3::repeat(f64::INFINITY),
        Vector3::repeat(f64::NEG_INFINITY),
    );
    for c in 0..8 {
        let corner = Vector3::from_fn(|a, _| {
            if c >> a & 1 == 0 {
                lo[a] as f64 - 0.5
            } else {
                hi[a] as f64 + 0.5
            }
        });
        let q = ct.to_ijk(&o.grid.to_lps(&corner));
        clo = clo.inf(&q);
        chi = chi.sup(&q);
    }
    let range = |a: usize| {
        let l = (clo[a] - 1.0).floor().max(0.0) as usize;
        let h = ((chi[a] + 1.0).ceil().max(0.0) as usize).min(ct.dims[a].saturating_sub(1));
        l..=h
    };
    let (ri, rj, rk) = (range(0), range(1), range(2));
    if ri.is_empty() || rj.is_empty() || rk.is_empty() {
        return out;
    }
    let axes = shared_axes(&o.grid, ct);
    let plane = ct.dims[0] * ct.dims[1];
    out.par_chunks_mut(plane)
        .enumerate()
        .filter(|(k, _)| rk.contains(k))
        .for_each(|(k, slice)| {
            for j in rj.clone() {
                for i in ri.clone() {
                    let centre = ct.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
                    slice[j * ct.dims[0] + i] = match axes {
                        Some(perm) => exact_cover(o, ct, &perm, &centre),
                        None => sampled_cover(o, ct, [i, j, k]),
                    };
                }
            }
        });
    out
}

fn exact_cover(o: &Occupancy, ct: &Grid, perm: &[usize; 3], centre: &Vector3<f64>) -> f32 {
    let u = o.grid.to_ijk(centre);
    let mut hw = [0.0; 3];
    for a in 0..3 {
        hw[perm[a]] = 0.5 * ct.spacing[a] / o.grid.spacing[perm[a]];
    }
    let w: Vec<Vec<(usize, f64)>> = (0..3)
        .map(|b| weights_1d(u[b], hw[b], o.grid.dims[b]))
        .collect();
    let mut s = 0.0;
    for &(c, wc) in &w[2] {
        for &(b, wb) in &w[1] {
            for &(a, wa) in &w[0] {
                let v = o.data[o.grid.index(a, b, c)];
                if v > 0 {
                    s += wa * wb * wc * v as f64 / 255.0;
                }
            }
        }
    }
    s as f32
}

fn sampled_cover(o: &Occupancy, ct: &Grid, ijk: [usize; 3]) -> f32 {
    let mut s = 0.0;
    for n in 0..64 {
        let f = |x: usize| (x as f64 + 0.5) / 4.0 - 0.5;
        let q = Vector3::new(
            ijk[0] as f64 + f(n % 4),
            ijk[1] as f64 + f(n / 4 % 4),
            ijk[2] as f64 + f(n / 16),
        );
        if let Some([a, b, c]) = o.grid.nearest(&ct.to_lps(&q)) {
            s += o.data[o.grid.index(a, b, c)] as f64 / 255.0;
        }
    }
    (s / 64.0) as f32
}

/// An RTSTRUCT ROI's coverage of the CT: each contour plane is a slab as thick as the
/// spacing between the ROI's planes (the CT's slice spacing for a single plane); in the
/// plane a voxel is inside when its centre is, even-odd over the plane's contours (so a
/// contour inside another is a hole), the usual rasterisation of contours.
fn contour_coverage(
    contours: &[Vec<Vector3<f64>>],
    ct: &Grid,
    path: &Path,
) -> Result<(Vec<f32>, Vec<String>), LabelError> {
    let mut out = vec![0f32; ct.len()];
    if contours.is_empty() {
        return Ok((out, Vec::new()));
    }
    // Contours in CT voxel coordinates; each must lie in one plane of constant k.
    let mut planes: Vec<(f64, Vec<Vec<[f64; 2]>>)> = Vec::new();
    for c in contours {
        let q: Vec<Vector3<f64>> = c.iter().map(|p| ct.to_ijk(p)).collect();
        let (kmin, kmax) = q.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |m, p| {
            (m.0.min(p.z), m.1.max(p.z))
        });
        if kmax - kmin > 0.1 {
            return Err(malformed(
                path,
                "a contour that is not in one of the CT's slice planes (oblique contours are not supported)",
            ));
        }
        let k = (kmin + kmax) / 2.0;
        let poly = q.iter().map(|p| [p.x, p.y]).collect();
        match planes.iter_mut().find(|(pk, _)| (pk - k).abs() < 1e-3) {
            Some((_, v)) => v.push(poly),
            None => planes.push((k, vec![poly])),
        }
    }
    planes.sort_by(|a, b| a.0.total_cmp(&b.0));
    let gap = planes
        .windows(2)
        .map(|w| w[1].0 - w[0].0)
        .fold(f64::INFINITY, f64::min);
    let thick = if gap.is_finite() { gap } else { 1.0 };
    let mut notes = Vec::new();
    if thick > 1.5 {
        notes.push(format!(
            "its contours are {:.2} mm apart, coarser than the CT's {:.2} mm slices: its edges are known to {:.1} mm",
            thick * ct.spacing[2],
            ct.spacing[2],
            thick * ct.spacing[2]
        ));
    }
    let [nx, ny, nz] = ct.dims;
    for (kc, polys) in &planes {
        let inplane = polygon_fraction(polys, nx, ny, 1);
        for (k, wk) in weights_1d(*kc, thick / 2.0, nz) {
            // weights_1d normalises by the slab; the CT voxel's share is the overlap
            // over its own unit length.
            let share = (wk * thick).min(1.0) as f32;
            let base = k * nx * ny;
            for (p, &f) in inplane.iter().enumerate() {
                if f > 0.0 {
                    out[base + p] = (out[base + p] + f * share).min(1.0);
                }
            }
        }
    }
    Ok((out, notes))
}

/// Fraction of each in-plane voxel inside the polygons (even-odd), from `n x n`
/// samples (`n = 1`: whether the voxel's centre is inside).
fn polygon_fraction(polys: &[Vec<[f64; 2]>], nx: usize, ny: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; nx * ny];
    let ymin = polys
        .iter()
        .flatten()
        .map(|p| p[1])
        .fold(f64::INFINITY, f64::min);
    let ymax = polys
        .iter()
        .flatten()
        .map(|p| p[1])
        .fold(f64::NEG_INFINITY, f64::max);
    let j0 = (ymin - 1.0).floor().max(0.0) as usize;
    let j1 = ((ymax + 1.0).ceil().max(0.0) as usize).min(ny.saturating_sub(1));
    let nf = n as f64;
    let w = 1.0 / (n * n) as f32;
    for j in j0..=j1 {
        for sy in 0..n {
            let y = j as f64 + (sy as f64 + 0.5) / nf - 0.5;
            let mut xs: Vec<f64> = Vec::new();
            for poly in polys {
                let n = poly.len();
                for e in 0..n {
                    let (a, b) = (poly[e], poly[(e + 1) % n]);
                    if (a[1] <= y) != (b[1] <= y) {
                        xs.push(a[0] + (y - a[1]) / (b[1] - a[1]) * (b[0] - a[0]));
                    }
                }
            }
            xs.sort_by(f64::total_cmp);
            for pair in xs.chunks_exact(2) {
                // Sub-samples at x = i + (sx + 0.5) / n - 0.5 inside [pair[0], pair[1]).
                let s0 = ((pair[0] + 0.5) * nf - 0.5).ceil().max(0.0) as i64;
                let s1 = ((pair[1] + 0.5) * nf - 0.5).ceil() as i64;
                for s in s0..s1.min((n * nx) as i64) {
                    out[j * nx + (s / n as i64) as usize] += w;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere(grid: &Grid, c: Vector3<f64>, r: f64) -> Volume {
        let mut v = Volume::filled(grid.clone(), 0.0);
        for idx in 0..grid.len() {
            let [i, j, k] = grid.ijk(idx);
            let p = grid.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
            if (p - c).norm() <= r {
                v.data[idx] = 1.0;
            }
        }
        v
    }

    #[test]
    fn a_coarse_label_maps_by_extent_not_by_rounding() {
        // A 5 mm label on a 1.25 mm CT whose slice centres fall on the label's slice
        // boundaries: moving the CT by 2e-7 mm must not move the target by a slice.
        let label_grid = Grid::axis_aligned([20, 20, 8], [2.0, 2.0, 5.0], [0.0, 0.0, 0.0]);
        let labels = sphere(&label_grid, Vector3::new(19.0, 19.0, 17.5), 8.0);
        let o = Occupancy {
            grid: label_grid.clone(),
            data: labels.data.iter().map(|&v| (v * 255.0) as u8).collect(),
        };
        let centroid = |dz: f64| {
            let ct = Grid::axis_aligned([40, 40, 32], [1.0, 1.0, 1.25], [0.0, 0.0, -2.5 + dz]);
            let cov = coverage(&o, &ct);
            let (mut s, mut w) = (Vector3::zeros(), 0.0);
            for (idx, &c) in cov.iter().enumerate() {
                let [i, j, k] = ct.ijk(idx);
                s += ct.to_lps(&Vector3::new(i as f64, j as f64, k as f64)) * c as f64;
                w += c as f64;
            }
            (s / w, cov.iter().filter(|&&c| c > 1e-3).count())
        };
        let (a, na) = centroid(0.0);
        let (b, nb) = centroid(2e-7);
        let (c, nc) = centroid(-2e-7);
        assert!(
            (a - b).norm() < 1e-5 && (a - c).norm() < 1e-5,
            "{a} {b} {c}"
        );
        assert_eq!(na, nb);
        assert_eq!(na, nc);
        assert!(
            !coarser_notes(
                &label_grid,
                &Grid::axis_aligned([1; 3], [1.0, 1.0, 1.25], [0.0; 3])
            )
            .is_empty()
        );
    }

    #[test]
    fn same_grid_coverage_is_the_label() {
        let g = Grid::axis_aligned([10, 10, 10], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]);
        let v = sphere(&g, Vector3::new(5.0, 5.0, 5.0), 3.0);
        let o = Occupancy {
            grid: g.clone(),
            data: v.data.iter().map(|&x| (x * 255.0) as u8).collect(),
        };
        let cov = coverage(&o, &g);
        for (a, b) in cov.iter().zip(&v.data) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn polygons_fill_with_holes() {
        let outer = vec![[1.5, 1.5], [8.5, 1.5], [8.5, 8.5], [1.5, 8.5]];
        let inner = vec![[3.5, 3.5], [6.5, 3.5], [6.5, 6.5], [3.5, 6.5]];
        let f = polygon_fraction(&[outer, inner], 10, 10, 4);
        assert!((f[5 * 10 + 2] - 1.0).abs() < 1e-6);
        assert_eq!(f[5 * 10 + 5], 0.0);
        assert_eq!(f[0], 0.0);
        let total: f32 = f.iter().sum();
        assert!((total - (49.0 - 9.0)).abs() < 1e-3, "{total}");
    }

    #[test]
    fn specs_split_at_the_last_colon() {
        let s: StructureSpec = "/nonexistent/seg.dcm:Left lung".parse().expect("spec");
        assert_eq!(s.path, PathBuf::from("/nonexistent/seg.dcm"));
        assert_eq!(s.segment.as_deref(), Some("Left lung"));
        let s: StructureSpec = "/nonexistent/labels.nrrd".parse().expect("spec");
        assert_eq!(s.segment, None);
    }
}
