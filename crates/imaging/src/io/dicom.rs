//! DICOM CT series: reading (folder -> [`Volume`]) and writing (a [`Volume`] -> one
//! file per slice, CT Image Storage, explicit VR little endian).
//!
//! Reading: every file of the folder is parsed up to the pixel data; files that are not
//! DICOM, or DICOM objects without pixel data, are skipped. The files are grouped by
//! SeriesInstanceUID; the requested series (or the one with the most slices) must be a
//! CT in an uncompressed transfer syntax with one size, pixel spacing and orientation.
//! Slices are sorted by `n . ImagePositionPatient` with `n = row x column` of
//! ImageOrientationPatient; the positions must step along `n` (no gantry tilt) by a
//! constant spacing (no gap, no uneven step). Pixel values go through
//! RescaleSlope/RescaleIntercept to HU.

use super::{ImportError, io_err};
use crate::volume::{Grid, Volume};
use dicom_core::{DataElement, PrimitiveValue, Tag, VR, dicom_value};
use dicom_dictionary_std::{tags, uids};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject, OpenFileOptions};
use dicom_pixeldata::PixelDecoder;
use indicatif::ProgressBar;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Transfer syntaxes whose pixel data this build decodes (uncompressed).
pub const SUPPORTED_TRANSFER_SYNTAXES: [&str; 3] = [
    uids::IMPLICIT_VR_LITTLE_ENDIAN,
    uids::EXPLICIT_VR_LITTLE_ENDIAN,
    "1.2.840.10008.1.2.2",
];

/// A series read from a folder.
#[derive(Clone, Debug)]
pub struct Series {
    /// The volume (HU, LPS mm).
    pub volume: Volume,
    /// Its SeriesInstanceUID.
    pub series_uid: String,
    /// The slice files in k order.
    pub files: Vec<PathBuf>,
    /// Files of the folder that are not DICOM images (skipped).
    pub skipped: usize,
    /// Other series in the folder (UID, number of slices).
    pub other_series: Vec<(String, usize)>,
    /// The series' FrameOfReferenceUID (of its first slice), when present.
    pub frame_of_reference: Option<String>,
}

#[derive(Clone, Debug)]
struct SliceHeader {
    path: PathBuf,
    series: String,
    modality: String,
    ts: String,
    rows: u32,
    cols: u32,
    spacing: [f64; 2],
    iop: [f64; 6],
    ipp: Vector3<f64>,
    frame: Option<String>,
}

pub(crate) fn floats(
    obj: &InMemDicomObject,
    tag: Tag,
    path: &Path,
    name: &'static str,
    n: usize,
) -> Result<Vec<f64>, ImportError> {
    let v = obj
        .element(tag)
        .ok()
        .and_then(|e| e.to_multi_float64().ok())
        .filter(|v| v.len() == n && v.iter().all(|x| x.is_finite()));
    v.ok_or(ImportError::MissingAttribute {
        path: path.to_path_buf(),
        attribute: name,
    })
}

pub(crate) fn text(obj: &InMemDicomObject, tag: Tag) -> Option<String> {
    obj.element(tag)
        .ok()
        .and_then(|e| e.to_str().ok())
        .map(|s| s.trim_end_matches(['\0', ' ']).trim().to_string())
}

/// Reads the header of one file; `Ok(None)` for files that are not DICOM images.
fn read_header(path: &Path) -> Result<Option<SliceHeader>, ImportError> {
    let Ok(obj) = OpenFileOptions::new()
        .read_until(tags::PIXEL_DATA)
        .open_file(path)
    else {
        return Ok(None);
    };
    let Some(series) = text(&obj, tags::SERIES_INSTANCE_UID) else {
        return Ok(None);
    };
    if obj.element(tags::ROWS).is_err() || obj.element(tags::COLUMNS).is_err() {
        return Ok(None);
    }
    let missing = |attribute| ImportError::MissingAttribute {
        path: path.to_path_buf(),
        attribute,
    };
    let uint = |tag, name| {
        obj.element(tag)
            .ok()
            .and_then(|e| e.to_int::<u32>().ok())
            .filter(|&v| v > 0)
            .ok_or(missing(name))
    };
    let rows = uint(tags::ROWS, "Rows")?;
    let cols = uint(tags::COLUMNS, "Columns")?;
    let ps = floats(&obj, tags::PIXEL_SPACING, path, "PixelSpacing", 2)?;
    let iop = floats(
        &obj,
        tags::IMAGE_ORIENTATION_PATIENT,
        path,
        "ImageOrientationPatient",
        6,
    )?;
    let ipp = floats(
        &obj,
        tags::IMAGE_POSITION_PATIENT,
        path,
        "ImagePositionPatient",
        3,
    )?;
    Ok(Some(SliceHeader {
        path: path.to_path_buf(),
        series,
        modality: text(&obj, tags::MODALITY).unwrap_or_default(),
        ts: obj
            .meta()
            .transfer_syntax()
            .trim_end_matches(['\0', ' '])
            .to_string(),
        rows,
        cols,
        spacing: [ps[0], ps[1]],
        iop: [iop[0], iop[1], iop[2], iop[3], iop[4], iop[5]],
        ipp: Vector3::new(ipp[0], ipp[1], ipp[2]),
        frame: text(&obj, tags::FRAME_OF_REFERENCE_UID),
    }))
}

/// Reads the CT series `series` (or the one with the most slices) from `dir`.
pub fn read_series(
    dir: &Path,
    series: Option<&str>,
    progress: &ProgressBar,
) -> Result<Series, ImportError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io_err(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    progress.set_length(2 * files.len() as u64);
    let headers: Vec<Option<SliceHeader>> = files
        .par_iter()
        .map(|p| {
            let h = read_header(p);
            progress.inc(1);
            h
        })
        .collect::<Result<_, _>>()?;
    let skipped = headers.iter().filter(|h| h.is_none()).count();
    let mut by_series: BTreeMap<String, Vec<SliceHeader>> = BTreeMap::new();
    for h in headers.into_iter().flatten() {
        by_series.entry(h.series.clone()).or_default().push(h);
    }
    if by_series.is_empty() {
        return Err(ImportError::NoImages {
            path: dir.to_path_buf(),
        });
    }
    let uid = match series {
        Some(u) => {
            if !by_series.contains_key(u) {
                return Err(ImportError::SeriesNotFound {
                    path: dir.to_path_buf(),
                    uid: u.to_string(),
                    available: by_series
                        .iter()
                        .map(|(k, v)| format!("{k} ({} slices)", v.len()))
                        .collect::<Vec<_>>()
                        .join(", "),
                });
            }
            u.to_string()
        }
        None => by_series
            .iter()
            .max_by_key(|(_, v)| v.len())
            .map(|(k, _)| k.clone())
            .unwrap_or_default(),
    };
    let other_series = by_series
        .iter()
        .filter(|(k, _)| **k != uid)
        .map(|(k, v)| (k.clone(), v.len()))
        .collect();
    let slices = by_series.remove(&uid).unwrap_or_default();
    let (grid, slices) = series_geometry(slices)?;
    let plane = grid.dims[0] * grid.dims[1];
    let mut data = vec![0f32; grid.len()];
    data.par_chunks_mut(plane)
        .zip(slices.par_iter())
        .try_for_each(|(out, h)| {
            let r = read_pixels(h, out);
            progress.inc(1);
            r
        })?;
    progress.set_position(progress.length().unwrap_or(0));
    let frame_of_reference = slices.first().and_then(|h| h.frame.clone());
    Ok(Series {
        frame_of_reference,
        volume: Volume { grid, data },
        series_uid: uid,
        files: slices.into_iter().map(|h| h.path).collect(),
        skipped,
        other_series,
    })
}

/// Checks the slices of one series and returns its grid and the slices in k order.
fn series_geometry(mut slices: Vec<SliceHeader>) -> Result<(Grid, Vec<SliceHeader>), ImportError> {
    // The reference slice has the most common size, so the odd file is the one named.
    let mut sizes: BTreeMap<(u32, u32), usize> = BTreeMap::new();
    for h in &slices {
        *sizes.entry((h.rows, h.cols)).or_default() += 1;
    }
    let mode = sizes
        .iter()
        .max_by_key(|(_, n)| **n)
        .map(|(k, _)| *k)
        .unwrap_or_default();
    let first = slices
        .iter()
        .find(|h| (h.rows, h.cols) == mode)
        .unwrap_or(&slices[0])
        .clone();
    for h in &slices {
        if h.modality != "CT" {
            return Err(ImportError::NotCt {
                path: h.path.clone(),
                modality: if h.modality.is_empty() {
                    "(none)".into()
                } else {
                    h.modality.clone()
                },
            });
        }
        if !SUPPORTED_TRANSFER_SYNTAXES.contains(&h.ts.as_str()) {
            return Err(ImportError::UnsupportedTransferSyntax {
                path: h.path.clone(),
                uid: h.ts.clone(),
            });
        }
        let mixed = |what, e: String, f: String| ImportError::MixedSlices {
            path: h.path.clone(),
            what,
            expected: e,
            found: f,
        };
        if (h.rows, h.cols) != (first.rows, first.cols) {
            return Err(mixed(
                "size (rows x columns)",
                format!("{} x {}", first.rows, first.cols),
                format!("{} x {}", h.rows, h.cols),
            ));
        }
        if (0..2)
            .any(|a| (h.spacing[a] - first.spacing[a]).abs() > 1e-4 * first.spacing[a].max(1.0))
        {
            return Err(mixed(
                "pixel spacing",
                format!("{:?}", first.spacing),
                format!("{:?}", h.spacing),
            ));
        }
        if (0..6).any(|a| (h.iop[a] - first.iop[a]).abs() > 1e-4) {
            return Err(mixed(
                "orientation",
                format!("{:?}", first.iop),
                format!("{:?}", h.iop),
            ));
        }
    }
    let r = Vector3::new(first.iop[0], first.iop[1], first.iop[2]);
    let c = Vector3::new(first.iop[3], first.iop[4], first.iop[5]);
    let bad_iop = || ImportError::MissingAttribute {
        path: first.path.clone(),
        attribute: "ImageOrientationPatient",
    };
    let r = r.try_normalize(1e-6).ok_or_else(bad_iop)?;
    let c = c.try_normalize(1e-6).ok_or_else(bad_iop)?;
    if r.dot(&c).abs() > 1e-3 {
        return Err(bad_iop());
    }
    let n = r.cross(&c).normalize();
    slices.sort_by(|a, b| n.dot(&a.ipp).total_cmp(&n.dot(&b.ipp)));
    let pos: Vec<f64> = slices.iter().map(|h| n.dot(&h.ipp)).collect();
    let last = slices.len() - 1;
    let mut dz = 1.0;
    if last > 0 {
        let mut steps: Vec<f64> = pos.windows(2).map(|w| w[1] - w[0]).collect();
        for (i, &s) in steps.iter().enumerate() {
            if s < 1e-3 {
                return Err(ImportError::DuplicateSlice {
                    path: slices[i + 1].path.clone(),
                    other: slices[i].path.clone(),
                });
            }
        }
        let span = slices[last].ipp - slices[0].ipp;
        let angle = span
            .normalize()
            .dot(&n)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        if angle > 0.05 {
            return Err(ImportError::GantryTilt {
                path: slices[last].path.clone(),
                angle_deg: angle,
            });
        }
        steps.sort_by(f64::total_cmp);
        dz = steps[steps.len() / 2];
        let tol = (0.01 * dz).max(1e-3);
        for i in 0..last {
            let s = pos[i + 1] - pos[i];
            if (s - dz).abs() <= tol {
                continue;
            }
            let m = (s / dz).round();
            let path = slices[i + 1].path.clone();
            return Err(if m >= 2.0 && (s - m * dz).abs() <= tol * m {
                ImportError::MissingSlices {
                    path,
                    missing: m as usize - 1,
                    gap_mm: s,
                    spacing_mm: dz,
                }
            } else {
                ImportError::UnevenSpacing {
                    path,
                    expected_mm: dz,
                    found_mm: s,
                }
            });
        }
    }
    let grid = Grid {
        dims: [first.cols as usize, first.rows as usize, slices.len()],
        // PixelSpacing is (between rows, between columns) = (along j, along i).
        spacing: [first.spacing[1], first.spacing[0], dz],
        origin: slices[0].ipp,
        direction: Matrix3::from_columns(&[r, c, n]),
    };
    Ok((grid, slices))
}

fn read_pixels(h: &SliceHeader, out: &mut [f32]) -> Result<(), ImportError> {
    let obj = dicom_object::open_file(&h.path).map_err(|e| ImportError::Dicom {
        path: h.path.clone(),
        message: e.to_string(),
    })?;
    let px = |message: String| ImportError::Pixels {
        path: h.path.clone(),
        message,
    };
    let spp = obj
        .element(tags::SAMPLES_PER_PIXEL)
        .ok()
        .and_then(|e| e.to_int::<u16>().ok())
        .unwrap_or(1);
    if spp != 1 {
        return Err(px(format!("{spp} samples per pixel (a CT has 1)")));
    }
    let decoded = obj.decode_pixel_data().map_err(|e| px(e.to_string()))?;
    if decoded.number_of_frames() != 1 {
        return Err(px(format!(
            "{} frames per file (one slice expected)",
            decoded.number_of_frames()
        )));
    }
    // The default conversion applies the modality LUT (RescaleSlope/Intercept) -> HU.
    let v: Vec<f32> = decoded.to_vec().map_err(|e| px(e.to_string()))?;
    if v.len() != out.len() {
        return Err(px(format!("{} pixels, {} expected", v.len(), out.len())));
    }
    out.copy_from_slice(&v);
    Ok(())
}

/// Settings of [`write_series`].
#[derive(Clone, Debug)]
pub struct WriteOptions {
    /// SeriesInstanceUID.
    pub series_uid: String,
    /// StudyInstanceUID.
    pub study_uid: String,
    /// Modality (CT for a CT).
    pub modality: String,
    /// File name prefix (files are `{prefix}{k:04}.dcm`).
    pub file_prefix: String,
    /// Shift of each slice along the row direction per slice (mm): a tilted gantry.
    pub tilt_shift_mm: f64,
    /// HU stored for voxels outside the reconstruction field of view (PixelPaddingValue).
    pub padding_hu: f32,
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self {
            series_uid: "1.2.826.0.1.3680043.10.1291.1.1".into(),
            study_uid: "1.2.826.0.1.3680043.10.1291.1".into(),
            modality: "CT".into(),
            file_prefix: "slice".into(),
            tilt_shift_mm: 0.0,
            padding_hu: -3024.0,
        }
    }
}

fn ds(values: &[f64]) -> PrimitiveValue {
    PrimitiveValue::Strs(values.iter().map(|v| format!("{v:.6}")).collect())
}

/// Writes `vol` as a CT series, one file per k slice (signed 16-bit, RescaleIntercept
/// -1024, slope 1: stored = round(HU) + 1024, clamped to i16). Returns the files.
pub fn write_series(
    vol: &Volume,
    dir: &Path,
    o: &WriteOptions,
) -> Result<Vec<PathBuf>, ImportError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let g = &vol.grid;
    let (r, c) = (g.direction.column(0), g.direction.column(1));
    let plane = g.dims[0] * g.dims[1];
    (0..g.dims[2])
        .into_par_iter()
        .map(|k| {
            let path = dir.join(format!("{}{k:04}.dcm", o.file_prefix));
            let ipp =
                g.to_lps(&Vector3::new(0.0, 0.0, k as f64)) + r * (o.tilt_shift_mm * k as f64);
            let sop = format!("{}.{}", o.series_uid, k + 1);
            let mut obj = InMemDicomObject::new_empty();
            let mut put = |tag, vr, v: PrimitiveValue| {
                obj.put(DataElement::new(tag, vr, v));
            };
            put(
                tags::SOP_CLASS_UID,
                VR::UI,
                PrimitiveValue::from(uids::CT_IMAGE_STORAGE),
            );
            put(
                tags::SOP_INSTANCE_UID,
                VR::UI,
                PrimitiveValue::from(sop.as_str()),
            );
            put(
                tags::STUDY_INSTANCE_UID,
                VR::UI,
                PrimitiveValue::from(o.study_uid.as_str()),
            );
            put(
                tags::SERIES_INSTANCE_UID,
                VR::UI,
                PrimitiveValue::from(o.series_uid.as_str()),
            );
            put(
                tags::FRAME_OF_REFERENCE_UID,
                VR::UI,
                PrimitiveValue::from(format!("{}.9", o.study_uid).as_str()),
            );
            put(
                tags::MODALITY,
                VR::CS,
                PrimitiveValue::from(o.modality.as_str()),
            );
            put(
                tags::PATIENT_NAME,
                VR::PN,
                PrimitiveValue::from("Phantom^MIRD"),
            );
            put(tags::PATIENT_ID, VR::LO, PrimitiveValue::from("MIRD5"));
            put(tags::PATIENT_POSITION, VR::CS, PrimitiveValue::from("HFS"));
            put(
                tags::INSTANCE_NUMBER,
                VR::IS,
                PrimitiveValue::from(format!("{}", k + 1).as_str()),
            );
            put(
                tags::IMAGE_POSITION_PATIENT,
                VR::DS,
                ds(&[ipp.x, ipp.y, ipp.z]),
            );
            put(
                tags::IMAGE_ORIENTATION_PATIENT,
                VR::DS,
                ds(&[r[0], r[1], r[2], c[0], c[1], c[2]]),
            );
            put(
                tags::PIXEL_SPACING,
                VR::DS,
                ds(&[g.spacing[1], g.spacing[0]]),
            );
            put(tags::SLICE_THICKNESS, VR::DS, ds(&[g.spacing[2]]));
            put(tags::SAMPLES_PER_PIXEL, VR::US, dicom_value!(U16, [1]));
            put(
                tags::PHOTOMETRIC_INTERPRETATION,
                VR::CS,
                PrimitiveValue::from("MONOCHROME2"),
            );
            put(tags::ROWS, VR::US, dicom_value!(U16, [g.dims[1] as u16]));
            put(tags::COLUMNS, VR::US, dicom_value!(U16, [g.dims[0] as u16]));
            put(tags::BITS_ALLOCATED, VR::US, dicom_value!(U16, [16]));
            put(tags::BITS_STORED, VR::US, dicom_value!(U16, [16]));
            put(tags::HIGH_BIT, VR::US, dicom_value!(U16, [15]));
            put(tags::PIXEL_REPRESENTATION, VR::US, dicom_value!(U16, [1]));
            put(tags::RESCALE_INTERCEPT, VR::DS, ds(&[-1024.0]));
            put(tags::RESCALE_SLOPE, VR::DS, ds(&[1.0]));
            put(tags::RESCALE_TYPE, VR::LO, PrimitiveValue::from("HU"));
            let stored = |hu: f32| (hu.round() + 1024.0).clamp(-32768.0, 32767.0) as i16;
            put(
                tags::PIXEL_PADDING_VALUE,
                VR::SS,
                dicom_value!(I16, [stored(o.padding_hu)]),
            );
            let px: Vec<u16> = vol.data[k * plane..(k + 1) * plane]
                .iter()
                .map(|&hu| stored(hu) as u16)
                .collect();
            put(tags::PIXEL_DATA, VR::OW, PrimitiveValue::U16(px.into()));
            let file = obj
                .with_meta(
                    FileMetaTableBuilder::new().transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN),
                )
                .map_err(|e| ImportError::Dicom {
                    path: path.clone(),
                    message: e.to_string(),
                })?;
            file.write_to_file(&path).map_err(|e| ImportError::Dicom {
                path: path.clone(),
                message: e.to_string(),
            })?;
            Ok(path)
        })
        .collect()
}
