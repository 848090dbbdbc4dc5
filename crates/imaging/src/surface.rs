//! Closed surfaces of segmented masks for the collision scene.
//!
//! A mask is averaged over blocks of about `step_mm` (the decimation: one mesh vertex
//! per block edge), smoothed with a `[1 2 1] / 4` kernel along each axis, and its 0.5
//! iso-surface is extracted by the collision crate's marching tetrahedra (consistent
//! Kuhn split: closed and manifold by construction, the field is padded with outside
//! values beyond the image). The mesh is then mapped to the scene frame and validated
//! by [`collision::TriMesh::from_raw`], the same check a user's patient mesh gets.

use crate::volume::Mask;
use collision::mesh::{MeshError, MeshLoadOptions, MeshUnits, RawMesh, RepairReport, TriMesh};
use collision::phantom::marching_tetrahedra;
use nalgebra::Vector3;
use rayon::prelude::*;

/// A block-averaged, smoothed occupancy field of a mask (values 0..1 on a coarse grid
/// whose node `(a, b, c)` is the centre of the block of voxels `f * (a, b, c) ..`).
struct Field {
    dims: [usize; 3],
    factor: [usize; 3],
    data: Vec<f32>,
}

fn field(mask: &Mask, step_mm: f64) -> Field {
    let g = &mask.grid;
    let factor: [usize; 3] =
        std::array::from_fn(|a| ((step_mm / g.spacing[a]).round() as usize).max(1));
    let dims: [usize; 3] = std::array::from_fn(|a| g.dims[a].div_ceil(factor[a]));
    let mut data = vec![0f32; dims[0] * dims[1] * dims[2]];
    data.par_chunks_mut(dims[0] * dims[1])
        .enumerate()
        .for_each(|(c, pl)| {
            for b in 0..dims[1] {
                for a in 0..dims[0] {
                    let (mut s, mut n) = (0u32, 0u32);
                    for k in c * factor[2]..((c + 1) * factor[2]).min(g.dims[2]) {
                        for j in b * factor[1]..((b + 1) * factor[1]).min(g.dims[1]) {
                            let row = g.index(0, j, k);
                            for i in a * factor[0]..((a + 1) * factor[0]).min(g.dims[0]) {
                                s += mask.data[row + i] as u32;
                                n += 1;
                            }
                        }
                    }
                    pl[b * dims[0] + a] = s as f32 / n.max(1) as f32;
                }
            }
        });
    // [1 2 1]/4 smoothing along each axis (zero beyond the image).
    for axis in 0..3 {
        if dims[axis] < 3 {
            continue;
        }
        let stride = [1, dims[0], dims[0] * dims[1]][axis];
        let src = data.clone();
        data.par_iter_mut().enumerate().for_each(|(idx, v)| {
            let t = (idx / stride) % dims[axis];
            let lo = if t > 0 { src[idx - stride] } else { 0.0 };
            let hi = if t + 1 < dims[axis] {
                src[idx + stride]
            } else {
                0.0
            };
            *v = 0.25 * lo + 0.5 * src[idx] + 0.25 * hi;
        });
    }
    Field { dims, factor, data }
}

/// The closed surface of `mask` (decimated to about `step_mm`), with vertices mapped by
/// `to_scene` from LPS mm to the scene frame (m). Returns the validated mesh and what
/// the validation repaired.
pub fn mask_surface(
    mask: &Mask,
    step_mm: f64,
    to_scene: impl Fn(&Vector3<f64>) -> Vector3<f64>,
) -> Result<(TriMesh, RepairReport), MeshError> {
    let f = field(mask, step_mm);
    let d = f.dims;
    let value = |p: &Vector3<f64>| -> f64 {
        // p in coarse node coordinates; outside the grid the mask is empty.
        let mut i0 = [0usize; 3];
        let mut w = [0f64; 3];
        for a in 0..3 {
            if !(p[a] >= 0.0 && p[a] <= (d[a] - 1) as f64) {
                return 0.5;
            }
            let b = (p[a].floor() as usize).min(d[a].saturating_sub(2));
            i0[a] = b;
            w[a] = p[a] - b as f64;
        }
        let mut acc = 0.0;
        for c in 0..8usize {
            let mut wt = 1.0;
            let mut ijk = i0;
            for a in 0..3 {
                if c >> a & 1 == 1 {
                    if d[a] > 1 {
                        ijk[a] += 1;
                    }
                    wt *= w[a];
                } else {
                    wt *= 1.0 - w[a];
                }
            }
            acc += wt * f.data[(ijk[2] * d[1] + ijk[1]) * d[0] + ijk[0]] as f64;
        }
        // Keep the level set off the grid nodes so that no two edge vertices of
        // the marching tetrahedra come within the mesh validation's weld distance.
        let v = 0.5 - acc;
        if v.abs() < 0.01 {
            0.01f64.copysign(v)
        } else {
            v
        }
    };
    let hi = Vector3::new((d[0] - 1) as f64, (d[1] - 1) as f64, (d[2] - 1) as f64);
    let raw = marching_tetrahedra(value, Vector3::zeros(), hi, 1.0);
    // Coarse node (a, b, c) is the centre of its block of fine voxels.
    let g = &mask.grid;
    let to_fine = |v: &[f64; 3]| {
        Vector3::from_fn(|a, _| v[a] * f.factor[a] as f64 + (f.factor[a] as f64 - 1.0) / 2.0)
    };
    let mapped = RawMesh {
        vertices: raw
            .vertices
            .iter()
            .map(|v| {
                let p = to_scene(&g.to_lps(&to_fine(v)));
                [p.x, p.y, p.z]
            })
            .collect(),
        polygons: raw.polygons,
    };
    TriMesh::from_raw(
        &mapped,
        &MeshLoadOptions {
            units: MeshUnits::Metres,
            ..MeshLoadOptions::default()
        },
    )
}
