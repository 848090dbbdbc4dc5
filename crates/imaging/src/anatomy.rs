//! Automatic thoracic structures from the CT itself, by classical image processing (no
//! learned model): what a radiologist keeps the needle away from.
//!
//! Every structure is a named mask on the CT grid ([`Anatomy::structures`]). The
//! methods, on an axial scan (slices along z; anything else is refused with a note):
//!
//! - **airways** (trachea and bronchi): air (`HU < airway_hu`, -950) grown slice by
//!   slice downward from a seed, the highest compact air region (0.8-8 cm^2) within 25
//!   mm of the body's midline found on three consecutive slices. A region of a slice
//!   joins when it overlaps the airway of the slice above; *leak control*: a region more
//!   than 2.5 x (+ 2 cm^2) the area it grew from is a leak into the lung and stops that
//!   branch.
//! - **mediastinum** (with the heart, great vessels and esophagus inside it): per slice
//!   and image row, the body between the medial edges of the right and left lung
//!   fields, extended forward to the chest wall (`chest_wall_mm` from the skin) or bone
//!   and back to bone; and the soft tissue within `peritracheal_mm` of the airways (the
//!   superior mediastinum and the root of the neck, where no lung bounds it).
//! - **vessels** in the lung fields (the lungs closed by 6 mm, which closes the channels
//!   hilar vessels cut into them, with their holes filled):
//!   multi-scale Hessian vesselness (Frangi: `alpha = beta = 0.5`, `c` = `vessel_c`
//!   HU, scale-normalised by sigma^2; no scale below 0.6 x the coarsest voxel spacing,
//!   where the sampling itself looks tubular) on the voxels brighter than
//!   `vessel_min_hu` at least 3 mm inside the lung fields (at the pleura the chest wall
//!   and ribs answer the filter); a voxel with more tube than plate response
//!   is vessel above `vessel_threshold`; its diameter is `DIAMETER_PER_SIGMA` x the
//!   scale of the strongest response (calibrated on [`crate::thorax_phantom`]). Two masks:
//!   `vessels >= 3 mm` and `vessels 1.5-3 mm`.
//! - **fissures**: Hessian plate-ness (bright sheet: `|l2| << |l3|`, `l3 < 0`) at
//!   `fissure_sigma_mm` on lung voxels (3 mm inside) brighter than the lung's median +
//!   40 HU and not within 2 mm of a vessel; sheets of at least `fissure_min_ml`.
//! - **emphysema** (lung voxels below `emphysema_hu`, -950, not airway) and **bullae**
//!   (its 6-connected clusters of at least `bulla_min_ml`, 1 ml).
//! - **sternum**: bone within 30 mm of the midline in front of the lungs; **ITA
//!   corridor**: the soft tissue of the anterior chest wall (in front of the lung
//!   field, within 40 mm of the skin) from the sternal edge to `ita_width_mm` (20 mm)
//!   lateral of it, on each side; the sternal edge is the sternum's half-width, or 15
//!   mm from the midline on slices without a visible sternum.
//! - **scapulae**: bone behind the lungs' centre, more than 50 mm from the midline and
//!   more than 12 mm (in-plane box) from the lung fields (outside the rib cage).
//! - **spinal canal**: soft tissue enclosed in-plane by the bone within 30 mm of the
//!   posterior midline (holes of that bone, at least 0.3 cm^2).
//! - **intercostal bundles**: the soft tissue up to `intercostal_mm` (4 mm) below (toward
//!   the feet) each rib voxel; ribs are the bone within 35 mm (in-plane box) of a lung
//!   field, more than 30 mm from the midline, not scapula or sternum.
//!
//! Limits: thresholds assume unenhanced or enhanced CT in HU with lung windows of
//! ordinary noise; the mediastinum by rows overreaches into a lung's medial recess
//! where the other lung has no voxel in that row, and misses the anterior mediastinum
//! where neither lung reaches; vessels touching the mediastinum (hilar) are cut at the
//! lung field; fissures on thick (5 mm) slices are mostly invisible; the ITA corridor is
//! a band, not the artery; a spinal canal whose arch is open on every slice is not found.

use crate::morph::{box_filter, components, fill_holes_2d, keep_components};
use crate::risk::{RiskStructure, Rule, StructureRules};
use crate::segment::Segmentation;
use crate::volume::{Grid, Mask, Volume};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Vessel diameter (mm) per mm of the scale of the strongest vesselness response (the
/// phantom's calibration: a cylinder of diameter d peaks near sigma = d / 2.8).
pub const DIAMETER_PER_SIGMA: f64 = 2.8;

/// Settings of [`thoracic_structures`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnatomyOptions {
    /// Whether the structures are found at all. Default true.
    pub enabled: bool,
    /// Airway lumen threshold (HU). Default -950.
    pub airway_hu: f32,
    /// How far from the skin the chest wall ends the mediastinum forward (mm). Default 10.
    pub chest_wall_mm: f64,
    /// Soft tissue this close to the airways is mediastinum (mm). Default 15.
    pub peritracheal_mm: f64,
    /// Vesselness scales (mm). Default [0.6, 1.0, 1.6, 2.5].
    pub vessel_scales_mm: Vec<f64>,
    /// Vesselness threshold (0..1). Default 0.15.
    pub vessel_threshold: f32,
    /// Darkest voxel that may be vessel (HU). Default -650.
    pub vessel_min_hu: f32,
    /// Frangi's structure constant (HU, after sigma^2 scaling). Default 60.
    pub vessel_c: f32,
    /// Fissure scale (mm). Default 1.0.
    pub fissure_sigma_mm: f64,
    /// Plate-ness threshold (0..1). Default 0.35.
    pub fissure_threshold: f32,
    /// Smallest fissure sheet (ml). Default 0.5.
    pub fissure_min_ml: f64,
    /// Emphysema threshold (HU). Default -950.
    pub emphysema_hu: f32,
    /// Smallest bulla (ml). Default 1.
    pub bulla_min_ml: f64,
    /// Width of the parasternal ITA corridor from the sternal edge (mm). Default 20.
    pub ita_width_mm: f64,
    /// Height of the intercostal bundle under each rib (mm). Default 4.
    pub intercostal_mm: f64,
}

impl Default for AnatomyOptions {
    fn default() -> Self {
        Self {
            enabled: true,
            airway_hu: -950.0,
            chest_wall_mm: 10.0,
            peritracheal_mm: 15.0,
            vessel_scales_mm: vec![0.6, 1.0, 1.6, 2.5],
            vessel_threshold: 0.15,
            vessel_min_hu: -650.0,
            vessel_c: 60.0,
            fissure_sigma_mm: 1.0,
            fissure_threshold: 0.35,
            fissure_min_ml: 0.5,
            emphysema_hu: -950.0,
            bulla_min_ml: 1.0,
            ita_width_mm: 20.0,
            intercostal_mm: 4.0,
        }
    }
}

/// The structures' names, as the planner and the report use them.
pub mod names {
    /// Trachea and bronchi.
    pub const AIRWAYS: &str = "airways";
    /// Mediastinum with the heart, great vessels and esophagus.
    pub const MEDIASTINUM: &str = "mediastinum";
    /// Pulmonary vessels of 3 mm or more.
    pub const VESSELS_LARGE: &str = "vessels >= 3 mm";
    /// Pulmonary vessels of 1.5 to 3 mm.
    pub const VESSELS_SMALL: &str = "vessels 1.5-3 mm";
    /// Fissures.
    pub const FISSURES: &str = "fissures";
    /// Emphysema (voxels below the threshold).
    pub const EMPHYSEMA: &str = "emphysema";
    /// Bullae.
    pub const BULLAE: &str = "bullae";
    /// Sternum.
    pub const STERNUM: &str = "sternum";
    /// The parasternal internal-thoracic-artery corridor.
    pub const ITA_CORRIDOR: &str = "ITA corridor";
    /// Scapulae.
    pub const SCAPULAE: &str = "scapulae";
    /// Spinal canal.
    pub const SPINAL_CANAL: &str = "spinal canal";
    /// Intercostal bundles under the ribs.
    pub const INTERCOSTAL: &str = "intercostal bundles";
}

/// A found structure.
#[derive(Clone, Debug)]
pub struct Found {
    /// Its name (see [`names`]).
    pub name: &'static str,
    /// Its voxels.
    pub mask: Mask,
}

/// The thoracic structures of a CT.
#[derive(Clone, Debug, Default)]
pub struct Anatomy {
    /// The structures, in the order of [`names`] (absent ones are empty masks).
    pub structures: Vec<Found>,
    /// What could not be found, and why.
    pub notes: Vec<String>,
    /// Seconds per step.
    pub timings: Vec<(&'static str, f64)>,
}

impl Anatomy {
    /// The mask of a structure by name.
    pub fn get(&self, name: &str) -> Option<&Mask> {
        self.structures
            .iter()
            .find(|s| s.name == name)
            .map(|s| &s.mask)
    }

    /// One line per structure: its volume.
    pub fn summary(&self) -> String {
        self.structures
            .iter()
            .map(|s| format!("{} {:.1} ml", s.name, s.mask.volume_mm3() / 1000.0))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// The planner's structures from the anatomy (structures without a voxel are left out).
pub fn anatomy_structures(a: &Anatomy, r: &StructureRules) -> Vec<RiskStructure> {
    let rule = |name: &str| -> Option<(Rule, f64)> {
        Some(match name {
            names::MEDIASTINUM => (Rule::Hard, r.mediastinum_mm),
            names::AIRWAYS => (Rule::Hard, r.airways_mm),
            names::VESSELS_LARGE => (Rule::Hard, r.vessels_mm),
            names::VESSELS_SMALL => (Rule::Soft, 0.0),
            names::FISSURES => (Rule::Fissure, r.fissures_mm),
            names::BULLAE => (Rule::Hard, r.bullae_mm),
            names::EMPHYSEMA => (Rule::Soft, 0.0),
            names::ITA_CORRIDOR | names::INTERCOSTAL => (Rule::Hard, 0.0),
            names::SPINAL_CANAL => (Rule::Hard, r.spinal_canal_mm),
            // Bone: the planner's bone clearance covers them.
            _ => return None,
        })
    };
    a.structures
        .iter()
        .filter(|s| s.mask.data.contains(&1))
        .filter_map(|s| {
            let (rule, clearance_mm) = rule(s.name)?;
            Some(RiskStructure {
                name: s.name.to_string(),
                mask: s.mask.clone(),
                clearance_mm,
                rule,
                automatic: true,
            })
        })
        .collect()
}

/// Voxel geometry of an axial scan: LPS x of column i, y of row j, z of slice k.
struct Axial {
    dims: [usize; 3],
    sp: [f64; 3],
    x0: f64,
    dx: f64,
    y0: f64,
    dy: f64,
    /// +1 when k increases toward the head.
    kz: f64,
}

impl Axial {
    fn of(g: &Grid) -> Option<Axial> {
        let d = &g.direction;
        if d[(0, 0)].abs() < 0.99 || d[(1, 1)].abs() < 0.99 || d[(2, 2)].abs() < 0.99 {
            return None;
        }
        Some(Axial {
            dims: g.dims,
            sp: g.spacing,
            x0: g.origin.x,
            dx: d[(0, 0)].signum() * g.spacing[0],
            y0: g.origin.y,
            dy: d[(1, 1)].signum() * g.spacing[1],
            kz: d[(2, 2)].signum(),
        })
    }
    fn x(&self, i: usize) -> f64 {
        self.x0 + self.dx * i as f64
    }
    fn y(&self, j: usize) -> f64 {
        self.y0 + self.dy * j as f64
    }
    fn plane(&self) -> usize {
        self.dims[0] * self.dims[1]
    }
    fn vox_ml(&self) -> f64 {
        self.sp.iter().product::<f64>() * 1e-3
    }
    /// In-plane box radius (voxels) of `mm`.
    fn r(&self, mm: f64) -> [usize; 3] {
        [
            (mm / self.sp[0]).round() as usize,
            (mm / self.sp[1]).round() as usize,
            0,
        ]
    }
}

/// Finds the structures of `ct` given its segmentation.
pub fn thoracic_structures(ct: &Volume, seg: &Segmentation, o: &AnatomyOptions) -> Anatomy {
    let mut a = Anatomy::default();
    let empty = |name| Found {
        name,
        mask: Mask::empty(ct.grid.clone()),
    };
    let all = [
        names::AIRWAYS,
        names::MEDIASTINUM,
        names::VESSELS_LARGE,
        names::VESSELS_SMALL,
        names::FISSURES,
        names::EMPHYSEMA,
        names::BULLAE,
        names::STERNUM,
        names::ITA_CORRIDOR,
        names::SCAPULAE,
        names::SPINAL_CANAL,
        names::INTERCOSTAL,
    ];
    if !o.enabled {
        return a;
    }
    let Some(ax) = Axial::of(&ct.grid) else {
        a.notes
            .push("not an axial scan: no automatic structures (give them as files)".into());
        a.structures = all.iter().map(|n| empty(n)).collect();
        return a;
    };
    let mut clock = std::time::Instant::now();
    let mut lap = |a: &mut Anatomy, name| {
        a.timings.push((name, clock.elapsed().as_secs_f64()));
        clock = std::time::Instant::now();
    };
    let dims = ct.grid.dims;
    // The lung fields: the lungs closed by 6 mm (vessels that enter from the hilum cut
    // channels into the lung mask that no slice encloses) with their holes filled.
    let r6: [usize; 3] = std::array::from_fn(|a| (6.0 / ax.sp[a]).round() as usize);
    let pad: [usize; 3] = std::array::from_fn(|a| r6[a] + 1);
    let closed = match bbox(&seg.lungs.data, dims, pad) {
        Some(b) => in_box(&seg.lungs.data, dims, &b, |m, d| {
            box_filter(&box_filter(m, d, r6, false), d, r6, true)
        }),
        None => vec![0u8; seg.lungs.data.len()],
    };
    let mut field: Vec<u8> = closed
        .iter()
        .zip(&seg.lungs.data)
        .zip(&seg.body.data)
        .map(|((c, l), b)| (c | l) & b)
        .collect();
    fill_holes_2d(&mut field, dims);
    let mid = midlines(&ax, &seg.body.data);
    lap(&mut a, "lung fields");
    let (airways, note) = airways(ct, &ax, &seg.body.data, &mid, o);
    a.notes.extend(note);
    lap(&mut a, names::AIRWAYS);
    let mediastinum = mediastinum(&ax, seg, &field, &airways, &mid, o);
    lap(&mut a, names::MEDIASTINUM);
    let (large, small, fissures) = vessels_and_fissures(ct, &ax, &field, &airways, o);
    lap(&mut a, "vessels and fissures");
    let (emph, bullae) = emphysema(ct, &ax, &field, &airways, o);
    lap(&mut a, "emphysema and bullae");
    let (sternum, ita) = sternum_and_ita(&ax, seg, &field, &mid, o);
    lap(&mut a, "sternum and ITA corridor");
    let (scap, canal, bundles) = bones(&ax, seg, &field, &sternum, &mid, o);
    lap(&mut a, "scapulae, canal, intercostal");
    for (name, data) in [
        (names::AIRWAYS, airways),
        (names::MEDIASTINUM, mediastinum),
        (names::VESSELS_LARGE, large),
        (names::VESSELS_SMALL, small),
        (names::FISSURES, fissures),
        (names::EMPHYSEMA, emph),
        (names::BULLAE, bullae),
        (names::STERNUM, sternum),
        (names::ITA_CORRIDOR, ita),
        (names::SCAPULAE, scap),
        (names::SPINAL_CANAL, canal),
        (names::INTERCOSTAL, bundles),
    ] {
        let explained = a.notes.iter().any(|n| n.starts_with(name));
        if !data.contains(&1) && name != names::EMPHYSEMA && name != names::BULLAE && !explained {
            a.notes.push(format!("{name}: none found"));
        }
        a.structures.push(Found {
            name,
            mask: Mask {
                grid: ct.grid.clone(),
                data,
            },
        });
    }
    a
}

/// The body's midline x per slice (midpoint of its x extent; NaN without body).
fn midlines(ax: &Axial, body: &[u8]) -> Vec<f64> {
    body.par_chunks(ax.plane())
        .map(|s| {
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for (p, &v) in s.iter().enumerate() {
                if v != 0 {
                    let x = ax.x(p % ax.dims[0]);
                    lo = lo.min(x);
                    hi = hi.max(x);
                }
            }
            (lo + hi) / 2.0
        })
        .collect()
}

/// 4-connected components of one slice: labels (0 = none) and sizes.
fn components_2d(mask: &[u8], nx: usize, ny: usize) -> (Vec<u32>, Vec<usize>) {
    let (l, s) = components(mask, [nx, ny, 1]);
    (l, s)
}

fn airways(
    ct: &Volume,
    ax: &Axial,
    body: &[u8],
    mid: &[f64],
    o: &AnatomyOptions,
) -> (Vec<u8>, Option<String>) {
    let [nx, ny, nz] = ax.dims;
    let plane = ax.plane();
    let cm2 = 100.0 / (ax.sp[0] * ax.sp[1]);
    let air: Vec<u8> = ct
        .data
        .par_iter()
        .zip(body)
        .map(|(&v, &b)| (b == 1 && v < o.airway_hu && v > -1500.0) as u8)
        .collect();
    let mut out = vec![0u8; ct.data.len()];
    // Slices from the head down.
    let order: Vec<usize> = if ax.kz > 0.0 {
        (0..nz).rev().collect()
    } else {
        (0..nz).collect()
    };
    let candidates = |k: usize| -> Vec<Vec<usize>> {
        let s = &air[k * plane..(k + 1) * plane];
        let (lab, sizes) = components_2d(s, nx, ny);
        let mut groups: Vec<Vec<usize>> = vec![Vec::new(); sizes.len()];
        for (p, &l) in lab.iter().enumerate() {
            if l > 0 {
                groups[l as usize - 1].push(p);
            }
        }
        groups
            .into_iter()
            .filter(|g| {
                let area = g.len() as f64 / cm2;
                let cx = g.iter().map(|p| ax.x(p % nx)).sum::<f64>() / g.len() as f64;
                (0.8..=8.0).contains(&area) && (cx - mid[k]).abs() < 25.0
            })
            .collect()
    };
    // The seed: a compact midline air region on three consecutive slices.
    let mut seed = None;
    for w in order.windows(3) {
        let c: Vec<Vec<Vec<usize>>> = w.iter().map(|&k| candidates(k)).collect();
        if c.iter().all(|v| v.len() == 1) {
            seed = Some((w[0], c[0][0].clone()));
            break;
        }
    }
    let Some((k0, region)) = seed else {
        return (
            out,
            Some("airways: no trachea found (no compact midline air region)".into()),
        );
    };
    for &p in &region {
        out[k0 * plane + p] = 1;
    }
    let start = order.iter().position(|&k| k == k0).unwrap_or(0);
    let mut prev: Vec<u8> = out[k0 * plane..(k0 + 1) * plane].to_vec();
    let max_slices = (250.0 / ax.sp[2]).ceil() as usize;
    for &k in order.iter().skip(start + 1).take(max_slices) {
        let s = &air[k * plane..(k + 1) * plane];
        let (lab, sizes) = components_2d(s, nx, ny);
        let grown = box_filter(&prev, [nx, ny, 1], [1, 1, 0], false);
        // Each component's overlap with the airway above.
        let mut overlap = vec![0usize; sizes.len()];
        for p in 0..plane {
            if lab[p] > 0 && grown[p] == 1 {
                overlap[lab[p] as usize - 1] += 1;
            }
        }
        let parent_area = |_c: usize| prev.iter().filter(|&&v| v == 1).count();
        let mut next = vec![0u8; plane];
        let mut any = false;
        for (c, &n) in sizes.iter().enumerate() {
            if overlap[c] == 0 {
                continue;
            }
            // Leak: much larger than what it grew from.
            if n as f64 > 2.5 * parent_area(c) as f64 + 2.0 * cm2 {
                continue;
            }
            for p in 0..plane {
                if lab[p] as usize == c + 1 {
                    next[p] = 1;
                }
            }
            any = true;
        }
        if !any {
            break;
        }
        out[k * plane..(k + 1) * plane].copy_from_slice(&next);
        prev = next;
    }
    (out, None)
}

fn mediastinum(
    ax: &Axial,
    seg: &Segmentation,
    field: &[u8],
    airways: &[u8],
    mid: &[f64],
    o: &AnatomyOptions,
) -> Vec<u8> {
    let [nx, ny, _] = ax.dims;
    let plane = ax.plane();
    let body = &seg.body.data;
    let bone = &seg.bone.data;
    // Distance from the skin, in-plane: body eroded by the chest wall.
    let inner = box_filter(body, ax.dims, ax.r(o.chest_wall_mm), true);
    let mut out = vec![0u8; body.len()];
    out.par_chunks_mut(plane).enumerate().for_each(|(k, s)| {
        let m = mid[k];
        if !m.is_finite() {
            return;
        }
        let off = k * plane;
        let mut cols = vec![false; nx];
        for j in 0..ny {
            let (mut right, mut left) = (None::<usize>, None::<usize>);
            for i in 0..nx {
                if field[off + j * nx + i] == 1 {
                    if ax.x(i) < m {
                        right = Some(match right {
                            Some(r) if ax.x(r) > ax.x(i) => r,
                            _ => i,
                        });
                    } else if left.is_none_or(|l| ax.x(i) < ax.x(l)) {
                        left = Some(i);
                    }
                }
            }
            let (Some(r), Some(l)) = (right, left) else {
                continue;
            };
            let (lo, hi) = if r < l { (r, l) } else { (l, r) };
            for (i, col) in cols.iter_mut().enumerate().take(hi).skip(lo + 1) {
                let p = j * nx + i;
                if body[off + p] == 1 && field[off + p] == 0 && bone[off + p] == 0 {
                    s[p] = 1;
                    *col = true;
                }
            }
        }
        // Forward to the chest wall or bone and back to bone, column by column.
        for i in (0..nx).filter(|&i| cols[i]) {
            let rows: Vec<usize> = (0..ny).filter(|&j| s[j * nx + i] == 1).collect();
            let (Some(&a), Some(&b)) = (rows.first(), rows.last()) else {
                continue;
            };
            let mut grow = |range: Box<dyn Iterator<Item = usize>>| {
                for j in range {
                    let p = off + j * nx + i;
                    if bone[p] == 1 || inner[p] == 0 || field[p] == 1 {
                        break;
                    }
                    s[j * nx + i] = 1;
                }
            };
            grow(Box::new((0..a).rev()));
            grow(Box::new(b + 1..ny));
        }
    });
    // The tissue around the airways (superior mediastinum, root of the neck).
    let around = box_filter(airways, ax.dims, ax.r(o.peritracheal_mm), false);
    out.par_iter_mut().enumerate().for_each(|(p, v)| {
        if around[p] == 1 && body[p] == 1 && field[p] == 0 && bone[p] == 0 {
            *v = 1;
        }
        if airways[p] == 1 {
            *v = 0;
        }
    });
    out
}

/// Separable Gaussian smoothing of a sub-volume (sigma in voxels per axis; the edges
/// are clamped). Each pass adds whole rows or planes, which vectorises.
fn gaussian(data: &[f32], dims: [usize; 3], sigma: [f64; 3]) -> Vec<f32> {
    let [nx, ny, nz] = dims;
    let plane = nx * ny;
    let kernel = |s: f64| -> Vec<f32> {
        let r = (3.0 * s).ceil() as i64;
        let k: Vec<f32> = (-r..=r)
            .map(|t| (-(t * t) as f64 / (2.0 * s * s)).exp() as f32)
            .collect();
        let sum: f32 = k.iter().sum();
        k.iter().map(|v| v / sum).collect()
    };
    let mut cur = data.to_vec();
    if sigma[0] >= 0.3 && nx > 1 {
        let k = kernel(sigma[0]);
        let r = (k.len() / 2) as i64;
        cur.par_chunks_mut(nx).for_each(|row| {
            let src = row.to_vec();
            for (i, v) in row.iter_mut().enumerate() {
                let mut acc = 0.0;
                for (q, &w) in k.iter().enumerate() {
                    acc += w * src[(i as i64 + q as i64 - r).clamp(0, nx as i64 - 1) as usize];
                }
                *v = acc;
            }
        });
    }
    if sigma[1] >= 0.3 && ny > 1 {
        let k = kernel(sigma[1]);
        let r = (k.len() / 2) as i64;
        cur.par_chunks_mut(plane).for_each(|sl| {
            let src = sl.to_vec();
            for j in 0..ny {
                let out = &mut sl[j * nx..(j + 1) * nx];
                out.fill(0.0);
                for (q, &w) in k.iter().enumerate() {
                    let jj = (j as i64 + q as i64 - r).clamp(0, ny as i64 - 1) as usize;
                    for (o, s) in out.iter_mut().zip(&src[jj * nx..(jj + 1) * nx]) {
                        *o += w * s;
                    }
                }
            }
        });
    }
    if sigma[2] >= 0.3 && nz > 1 {
        let k = kernel(sigma[2]);
        let r = (k.len() / 2) as i64;
        let src = cur.clone();
        cur.par_chunks_mut(plane).enumerate().for_each(|(kk, out)| {
            out.fill(0.0);
            for (q, &w) in k.iter().enumerate() {
                let z = (kk as i64 + q as i64 - r).clamp(0, nz as i64 - 1) as usize;
                for (o, s) in out.iter_mut().zip(&src[z * plane..(z + 1) * plane]) {
                    *o += w * s;
                }
            }
        });
    }
    cur
}

/// Eigenvalues of a symmetric 3 x 3 matrix (closed form), sorted by absolute value.
fn eigen_sym(a: [f64; 6]) -> [f64; 3] {
    let [xx, yy, zz, xy, xz, yz] = a;
    let p1 = xy * xy + xz * xz + yz * yz;
    let mut e = if p1 < 1e-18 {
        [xx, yy, zz]
    } else {
        let q = (xx + yy + zz) / 3.0;
        let p2 = (xx - q).powi(2) + (yy - q).powi(2) + (zz - q).powi(2) + 2.0 * p1;
        let p = (p2 / 6.0).sqrt();
        let b = [
            (xx - q) / p,
            (yy - q) / p,
            (zz - q) / p,
            xy / p,
            xz / p,
            yz / p,
        ];
        let det = b[0] * (b[1] * b[2] - b[5] * b[5]) - b[3] * (b[3] * b[2] - b[5] * b[4])
            + b[4] * (b[3] * b[5] - b[1] * b[4]);
        let r = (det / 2.0).clamp(-1.0, 1.0);
        let phi = r.acos() / 3.0;
        let e1 = q + 2.0 * p * phi.cos();
        let e3 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
        [e1, 3.0 * q - e1 - e3, e3]
    };
    e.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
    e
}

/// The scale-normalised Hessian eigenvalues of a smoothed volume `s` (dims `d`, spacing
/// `sp` mm) at interior voxel `q`, by central differences.
fn hessian_at(s: &[f32], d: [usize; 3], sp: [f64; 3], q: [usize; 3], sigma: f64) -> [f64; 3] {
    let at = |a: i64, b: i64, c: i64| {
        let i = (q[0] as i64 + a).clamp(0, d[0] as i64 - 1) as usize;
        let j = (q[1] as i64 + b).clamp(0, d[1] as i64 - 1) as usize;
        let k = (q[2] as i64 + c).clamp(0, d[2] as i64 - 1) as usize;
        s[(k * d[1] + j) * d[0] + i] as f64
    };
    let [hx, hy, hz] = sp;
    let c0 = at(0, 0, 0);
    let xx = (at(1, 0, 0) - 2.0 * c0 + at(-1, 0, 0)) / (hx * hx);
    let yy = (at(0, 1, 0) - 2.0 * c0 + at(0, -1, 0)) / (hy * hy);
    let zz = (at(0, 0, 1) - 2.0 * c0 + at(0, 0, -1)) / (hz * hz);
    let xy = (at(1, 1, 0) - at(1, -1, 0) - at(-1, 1, 0) + at(-1, -1, 0)) / (4.0 * hx * hy);
    let xz = (at(1, 0, 1) - at(1, 0, -1) - at(-1, 0, 1) + at(-1, 0, -1)) / (4.0 * hx * hz);
    let yz = (at(0, 1, 1) - at(0, 1, -1) - at(0, -1, 1) + at(0, -1, -1)) / (4.0 * hy * hz);
    let s2 = sigma * sigma;
    eigen_sym([xx * s2, yy * s2, zz * s2, xy * s2, xz * s2, yz * s2])
}

/// Frangi's vesselness of bright tubes and a plate-ness of bright sheets.
fn tube_and_plate(l: [f64; 3], c_tube: f64, c_plate: f64) -> (f64, f64) {
    let [l1, l2, l3] = l;
    let s2 = l1 * l1 + l2 * l2 + l3 * l3;
    let tube = if l2 < 0.0 && l3 < 0.0 {
        let ra = l2.abs() / l3.abs();
        let rb = l1.abs() / (l2 * l3).abs().sqrt();
        (1.0 - (-ra * ra / 0.5).exp())
            * (-rb * rb / 0.5).exp()
            * (1.0 - (-s2 / (2.0 * c_tube * c_tube)).exp())
    } else {
        0.0
    };
    let plate = if l3 < 0.0 {
        let r = l2.abs() / l3.abs();
        (-r * r / (2.0 * 0.3 * 0.3)).exp() * (1.0 - (-l3 * l3 / (2.0 * c_plate * c_plate)).exp())
    } else {
        0.0
    };
    (tube, plate)
}

/// `f` applied to the part of `mask` inside the box `b` (the rest stays 0): morphology and
/// components on the lungs' box instead of the whole scan.
fn in_box(
    mask: &[u8],
    dims: [usize; 3],
    b: &[std::ops::Range<usize>; 3],
    f: impl Fn(&[u8], [usize; 3]) -> Vec<u8>,
) -> Vec<u8> {
    let sd = [b[0].len(), b[1].len(), b[2].len()];
    let plane = dims[0] * dims[1];
    let mut sub = vec![0u8; sd[0] * sd[1] * sd[2]];
    sub.par_chunks_mut(sd[0] * sd[1])
        .enumerate()
        .for_each(|(k, pl)| {
            for j in 0..sd[1] {
                let src = (k + b[2].start) * plane + (j + b[1].start) * dims[0] + b[0].start;
                pl[j * sd[0]..(j + 1) * sd[0]].copy_from_slice(&mask[src..src + sd[0]]);
            }
        });
    let r = f(&sub, sd);
    let mut out = vec![0u8; mask.len()];
    out.par_chunks_mut(plane).enumerate().for_each(|(k, pl)| {
        if !b[2].contains(&k) {
            return;
        }
        let kk = k - b[2].start;
        for j in 0..sd[1] {
            let dst = (j + b[1].start) * dims[0] + b[0].start;
            let src = (kk * sd[1] + j) * sd[0];
            pl[dst..dst + sd[0]].copy_from_slice(&r[src..src + sd[0]]);
        }
    });
    out
}

/// The bounding box (voxel ranges) of a mask, grown by `pad` voxels per axis.
fn bbox(mask: &[u8], dims: [usize; 3], pad: [usize; 3]) -> Option<[std::ops::Range<usize>; 3]> {
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    let plane = dims[0] * dims[1];
    for (idx, &v) in mask.iter().enumerate() {
        if v != 0 {
            let ijk = [idx % dims[0], idx / dims[0] % dims[1], idx / plane];
            for a in 0..3 {
                lo[a] = lo[a].min(ijk[a]);
                hi[a] = hi[a].max(ijk[a]);
            }
        }
    }
    (lo[0] != usize::MAX).then(|| {
        std::array::from_fn(|a| lo[a].saturating_sub(pad[a])..(hi[a] + pad[a] + 1).min(dims[a]))
    })
}

fn vessels_and_fissures(
    ct: &Volume,
    ax: &Axial,
    field: &[u8],
    airways: &[u8],
    o: &AnatomyOptions,
) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
    let n = ct.data.len();
    let (mut large, mut small, mut fiss) = (vec![0u8; n], vec![0u8; n], vec![0u8; n]);
    let pad = [
        (4.0 / ax.sp[0]).ceil() as usize,
        (4.0 / ax.sp[1]).ceil() as usize,
        (4.0 / ax.sp[2]).ceil() as usize,
    ];
    let Some(b) = bbox(field, ax.dims, pad) else {
        return (large, small, fiss);
    };
    let sd = [b[0].len(), b[1].len(), b[2].len()];
    let [nx, ny, _] = ax.dims;
    let sub_index = |i: usize, j: usize, k: usize| (k * sd[1] + j) * sd[0] + i;
    let full_index = |i: usize, j: usize, k: usize| {
        ((k + b[2].start) * ny + j + b[1].start) * nx + i + b[0].start
    };
    let mut sub = vec![0f32; sd[0] * sd[1] * sd[2]];
    sub.par_chunks_mut(sd[0] * sd[1])
        .enumerate()
        .for_each(|(k, s)| {
            for j in 0..sd[1] {
                for i in 0..sd[0] {
                    s[j * sd[0] + i] = ct.data[full_index(i, j, k)].max(-1024.0);
                }
            }
        });
    // The lung's median HU (for the fissure candidates).
    let mut lung_hu: Vec<f32> = ct
        .data
        .iter()
        .zip(field)
        .step_by(7)
        .filter(|(v, f)| **f == 1 && **v < -400.0)
        .map(|(v, _)| *v)
        .collect();
    let median = if lung_hu.is_empty() {
        -850.0
    } else {
        let m = lung_hu.len() / 2;
        *lung_hu.select_nth_unstable_by(m, f32::total_cmp).1
    };
    // Vessels are looked for 3 mm inside the lung fields: at the pleura the chest wall
    // and the ribs, bright beside dark lung, answer the tube filter too.
    let inner = box_filter(
        field,
        ax.dims,
        [
            (3.0 / ax.sp[0]).ceil() as usize,
            (3.0 / ax.sp[1]).ceil() as usize,
            (3.0 / ax.sp[2]).ceil() as usize,
        ],
        true,
    );
    let cand: Vec<(usize, usize, usize, bool)> = (0..sd[2])
        .into_par_iter()
        .flat_map_iter(|k| {
            let mut v = Vec::new();
            for j in 1..sd[1].saturating_sub(1) {
                for i in 1..sd[0].saturating_sub(1) {
                    if k == 0 || k + 1 >= sd[2] {
                        continue;
                    }
                    let f = full_index(i, j, k);
                    if field[f] == 1 && airways[f] == 0 {
                        let hu = sub[sub_index(i, j, k)];
                        let vessel = hu > o.vessel_min_hu && inner[f] == 1;
                        let fissure = hu > median + 40.0 && hu < -300.0 && inner[f] == 1;
                        if vessel || fissure {
                            v.push((i, j, k, vessel));
                        }
                    }
                }
            }
            v
        })
        .collect();
    let hessian = |s: &[f32], i: usize, j: usize, k: usize, sigma: f64| -> [f64; 3] {
        hessian_at(s, sd, ax.sp, [i, j, k], sigma)
    };
    // Best vesselness and its scale per candidate.
    // A scale finer than the voxels sees the sampling (a sheet cut by thick slices is a
    // stack of lines): no scale below 0.6 x the coarsest spacing.
    let finest = 0.6 * ax.sp.iter().cloned().fold(0.0, f64::max);
    let mut scales: Vec<f64> = o.vessel_scales_mm.iter().map(|s| s.max(finest)).collect();
    scales.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    let mut best = vec![(0f32, 0f32); cand.len()];
    let fissure_sigma = o.fissure_sigma_mm.max(finest);
    let mut reuse: Option<Vec<f32>> = None;
    // Scales of 2 voxels or more along an axis run on the volume halved along it (2-voxel
    // block means): a quarter to an eighth of the work, the same response.
    let halved = |f: [usize; 3]| -> (Vec<f32>, [usize; 3]) {
        let hd: [usize; 3] = std::array::from_fn(|a| sd[a].div_ceil(f[a]));
        let mut out = vec![0f32; hd[0] * hd[1] * hd[2]];
        out.par_chunks_mut(hd[0] * hd[1])
            .enumerate()
            .for_each(|(k, pl)| {
                for j in 0..hd[1] {
                    for i in 0..hd[0] {
                        let (mut acc, mut n) = (0.0f32, 0.0f32);
                        for c in k * f[2]..((k + 1) * f[2]).min(sd[2]) {
                            for b in j * f[1]..((j + 1) * f[1]).min(sd[1]) {
                                for a in i * f[0]..((i + 1) * f[0]).min(sd[0]) {
                                    acc += sub[sub_index(a, b, c)];
                                    n += 1.0;
                                }
                            }
                        }
                        pl[j * hd[0] + i] = acc / n;
                    }
                }
            });
        (out, hd)
    };
    for &sigma in &scales {
        let f: [usize; 3] = std::array::from_fn(|a| if sigma >= 2.0 * ax.sp[a] { 2 } else { 1 });
        let (vol, vd) = if f == [1, 1, 1] {
            (sub.clone(), sd)
        } else {
            halved(f)
        };
        let vsp: [f64; 3] = std::array::from_fn(|a| ax.sp[a] * f[a] as f64);
        let s = gaussian(&vol, vd, [sigma / vsp[0], sigma / vsp[1], sigma / vsp[2]]);
        if f == [1, 1, 1] && (sigma - fissure_sigma).abs() < 1e-9 {
            reuse = Some(s.clone());
        }
        best.par_iter_mut()
            .zip(&cand)
            .for_each(|(bst, &(i, j, k, vessel))| {
                if vessel {
                    let q: [usize; 3] = std::array::from_fn(|a| {
                        ([i, j, k][a] / f[a]).clamp(1, vd[a].saturating_sub(2).max(1))
                    });
                    let (t, p) = tube_and_plate(
                        hessian_at(&s, vd, vsp, q, sigma),
                        o.vessel_c as f64,
                        o.vessel_c as f64,
                    );
                    // A sheet (fissure) is not a vessel.
                    if t > p && t as f32 > bst.0 {
                        *bst = (t as f32, sigma as f32);
                    }
                }
            });
    }
    for (&(i, j, k, _), &(v, sigma)) in cand.iter().zip(&best) {
        if v > o.vessel_threshold {
            let d = DIAMETER_PER_SIGMA * sigma as f64;
            let f = full_index(i, j, k);
            if d >= 3.0 {
                large[f] = 1;
            } else {
                small[f] = 1;
            }
        }
    }
    // Specks of fewer than 4 voxels are noise (on the lungs' box).
    let min_vox = 4;
    large = in_box(&large, ax.dims, &b, |m, d| keep_components(m, d, min_vox));
    small = in_box(&small, ax.dims, &b, |m, d| keep_components(m, d, min_vox));
    // Fissures: bright sheets away from the vessels.
    let r2: [usize; 3] = std::array::from_fn(|a| (2.0 / ax.sp[a]).ceil() as usize);
    let both: Vec<u8> = large.iter().zip(&small).map(|(a, b)| a | b).collect();
    let vessels_near = in_box(&both, ax.dims, &b, |m, d| box_filter(m, d, r2, false));
    let sigma = fissure_sigma;
    let s = reuse.unwrap_or_else(|| {
        gaussian(
            &sub,
            sd,
            [sigma / ax.sp[0], sigma / ax.sp[1], sigma / ax.sp[2]],
        )
    });
    let plates: Vec<bool> = cand
        .par_iter()
        .map(|&(i, j, k, _)| {
            let f = full_index(i, j, k);
            let hu = sub[sub_index(i, j, k)];
            if vessels_near[f] == 1 || !(hu > median + 40.0 && hu < -300.0) {
                return false;
            }
            let (_, p) = tube_and_plate(hessian(&s, i, j, k, sigma), 1.0, 40.0);
            p as f32 > o.fissure_threshold
        })
        .collect();
    for (&(i, j, k, _), &p) in cand.iter().zip(&plates) {
        if p {
            fiss[full_index(i, j, k)] = 1;
        }
    }
    let min_fiss = (o.fissure_min_ml / ax.vox_ml()).ceil() as usize;
    // Sheets are thin: join 26-neighbours by one dilation before sizing, keep the
    // original voxels of the large sheets.
    let keep = in_box(&fiss, ax.dims, &b, |m, d| {
        keep_components(&box_filter(m, d, [1, 1, 1], false), d, min_fiss * 3)
    });
    let fiss = fiss.iter().zip(&keep).map(|(a, b)| a & b).collect();
    (large, small, fiss)
}

fn emphysema(
    ct: &Volume,
    ax: &Axial,
    field: &[u8],
    airways: &[u8],
    o: &AnatomyOptions,
) -> (Vec<u8>, Vec<u8>) {
    let near_airway = match bbox(airways, ax.dims, [3, 3, 2]) {
        Some(b) => in_box(airways, ax.dims, &b, |m, d| {
            box_filter(m, d, [2, 2, 1], false)
        }),
        None => vec![0u8; airways.len()],
    };
    let emph: Vec<u8> = ct
        .data
        .par_iter()
        .enumerate()
        .map(|(p, &v)| {
            (field[p] == 1 && near_airway[p] == 0 && v < o.emphysema_hu && v > -1500.0) as u8
        })
        .collect();
    let min = (o.bulla_min_ml / ax.vox_ml()).ceil() as usize;
    let bullae = match bbox(field, ax.dims, [1, 1, 1]) {
        Some(b) => in_box(&emph, ax.dims, &b, |m, d| keep_components(m, d, min)),
        None => vec![0u8; emph.len()],
    };
    (emph, bullae)
}

fn sternum_and_ita(
    ax: &Axial,
    seg: &Segmentation,
    field: &[u8],
    mid: &[f64],
    o: &AnatomyOptions,
) -> (Vec<u8>, Vec<u8>) {
    let [nx, ny, _] = ax.dims;
    let plane = ax.plane();
    let (body, bone) = (&seg.body.data, &seg.bone.data);
    // Anterior = toward smaller LPS y.
    let ant = |j: usize| ax.y(j);
    let mut sternum = vec![0u8; body.len()];
    let mut ita = vec![0u8; body.len()];
    // Rows from the front (smallest LPS y) back.
    let front_to_back: Vec<usize> = if ax.dy > 0.0 {
        (0..ny).collect()
    } else {
        (0..ny).rev().collect()
    };
    sternum
        .par_chunks_mut(plane)
        .zip(ita.par_chunks_mut(plane))
        .enumerate()
        .for_each(|(k, (st, it))| {
            let m = mid[k];
            let off = k * plane;
            if !m.is_finite() || !field[off..off + plane].contains(&1) {
                return;
            }
            // The lungs' most anterior y.
            let front = (0..plane)
                .filter(|&p| field[off + p] == 1)
                .map(|p| ant(p / nx))
                .fold(f64::INFINITY, f64::min);
            let mut half = 0.0f64;
            for p in 0..plane {
                let (x, y) = (ax.x(p % nx), ant(p / nx));
                if bone[off + p] == 1 && (x - m).abs() < 30.0 && y < front + 10.0 {
                    st[p] = 1;
                    half = half.max((x - m).abs());
                }
            }
            let edge = if half > 0.0 { half } else { 15.0 };
            for i in 0..nx {
                let dx = (ax.x(i) - m).abs();
                if dx < edge || dx > edge + o.ita_width_mm {
                    continue;
                }
                // From the skin inward to the lung field, at most 40 mm.
                let mut skin_y = None;
                for &j in &front_to_back {
                    let p = j * nx + i;
                    if body[off + p] == 0 {
                        continue;
                    }
                    let y = ant(j);
                    let s = *skin_y.get_or_insert(y);
                    if field[off + p] == 1 || y - s > 40.0 {
                        break;
                    }
                    if bone[off + p] == 0 {
                        it[p] = 1;
                    }
                }
            }
        });
    (sternum, ita)
}

fn bones(
    ax: &Axial,
    seg: &Segmentation,
    field: &[u8],
    sternum: &[u8],
    mid: &[f64],
    o: &AnatomyOptions,
) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
    let [nx, ny, nz] = ax.dims;
    let plane = ax.plane();
    let (body, bone) = (&seg.body.data, &seg.bone.data);
    let r35 = ax.r(35.0);
    let (near12, near35) = match bbox(field, ax.dims, [r35[0] + 1, r35[1] + 1, 0]) {
        Some(b) => (
            in_box(field, ax.dims, &b, |m, d| {
                box_filter(m, d, ax.r(12.0), false)
            }),
            in_box(field, ax.dims, &b, |m, d| box_filter(m, d, r35, false)),
        ),
        None => (vec![0u8; field.len()], vec![0u8; field.len()]),
    };
    // The lungs' centre y per slice.
    let centre: Vec<f64> = field
        .par_chunks(plane)
        .map(|s| {
            let (mut sum, mut n) = (0.0, 0usize);
            for (p, &v) in s.iter().enumerate() {
                if v == 1 {
                    sum += ax.y(p / nx);
                    n += 1;
                }
            }
            if n > 0 { sum / n as f64 } else { f64::NAN }
        })
        .collect();
    let n = body.len();
    // 1 scapula, 2 posterior midline bone, 3 rib.
    let class: Vec<u8> = (0..n)
        .into_par_iter()
        .map(|p| {
            if bone[p] == 0 {
                return 0;
            }
            let k = p / plane;
            let (x, y) = (ax.x(p % nx), ax.y(p % plane / nx));
            let (m, c) = (mid[k], centre[k]);
            if !m.is_finite() {
                return 0;
            }
            let dx = (x - m).abs();
            if c.is_finite() && y > c && dx > 50.0 && near12[p] == 0 {
                1
            } else if c.is_finite() && y > c && dx < 30.0 {
                2
            } else if near35[p] == 1 && dx > 30.0 && sternum[p] == 0 {
                3
            } else {
                0
            }
        })
        .collect();
    let pick = |c: u8| -> Vec<u8> { class.par_iter().map(|&v| (v == c) as u8).collect() };
    let (scap, spine_bone, ribs) = (pick(1), pick(2), pick(3));
    // The canal: holes of the posterior midline bone.
    let mut filled = spine_bone.clone();
    fill_holes_2d(&mut filled, ax.dims);
    let holes: Vec<u8> = filled
        .iter()
        .zip(&spine_bone)
        .zip(body)
        .map(|((f, s), b)| (*f == 1 && *s == 0 && *b == 1) as u8)
        .collect();
    let min = (30.0 / (ax.sp[0] * ax.sp[1])).ceil() as usize;
    let mut canal = vec![0u8; n];
    canal.par_chunks_mut(plane).enumerate().for_each(|(k, s)| {
        let h = &holes[k * plane..(k + 1) * plane];
        let (lab, sizes) = components_2d(h, nx, ny);
        for (p, &l) in lab.iter().enumerate() {
            if l > 0 && sizes[l as usize - 1] >= min {
                s[p] = 1;
            }
        }
    });
    // Intercostal bundles: soft tissue up to intercostal_mm toward the feet of a rib.
    let steps = (o.intercostal_mm / ax.sp[2]).ceil().max(1.0) as i64;
    let down: i64 = if ax.kz > 0.0 { -1 } else { 1 };
    // A voxel is bundle when a rib lies within `steps` slices above it (toward the
    // head) with no bone between.
    let mut bundles = vec![0u8; n];
    bundles
        .par_chunks_mut(plane)
        .enumerate()
        .for_each(|(k, out)| {
            for (p, o) in out.iter_mut().enumerate() {
                let q = k * plane + p;
                if bone[q] == 1 || body[q] == 0 || field[q] == 1 {
                    continue;
                }
                for t in 1..=steps {
                    let kk = k as i64 - down * t;
                    if kk < 0 || kk >= nz as i64 {
                        break;
                    }
                    let r = kk as usize * plane + p;
                    if ribs[r] == 1 {
                        *o = 1;
                        break;
                    }
                    if bone[r] == 1 {
                        break;
                    }
                }
            }
        });
    let _ = ny;
    (scap, canal, bundles)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_form_eigenvalues_match_nalgebra() {
        let m = nalgebra::Matrix3::new(4.0, 1.0, -2.0, 1.0, -3.0, 0.5, -2.0, 0.5, 1.0);
        let mut want: Vec<f64> = m.symmetric_eigen().eigenvalues.iter().copied().collect();
        want.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
        let got = eigen_sym([4.0, -3.0, 1.0, 1.0, -2.0, 0.5]);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-9, "{got:?} {want:?}");
        }
        assert_eq!(eigen_sym([1.0, -2.0, 3.0, 0.0, 0.0, 0.0]), [1.0, -2.0, 3.0]);
    }

    #[test]
    fn tubes_and_plates_are_told_apart() {
        let (t, p) = tube_and_plate([0.0, -100.0, -100.0], 60.0, 40.0);
        assert!(t > 0.7 && p < 0.01, "{t} {p}");
        let (t, p) = tube_and_plate([0.0, 0.0, -100.0], 60.0, 40.0);
        assert!(t < 0.01 && p > 0.9, "{t} {p}");
        let (t, _) = tube_and_plate([-100.0, -100.0, -100.0], 60.0, 40.0);
        assert!(t < 0.2, "a blob is not a tube: {t}");
    }
}
