//! Is the patient where a patient can lie? A plausibility report on the body mesh
//! (the structures of the body group: the skin, or every structure when there is none)
//! against the gantry and the table, made once when the scene is built.
//!
//! A lying patient is longest along the bore axis, fits the bore's cross-section, lies
//! inside the bore where the gantry is, rests on the table top (not in it, through it
//! or floating above it) and reaches the gantry. Each broken expectation is one
//! [`PlacementIssue`] naming the numbers; the scene is still built (a deliberate set-up
//! may break one), so the caller decides whether to warn or refuse.

use super::SceneConfig;
use crate::mesh::TriMesh;
use std::fmt;

/// Contact tolerance (m): a surface within it of the bore wall or the table top touches.
const TOUCH: f64 = 0.002;

/// Largest plausible gap (m) between the patient's back and the table top.
const MAX_GAP: f64 = 0.05;

/// One way the patient mesh cannot be where a patient lies (scene frame: +y posterior,
/// the table under the back at larger y, the bore axis along z). Lengths in metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PlacementIssue {
    /// The body's cross-section does not fit the bore, wherever it is placed.
    WiderThanBore {
        /// Extent along x (left-right).
        width: f64,
        /// Extent along y (front-back).
        depth: f64,
        /// The bore's diameter.
        bore_diameter: f64,
    },
    /// Where the gantry is, the body reaches beyond the bore wall.
    OutOfBore {
        /// Largest distance of a body point from the bore axis within the gantry.
        reach: f64,
        /// z of that point.
        z: f64,
        /// The bore's radius.
        bore_radius: f64,
    },
    /// The body reaches below the table's bottom: it stands through the table.
    ThroughTable {
        /// The largest y of the body over the table.
        back: f64,
        /// y of the table's bottom surface.
        table_bottom: f64,
    },
    /// The body sinks into the table top.
    IntoTable {
        /// How far below the top surface it reaches.
        depth: f64,
        /// y of the table top.
        table_top: f64,
    },
    /// The body's back is well above the table top: it floats.
    AboveTable {
        /// The gap between the back and the table top.
        gap: f64,
        /// y of the table top.
        table_top: f64,
    },
    /// No part of the body lies over the table.
    OffTable {
        /// The table's half width.
        half_width: f64,
        /// The table's z range.
        z_range: [f64; 2],
    },
    /// The body is not longest along the bore axis: standing, or turned.
    NotAlongBore {
        /// Extent along z (the bore axis).
        length: f64,
        /// Extent along x.
        width: f64,
        /// Extent along y.
        depth: f64,
    },
    /// The body's z range does not meet the gantry.
    ClearOfGantry {
        /// The body's z range.
        z_range: [f64; 2],
        /// The gantry's z range.
        gantry: [f64; 2],
    },
}

impl fmt::Display for PlacementIssue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            PlacementIssue::WiderThanBore {
                width,
                depth,
                bore_diameter,
            } => write!(
                f,
                "the patient mesh is {width:.3} m wide (x) and {depth:.3} m deep (y): it \
                 cannot fit the {bore_diameter:.3} m bore"
            ),
            PlacementIssue::OutOfBore {
                reach,
                z,
                bore_radius,
            } => write!(
                f,
                "the patient mesh reaches {reach:.3} m from the bore axis at z = {z:.3} m \
                 inside the gantry, {:.3} m beyond the bore radius {bore_radius:.3} m",
                reach - bore_radius
            ),
            PlacementIssue::ThroughTable { back, table_bottom } => write!(
                f,
                "the patient mesh passes through the table: it reaches y = {back:.3} m, \
                 beyond the table's bottom at y = {table_bottom:.3} m (+y is posterior)"
            ),
            PlacementIssue::IntoTable { depth, table_top } => write!(
                f,
                "the patient mesh sinks {depth:.3} m into the table top (y = {table_top:.3} m)"
            ),
            PlacementIssue::AboveTable { gap, table_top } => write!(
                f,
                "the patient mesh floats {gap:.3} m above the table top (y = {table_top:.3} m)"
            ),
            PlacementIssue::OffTable {
                half_width,
                z_range,
            } => write!(
                f,
                "no part of the patient mesh lies over the table (|x| <= {half_width:.3} m, \
                 z {:.3}..{:.3} m)",
                z_range[0], z_range[1]
            ),
            PlacementIssue::NotAlongBore {
                length,
                width,
                depth,
            } => write!(
                f,
                "the patient mesh is {length:.3} m along the bore axis (z) but {width:.3} m \
                 along x and {depth:.3} m along y: a lying patient is longest along the bore \
                 (standing or turned? see [patient.options] rotation_xyz)"
            ),
            PlacementIssue::ClearOfGantry { z_range, gantry } => write!(
                f,
                "the patient mesh spans z {:.3}..{:.3} m and does not reach the gantry \
                 (z {:.3}..{:.3} m)",
                z_range[0], z_range[1], gantry[0], gantry[1]
            ),
        }
    }
}

/// The issues of the body made of `meshes` in the scene `cfg` (empty without vertices).
pub(super) fn check<'a>(
    cfg: &SceneConfig,
    meshes: impl Iterator<Item = &'a TriMesh> + Clone,
) -> Vec<PlacementIssue> {
    let points = || meshes.clone().flat_map(|m| m.vertices.iter());
    let (lo, hi) = crate::math::bbox_of(points());
    if lo.x > hi.x {
        return Vec::new();
    }
    let ext = hi - lo;
    let mut out = Vec::new();
    if ext.z < ext.x.max(ext.y) {
        out.push(PlacementIssue::NotAlongBore {
            length: ext.z,
            width: ext.x,
            depth: ext.y,
        });
    }
    let b = &cfg.bore;
    if b.enabled {
        let gantry = [b.center_z - 0.5 * b.depth, b.center_z + 0.5 * b.depth];
        let diameter = 2.0 * b.radius;
        if ext.x.max(ext.y) > diameter + 2.0 * TOUCH {
            out.push(PlacementIssue::WiderThanBore {
                width: ext.x,
                depth: ext.y,
                bore_diameter: diameter,
            });
        } else if let Some((reach, z)) = points()
            .filter(|p| (gantry[0]..=gantry[1]).contains(&p.z))
            .map(|p| ((p.x - b.axis_xy[0]).hypot(p.y - b.axis_xy[1]), p.z))
            .max_by(|a, b| a.0.total_cmp(&b.0))
            && reach > b.radius + TOUCH
        {
            out.push(PlacementIssue::OutOfBore {
                reach,
                z,
                bore_radius: b.radius,
            });
        }
        if hi.z < gantry[0] || lo.z > gantry[1] {
            out.push(PlacementIssue::ClearOfGantry {
                z_range: [lo.z, hi.z],
                gantry,
            });
        }
    }
    let t = &cfg.table;
    if t.enabled {
        let (top, bottom) = (t.y_top.min(t.y_bottom), t.y_top.max(t.y_bottom));
        let overlaps =
            lo.x <= t.half_width && hi.x >= -t.half_width && lo.z <= t.z_max && hi.z >= t.z_min;
        // The back over the table: from the vertices above it, or (a coarse mesh with no
        // vertex there) the whole body's.
        let over = points()
            .filter(|p| p.x.abs() <= t.half_width && (t.z_min..=t.z_max).contains(&p.z))
            .map(|p| p.y)
            .max_by(f64::total_cmp)
            .or(overlaps.then_some(hi.y));
        match over {
            None => out.push(PlacementIssue::OffTable {
                half_width: t.half_width,
                z_range: [t.z_min, t.z_max],
            }),
            Some(back) if back > bottom + TOUCH => out.push(PlacementIssue::ThroughTable {
                back,
                table_bottom: bottom,
            }),
            Some(back) if back > top + TOUCH => out.push(PlacementIssue::IntoTable {
                depth: back - top,
                table_top: top,
            }),
            Some(back) if back < top - MAX_GAP => out.push(PlacementIssue::AboveTable {
                gap: top - back,
                table_top: top,
            }),
            Some(_) => {}
        }
    }
    out
}
