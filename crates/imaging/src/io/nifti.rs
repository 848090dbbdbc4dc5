//! NIfTI-1 volumes (`.nii`, `.nii.gz`) through the `nifti` crate. The voxel-to-world
//! transform is the sform when `sform_code > 0`, else the qform when `qform_code > 0`,
//! else the pixel sizes alone; NIfTI world coordinates are RAS and are converted to LPS
//! (`x_LPS = -x_RAS`, `y_LPS = -y_RAS`). `scl_slope`/`scl_inter` are applied when the
//! slope is non-zero.

use super::ImportError;
use crate::volume::{Grid, Volume};
use nalgebra::{Matrix3, Vector3};
use nifti::{NiftiObject, ReaderOptions};
use std::path::Path;

/// Reads a NIfTI-1 volume (3D, or 4D with one volume).
pub fn read_nifti(path: &Path) -> Result<Volume, ImportError> {
    let bad = |m: String| ImportError::Format {
        path: path.to_path_buf(),
        message: format!("NIfTI: {m}"),
    };
    let obj = ReaderOptions::new()
        .read_file(path)
        .map_err(|e| bad(e.to_string()))?;
    let h = obj.header().clone();
    let nd = h.dim[0] as usize;
    if !(3..=4).contains(&nd) || (nd == 4 && h.dim[4] > 1) {
        return Err(bad(format!(
            "dim {:?}: a 3D scalar volume is expected",
            &h.dim[..nd.min(7) + 1]
        )));
    }
    let dims = [h.dim[1] as usize, h.dim[2] as usize, h.dim[3] as usize];
    // Voxel -> RAS (mm): columns are spacing * direction.
    let (m, t) = if h.sform_code > 0 {
        let r = |row: [f32; 4]| [row[0] as f64, row[1] as f64, row[2] as f64, row[3] as f64];
        let (x, y, z) = (r(h.srow_x), r(h.srow_y), r(h.srow_z));
        (
            Matrix3::new(x[0], x[1], x[2], y[0], y[1], y[2], z[0], z[1], z[2]),
            Vector3::new(x[3], y[3], z[3]),
        )
    } else {
        let sp = Vector3::new(h.pixdim[1] as f64, h.pixdim[2] as f64, h.pixdim[3] as f64).abs();
        let rot = if h.qform_code > 0 {
            let (b, c, d) = (h.quatern_b as f64, h.quatern_c as f64, h.quatern_d as f64);
            let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
            let q =
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(a, b, c, d));
            let mut r = *q.to_rotation_matrix().matrix();
            if h.pixdim[0] < 0.0 {
                r.set_column(2, &(-r.column(2)));
            }
            r
        } else {
            Matrix3::identity()
        };
        let t = if h.qform_code > 0 {
            Vector3::new(h.quatern_x as f64, h.quatern_y as f64, h.quatern_z as f64)
        } else {
            Vector3::zeros()
        };
        (rot * Matrix3::from_diagonal(&sp), t)
    };
    let flip = Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0));
    let m = flip * m;
    let spacing = [m.column(0).norm(), m.column(1).norm(), m.column(2).norm()];
    if spacing.iter().any(|s| s.is_nan() || *s <= 0.0) {
        return Err(bad("a voxel axis has zero length".into()));
    }
    let direction = Matrix3::from_columns(&[
        m.column(0) / spacing[0],
        m.column(1) / spacing[1],
        m.column(2) / spacing[2],
    ]);
    let grid = Grid {
        dims,
        spacing,
        origin: flip * t,
        direction,
    };
    grid.validate().map_err(bad)?;
    let raw: Vec<f32> = obj
        .into_volume()
        .into_nifti_typed_data::<f32>()
        .map_err(|e| bad(e.to_string()))?;
    if raw.len() < grid.len() {
        return Err(bad(format!(
            "{} values, {} expected",
            raw.len(),
            grid.len()
        )));
    }
    let (slope, inter) = (h.scl_slope, h.scl_inter);
    let data = raw[..grid.len()]
        .iter()
        .map(|&v| {
            if slope != 0.0 && slope.is_finite() {
                v * slope + inter
            } else {
                v
            }
        })
        .collect();
    Ok(Volume { grid, data })
}

/// Writes `vol` as an uncompressed NIfTI-1 file (float32, sform and qform codes 1 =
/// scanner, RAS world coordinates as NIfTI requires). Used to make test data and to hand
/// volumes to NIfTI tools.
pub fn write_nifti(vol: &Volume, path: &Path) -> Result<(), ImportError> {
    let g = &vol.grid;
    let flip = Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0));
    let m = flip * g.direction * Matrix3::from_diagonal(&Vector3::from(g.spacing));
    let t = flip * g.origin;
    let mut h = vec![0u8; 352];
    let put_i16 =
        |h: &mut Vec<u8>, off: usize, v: i16| h[off..off + 2].copy_from_slice(&v.to_le_bytes());
    let put_f32 =
        |h: &mut Vec<u8>, off: usize, v: f32| h[off..off + 4].copy_from_slice(&v.to_le_bytes());
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    let dims = [
        3i16,
        g.dims[0] as i16,
        g.dims[1] as i16,
        g.dims[2] as i16,
        1,
        1,
        1,
        1,
    ];
    for (i, d) in dims.iter().enumerate() {
        put_i16(&mut h, 40 + 2 * i, *d);
    }
    put_i16(&mut h, 70, 16); // datatype float32
    put_i16(&mut h, 72, 32); // bitpix
    // qform: the rotation part of the affine (handedness in qfac).
    let mut r = flip * g.direction;
    let qfac = if r.determinant() < 0.0 {
        r.set_column(2, &(-r.column(2)));
        -1.0
    } else {
        1.0
    };
    let pixdim = [
        qfac,
        g.spacing[0] as f32,
        g.spacing[1] as f32,
        g.spacing[2] as f32,
        0.0,
        0.0,
        0.0,
        0.0,
    ];
    for (i, p) in pixdim.iter().enumerate() {
        put_f32(&mut h, 76 + 4 * i, *p);
    }
    put_f32(&mut h, 108, 352.0); // vox_offset
    put_f32(&mut h, 112, 1.0); // scl_slope
    h[123] = 2; // xyzt_units: mm
    put_i16(&mut h, 252, 1); // qform_code
    put_i16(&mut h, 254, 1); // sform_code
    let q = nalgebra::UnitQuaternion::from_matrix(&r);
    let q = if q.w < 0.0 {
        -q.into_inner()
    } else {
        q.into_inner()
    };
    for (i, v) in [q.i, q.j, q.k, t.x, t.y, t.z].iter().enumerate() {
        put_f32(&mut h, 256 + 4 * i, *v as f32);
    }
    for row in 0..3 {
        for c in 0..3 {
            put_f32(&mut h, 280 + 16 * row + 4 * c, m[(row, c)] as f32);
        }
        put_f32(&mut h, 280 + 16 * row + 12, t[row] as f32);
    }
    h[344..348].copy_from_slice(b"n+1\0");
    for v in &vol.data {
        h.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, h).map_err(super::io_err(path))
}
