//! A synthetic CT of the MIRD-5 phantom, for tests, benchmarks and demonstrations.
//!
//! The phantom's analytic structures (`collision::phantom`, its frame is LPS in metres,
//! here used in mm) get the CT numbers of `PATIENT.md`: air -1000, lung -850, soft
//! tissue and heart +40, bone (ribs, spine, scapulae) +700, an optional nodule +30 and a
//! couch under the back like the scene's default table (`|x| <= 230 mm`, `100 <= y <=
//! 170 mm`): two 3 mm carbon-fibre shells (+200 HU) around a foam core (-900 HU). Each voxel averages `supersample^3` point
//! samples (partial volume), then Gaussian noise is added. Voxels outside the circular
//! reconstruction field of view (diameter `fov_diameter_mm`, centred on the bore axis)
//! hold the padding value -3024 HU, as scanners write them.

use crate::thorax_phantom::Thorax;
use crate::volume::{Grid, Volume};
use collision::phantom::{inside_lung, inside_rib, inside_trunk};
use kinematics::rng::SplitMix64;
use nalgebra::Vector3;
use rayon::prelude::*;

/// HU written outside the reconstruction field of view.
pub const PADDING_HU: f32 = -3024.0;

/// Settings of the synthetic CT.
#[derive(Clone, Debug)]
pub struct SynthCt {
    /// Voxel spacing (mm).
    pub spacing_mm: [f64; 3],
    /// Half width of the square image in x and y (mm), centred on the bore axis.
    pub half_width_mm: f64,
    /// z range of the slice centres (mm, phantom frame: 0 = base of the trunk).
    pub z_range_mm: [f64; 2],
    /// Diameter of the reconstruction field of view (mm); voxels beyond it are padding.
    pub fov_diameter_mm: f64,
    /// Standard deviation of the Gaussian noise (HU).
    pub noise_hu: f64,
    /// Whether the couch is in the image.
    pub couch: bool,
    /// A spherical nodule (centre LPS mm, radius mm), also written to the label map as 1.
    pub nodule: Option<([f64; 3], f64)>,
    /// Point samples per voxel and axis (partial-volume averaging).
    pub supersample: usize,
    /// Noise seed.
    pub seed: u64,
    /// Thoracic detail: airways, a vessel tree, a fissure and a bulla
    /// ([`crate::thorax_phantom`]); `None` (the default): the plain MIRD phantom.
    pub thorax: Option<std::sync::Arc<Thorax>>,
}

impl Default for SynthCt {
    fn default() -> Self {
        Self {
            spacing_mm: [2.5, 2.5, 2.5],
            half_width_mm: 250.0,
            z_range_mm: [300.0, 690.0],
            fov_diameter_mm: 380.0,
            noise_hu: 15.0,
            couch: true,
            nodule: Some(([-85.0, -30.0, 570.0], 5.0)),
            supersample: 2,
            seed: 7,
            thorax: None,
        }
    }
}

/// Whether a point (LPS mm, phantom frame) is in any MIRD bone (ribs, spine, scapulae).
pub fn inside_bone_mm(p: &Vector3<f64>) -> bool {
    let m = p * 1e-3;
    let (x, y, z) = (p.x / 10.0, p.y / 10.0, p.z / 10.0);
    let spine = (x / 2.0).powi(2) + ((y - 5.5) / 2.5).powi(2) <= 1.0 && (22.0..=70.0).contains(&z);
    let scap = (x / 17.0).powi(2) + (y / 9.8).powi(2) >= 1.0
        && (x / 19.0).powi(2) + (y / 9.8).powi(2) <= 1.0
        && y > 0.0
        && (0.25..=1.25).contains(&(y / x.abs().max(1e-9)))
        && (50.9..=67.3).contains(&z);
    spine || scap || inside_rib(&m, 0)
}

/// The analytic CT number (HU) of the phantom at a point (LPS mm), without noise.
pub fn phantom_hu(p: &Vector3<f64>, o: &SynthCt) -> f32 {
    let m = p * 1e-3;
    if let Some((c, r)) = o.nodule
        && (p - Vector3::from(c)).norm() <= r
    {
        return 30.0;
    }
    if inside_trunk(&m) {
        let lung = inside_lung(&m, true) || inside_lung(&m, false);
        if inside_bone_mm(p) {
            700.0
        } else if let Some(hu) = o.thorax.as_ref().and_then(|t| t.hu(p, lung)) {
            hu
        } else if lung {
            -850.0
        } else {
            // Soft tissue and the heart (blood) have the same CT number.
            40.0
        }
    } else if o.couch && p.x.abs() <= 230.0 && (100.0..=170.0).contains(&p.y) {
        // Carbon-fibre shells (3 mm) around a foam core.
        if p.y <= 103.0 || p.y >= 167.0 {
            200.0
        } else {
            -900.0
        }
    } else {
        -1000.0
    }
}

/// Generates the CT and its label map (1 = nodule, 0 elsewhere).
pub fn mird_ct(o: &SynthCt) -> (Volume, Volume) {
    let s = o.spacing_mm;
    let n = |a: usize| ((2.0 * o.half_width_mm) / s[a]).round().max(1.0) as usize;
    let nz = ((o.z_range_mm[1] - o.z_range_mm[0]) / s[2]).round() as usize + 1;
    let grid = Grid::axis_aligned(
        [n(0), n(1), nz],
        s,
        [
            -o.half_width_mm + s[0] / 2.0,
            -o.half_width_mm + s[1] / 2.0,
            o.z_range_mm[0],
        ],
    );
    let plane = grid.dims[0] * grid.dims[1];
    let mut ct = Volume::filled(grid.clone(), 0.0);
    let mut labels = Volume::filled(grid.clone(), 0.0);
    let ss = o.supersample.max(1);
    let r_fov = o.fov_diameter_mm / 2.0;
    ct.data
        .par_chunks_mut(plane)
        .zip(labels.data.par_chunks_mut(plane))
        .enumerate()
        .for_each(|(k, (slice, lab))| {
            let mut rng = SplitMix64::new(o.seed ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            for (idx, v) in slice.iter_mut().enumerate() {
                let (i, j) = (idx % grid.dims[0], idx / grid.dims[0]);
                let c = grid.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
                if c.x.hypot(c.y) > r_fov {
                    *v = PADDING_HU;
                    continue;
                }
                let mut acc = 0.0;
                for a in 0..ss {
                    for b in 0..ss {
                        for d in 0..ss {
                            let off = |t: usize, sp: f64| ((t as f64 + 0.5) / ss as f64 - 0.5) * sp;
                            let p = c + Vector3::new(off(a, s[0]), off(b, s[1]), off(d, s[2]));
                            acc += phantom_hu(&p, o);
                        }
                    }
                }
                let g = rng.normal();
                *v = acc / (ss * ss * ss) as f32 + (g * o.noise_hu) as f32;
                if let Some((nc, r)) = o.nodule
                    && (c - Vector3::from(nc)).norm() <= r
                {
                    lab[idx] = 1.0;
                }
            }
        });
    (ct, labels)
}
