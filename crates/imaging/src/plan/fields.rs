//! Distance fields around the target: bone, and every structure the needle's tube is
//! checked against.

use super::types::PlanOptions;
use crate::morph::distance_transform;
use crate::risk::Rule;
use crate::segment::Segmentation;
use crate::volume::{Grid, Mask, trilinear};
use nalgebra::Vector3;
use rayon::prelude::*;

/// Bone distance (mm) on an axis-aligned LPS grid around the target.
pub(super) struct BoneField {
    pub(super) grid: Grid,
    pub(super) dist: Vec<f32>,
}

impl BoneField {
    pub(super) fn new(bone: &Mask, centre: &Vector3<f64>, half: f64, step: f64) -> BoneField {
        let n = ((2.0 * half) / step).ceil() as usize + 1;
        let origin = centre - Vector3::repeat(half);
        let grid = Grid::axis_aligned([n, n, n], [step; 3], [origin.x, origin.y, origin.z]);
        let mut m = vec![0u8; grid.len()];
        m.par_iter_mut().enumerate().for_each(|(idx, v)| {
            let [i, j, k] = grid.ijk(idx);
            *v = bone.contains(&grid.to_lps(&Vector3::new(i as f64, j as f64, k as f64))) as u8;
        });
        let dist = distance_transform(&m, grid.dims, grid.spacing);
        BoneField { grid, dist }
    }

    pub(super) fn at(&self, p: &Vector3<f64>) -> f64 {
        trilinear(&self.grid, &self.dist, &self.grid.to_ijk(p), f32::INFINITY) as f64
    }
}

/// The distance (mm) to one structure on a box around it, within reach of the target.
pub(super) struct StructureField {
    pub(super) name: String,
    pub(super) rule: Rule,
    pub(super) clearance: f64,
    pub(super) automatic: bool,
    pub(super) grid: Grid,
    pub(super) dist: Vec<f32>,
}

impl StructureField {
    /// The field of `mask` on a box: the mask's voxels within `reach` (mm) of `centre`,
    /// grown by `margin`; `None` when no voxel is within reach. The box's grid is the
    /// CT's, every `f` voxels along an axis where the CT is finer than `step`; a box
    /// cell is set when any CT voxel in it is (conservative).
    pub(super) fn distances(
        mask: &Mask,
        centre: &Vector3<f64>,
        reach: f64,
        margin: f64,
        step: f64,
        exclude_mm: f64,
    ) -> Option<(Grid, Vec<f32>)> {
        let excluded = |i: usize, j: usize, k: usize| {
            exclude_mm > 0.0
                && (mask
                    .grid
                    .to_lps(&Vector3::new(i as f64, j as f64, k as f64))
                    - centre)
                    .norm()
                    < exclude_mm
        };
        let g = &mask.grid;
        let [lo, hi] = {
            let r = g.index_ranges(
                &(centre - Vector3::repeat(reach)),
                &(centre + Vector3::repeat(reach)),
            );
            [
                [r[0].start, r[1].start, r[2].start],
                [r[0].end, r[1].end, r[2].end],
            ]
        };
        // The set voxels' box inside the reach.
        let (mut blo, mut bhi) = ([usize::MAX; 3], [0usize; 3]);
        for k in lo[2]..hi[2] {
            for j in lo[1]..hi[1] {
                let row = g.index(0, j, k);
                for i in lo[0]..hi[0] {
                    if mask.data[row + i] != 0 && !excluded(i, j, k) {
                        for (a, v) in [i, j, k].into_iter().enumerate() {
                            blo[a] = blo[a].min(v);
                            bhi[a] = bhi[a].max(v);
                        }
                    }
                }
            }
        }
        if blo[0] == usize::MAX {
            return None;
        }
        let f: [usize; 3] =
            std::array::from_fn(|a| ((step / g.spacing[a]).floor() as usize).max(1));
        let grow: [usize; 3] =
            std::array::from_fn(|a| (margin / g.spacing[a]).ceil() as usize + f[a]);
        let s0: [usize; 3] = std::array::from_fn(|a| blo[a].saturating_sub(grow[a]).max(lo[a]));
        let s1: [usize; 3] = std::array::from_fn(|a| (bhi[a] + grow[a] + 1).min(hi[a]));
        let dims: [usize; 3] = std::array::from_fn(|a| (s1[a] - s0[a]).div_ceil(f[a]).max(1));
        let sp: [f64; 3] = std::array::from_fn(|a| g.spacing[a] * f[a] as f64);
        // Cell c covers CT voxels s0 + c f .. s0 + c f + f - 1; its centre:
        let first = Vector3::from_fn(|a, _| s0[a] as f64 + (f[a] as f64 - 1.0) / 2.0);
        let grid = Grid {
            dims,
            spacing: sp,
            origin: g.to_lps(&first),
            direction: g.direction,
        };
        let mut m = vec![0u8; grid.len()];
        m.par_chunks_mut(dims[0] * dims[1])
            .enumerate()
            .for_each(|(ck, plane)| {
                for cj in 0..dims[1] {
                    for ci in 0..dims[0] {
                        let mut any = false;
                        'cell: for k in s0[2] + ck * f[2]..(s0[2] + (ck + 1) * f[2]).min(s1[2]) {
                            for j in s0[1] + cj * f[1]..(s0[1] + (cj + 1) * f[1]).min(s1[1]) {
                                let row = g.index(0, j, k);
                                for i in s0[0] + ci * f[0]..(s0[0] + (ci + 1) * f[0]).min(s1[0]) {
                                    if mask.data[row + i] != 0 && !excluded(i, j, k) {
                                        any = true;
                                        break 'cell;
                                    }
                                }
                            }
                        }
                        plane[cj * dims[0] + ci] = any as u8;
                    }
                }
            });
        let dist = distance_transform(&m, grid.dims, grid.spacing);
        Some((grid, dist))
    }

    pub(super) fn at(&self, p: &Vector3<f64>) -> f64 {
        trilinear(&self.grid, &self.dist, &self.grid.to_ijk(p), f32::INFINITY) as f64
    }
}

/// The distance fields of the structures within reach of the target.
pub(super) fn structure_fields(
    seg: &Segmentation,
    t: &Vector3<f64>,
    depth_max_mm: f64,
    o: &PlanOptions,
    h: f64,
    lesion_mm: f64,
) -> Vec<StructureField> {
    seg.organs_at_risk
        .par_iter()
        .filter_map(|r| {
            let margin = o.needle_radius_mm + r.clearance_mm + 12.0;
            // The automatic structures' voxels in the lesion are the lesion.
            let exclude = if r.automatic { lesion_mm } else { 0.0 };
            let (grid, dist) =
                StructureField::distances(&r.mask, t, depth_max_mm + margin, margin, h, exclude)?;
            Some(StructureField {
                name: r.name.clone(),
                rule: r.rule,
                clearance: r.clearance_mm,
                automatic: r.automatic,
                grid,
                dist,
            })
        })
        .collect()
}
