//! DICOM SEG (binary and fractional) and RTSTRUCT segments.

use super::types::{LabelError, Occupancy, Source, check_frame, malformed};
use crate::io::dicom::{floats, text};
use crate::volume::Grid;
use dicom_core::Tag;
use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;
use nalgebra::{Matrix3, Vector3};
use std::path::Path;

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
pub(super) fn seg_segments(
    path: &Path,
    obj: &InMemDicomObject,
) -> Result<Vec<(String, Source)>, LabelError> {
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
pub(super) fn rtstruct_segments(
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
