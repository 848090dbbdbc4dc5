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

mod coverage;
mod dicom;
mod types;

pub use types::LabelError;

use crate::io::dicom::text;
use crate::io::nrrd::read_nrrd_layers;
use crate::io::{ImportError, load_labels};
use crate::volume::{Grid, Mask, Volume};
use coverage::{coarser_notes, contour_coverage, coverage};
use dicom::{rtstruct_segments, seg_segments};
use dicom_dictionary_std::tags;
use dicom_object::{InMemDicomObject, OpenFileOptions};
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use types::{Occupancy, Source, check_frame, malformed};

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

/// A label map's segments: every non-zero integer value, named by its number.
fn label_segments(v: &Volume) -> Vec<(String, Source)> {
    // A BTreeSet: the distinct ids, in order.
    let ids: std::collections::BTreeSet<i64> = v
        .data
        .par_iter()
        .filter(|x| x.round() != 0.0)
        .map(|x| x.round() as i64)
        .collect();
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_split_at_the_last_colon() {
        let s: StructureSpec = "/nonexistent/seg.dcm:Left lung".parse().expect("spec");
        assert_eq!(s.path, PathBuf::from("/nonexistent/seg.dcm"));
        assert_eq!(s.segment.as_deref(), Some("Left lung"));
        let s: StructureSpec = "/nonexistent/labels.nrrd".parse().expect("spec");
        assert_eq!(s.segment, None);
    }
}
