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

mod chest;
mod grid;
mod hessian;
mod options;

pub use options::{AnatomyOptions, DIAMETER_PER_SIGMA};

use crate::morph::{box_filter, fill_holes_2d};
use crate::risk::{RiskStructure, Rule, StructureRules};
use crate::segment::Segmentation;
use crate::volume::{Mask, Volume};
use chest::{airways, bones, emphysema, mediastinum, sternum_and_ita};
use grid::{Axial, bbox, in_box, midlines};
use hessian::vessels_and_fissures;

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
