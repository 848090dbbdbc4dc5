//! Segmentation of a CT into body, lungs and bone, with the field-of-view report.
//!
//! - body: `HU > body_hu`, opened in-plane by `couch_gap_mm` (which cuts the thin
//!   contact between the back and the couch's top shell), the largest 3D component, dilated back
//!   inside the threshold mask, holes filled slice by slice;
//! - lungs: air (`HU < lung_hu`, not padding) inside the filled body, components of at
//!   least `min_lung_ml`;
//! - bone: `HU > bone_hu` inside the body, components of at least `min_bone_ml`;
//! - visible skin: body voxels with an in-plane or through-plane neighbour that is air
//!   inside the image. Body voxels next to the padding outside the reconstruction field
//!   of view, or on the image's side borders, are *cut* skin: the body continues beyond
//!   the image there, and the planner never enters through them.

use crate::morph::{box_filter, fill_holes_2d, keep_components, largest_component, neighbours6};
use crate::volume::{Mask, Volume};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Thresholds and sizes of the segmentation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SegmentOptions {
    /// Body threshold (HU). Default -400.
    pub body_hu: f32,
    /// Lung (air) threshold inside the body (HU). Default -400.
    pub lung_hu: f32,
    /// Bone threshold (HU). Default 200.
    pub bone_hu: f32,
    /// Values below this are padding outside the reconstruction field of view (HU).
    /// Default -1500 (air is -1000).
    pub padding_below_hu: f32,
    /// Width of the in-plane opening that separates the couch's top shell from the back
    /// (mm; thinner structures touching the body are cut off). Default 10.
    pub couch_gap_mm: f64,
    /// Smallest lung component kept (ml). Default 20.
    pub min_lung_ml: f64,
    /// Smallest bone component kept (ml). Default 0.2.
    pub min_bone_ml: f64,
}

impl Default for SegmentOptions {
    fn default() -> Self {
        Self {
            body_hu: -400.0,
            lung_hu: -400.0,
            bone_hu: 200.0,
            padding_below_hu: -1500.0,
            couch_gap_mm: 10.0,
            min_lung_ml: 20.0,
            min_bone_ml: 0.2,
        }
    }
}

/// How much of the body the reconstruction field of view cut off.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FovReport {
    /// Slices where the body touches the padding or the side of the image.
    pub cut_slices: usize,
    /// Whether the body reaches the first slice (it continues below the scan).
    pub cut_at_first_slice: bool,
    /// Whether the body reaches the last slice (it continues above the scan).
    pub cut_at_last_slice: bool,
    /// Skin surface voxels usable for entry.
    pub visible_skin_voxels: usize,
    /// Skin surface voxels on the field-of-view cut (never used for entry).
    pub cut_skin_voxels: usize,
}

impl FovReport {
    /// Whether the field of view cuts the body laterally.
    pub fn cut_laterally(&self) -> bool {
        self.cut_slices > 0
    }

    /// One line for logs.
    pub fn summary(&self) -> String {
        format!(
            "body cut by the field of view in {} slice(s){}{}; {} visible / {} cut skin voxels",
            self.cut_slices,
            if self.cut_at_first_slice {
                ", continues below the first slice"
            } else {
                ""
            },
            if self.cut_at_last_slice {
                ", continues above the last slice"
            } else {
                ""
            },
            self.visible_skin_voxels,
            self.cut_skin_voxels
        )
    }
}

/// The segmented CT.
#[derive(Clone, Debug)]
pub struct Segmentation {
    /// The body (filled, couch removed).
    pub body: Mask,
    /// The aerated lungs.
    pub lungs: Mask,
    /// Bone.
    pub bone: Mask,
    /// Skin voxels that face air inside the image (allowed entry points).
    pub visible_skin: Mask,
    /// The field-of-view report.
    pub fov: FovReport,
    /// The structures the planner keeps the needle from: the user's organs at risk
    /// ([`crate::patient::organ_masks`]) and the automatic thoracic structures
    /// ([`crate::anatomy`], [`crate::risk`]). Empty after [`segment`].
    pub organs_at_risk: Vec<crate::risk::RiskStructure>,
}

/// Why a segmentation failed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SegmentError {
    /// Nothing above the body threshold.
    #[error("no body in the image: no voxel above {0} HU")]
    NoBody(f32),
    /// An option is out of range.
    #[error("segmentation option {0}")]
    Option(&'static str),
}

fn ml_to_voxels(ml: f64, v: &Volume) -> usize {
    (ml * 1000.0 / v.grid.spacing.iter().product::<f64>())
        .ceil()
        .max(1.0) as usize
}

/// Segments `ct` (HU).
pub fn segment(ct: &Volume, o: &SegmentOptions) -> Result<Segmentation, SegmentError> {
    if !(o.couch_gap_mm >= 0.0 && o.couch_gap_mm < 100.0) {
        return Err(SegmentError::Option("couch_gap_mm must be in [0, 100)"));
    }
    let g = &ct.grid;
    let dims = g.dims;
    let thr: Vec<u8> = ct.data.par_iter().map(|&v| (v > o.body_hu) as u8).collect();
    if !thr.contains(&1) {
        return Err(SegmentError::NoBody(o.body_hu));
    }
    let r = |a: usize| (o.couch_gap_mm / 2.0 / g.spacing[a]).round() as usize;
    let rad = [r(0), r(1), 0];
    let opened = box_filter(&thr, dims, rad, true);
    let mut core = largest_component(&opened, dims);
    if !core.contains(&1) {
        // Too thin to survive the opening: take the threshold's largest component.
        core = largest_component(&thr, dims);
    }
    let grown = box_filter(&core, dims, rad, false);
    let mut body: Vec<u8> = grown.par_iter().zip(&thr).map(|(&a, &b)| a & b).collect();
    // The dilated core may have left the open shell of the opening: keep one piece.
    body = largest_component(&body, dims);
    fill_holes_2d(&mut body, dims);
    let air_inside: Vec<u8> = ct
        .data
        .par_iter()
        .zip(&body)
        .map(|(&v, &b)| (b == 1 && v < o.lung_hu && v >= o.padding_below_hu) as u8)
        .collect();
    let lungs = keep_components(&air_inside, dims, ml_to_voxels(o.min_lung_ml, ct));
    let bone_thr: Vec<u8> = ct
        .data
        .par_iter()
        .zip(&body)
        .map(|(&v, &b)| (b == 1 && v > o.bone_hu) as u8)
        .collect();
    let bone = keep_components(&bone_thr, dims, ml_to_voxels(o.min_bone_ml, ct));
    let (visible, fov) = skin(ct, &body, o);
    let m = |data| Mask {
        grid: g.clone(),
        data,
    };
    Ok(Segmentation {
        body: m(body),
        lungs: m(lungs),
        bone: m(bone),
        visible_skin: m(visible),
        fov,
        organs_at_risk: Vec::new(),
    })
}

fn skin(ct: &Volume, body: &[u8], o: &SegmentOptions) -> (Vec<u8>, FovReport) {
    let g = &ct.grid;
    let [nx, ny, nz] = g.dims;
    let plane = nx * ny;
    let mut visible = vec![0u8; body.len()];
    let per_slice: Vec<(usize, usize, bool)> = visible
        .par_chunks_mut(plane)
        .enumerate()
        .map(|(k, vis)| {
            let (mut nvis, mut ncut, mut cut) = (0, 0, false);
            for j in 0..ny {
                for i in 0..nx {
                    let idx = k * plane + j * nx + i;
                    if body[idx] == 0 {
                        continue;
                    }
                    let mut air = false;
                    let mut edge = i == 0 || j == 0 || i + 1 == nx || j + 1 == ny;
                    let mut look = |n: usize| {
                        if body[n] == 0 {
                            if ct.data[n] < o.padding_below_hu {
                                edge = true;
                            } else {
                                air = true;
                            }
                        }
                    };
                    neighbours6(idx, g.dims, &mut look);
                    if edge {
                        ncut += 1;
                        cut = true;
                    } else if air {
                        vis[j * nx + i] = 1;
                        nvis += 1;
                    }
                }
            }
            (nvis, ncut, cut)
        })
        .collect();
    let any = |k: usize| body[k * plane..(k + 1) * plane].contains(&1);
    let fov = FovReport {
        cut_slices: per_slice.iter().filter(|s| s.2).count(),
        cut_at_first_slice: any(0),
        cut_at_last_slice: any(nz - 1),
        visible_skin_voxels: per_slice.iter().map(|s| s.0).sum(),
        cut_skin_voxels: per_slice.iter().map(|s| s.1).sum(),
    };
    (visible, fov)
}
