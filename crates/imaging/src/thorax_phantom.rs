//! Thoracic detail for the synthetic CT ([`crate::synth`]): the trachea and main
//! bronchi, a pulmonary vessel tree in each lung with known centre lines and diameters,
//! the right oblique fissure and an optional bulla. The ground truth of the automatic
//! thoracic structures ([`crate::anatomy`]).
//!
//! Geometry (phantom frame = LPS mm; the MIRD lungs are half-ellipsoids above z = 435
//! mm centred at x = +-85 mm):
//! - trachea: a tube of radius 9 mm on x = 0, y = 5 mm from z = 700 down to the carina
//!   at z = 610; main bronchi (radius 6 mm) from the carina to (+-40, 10, 575): air;
//! - vessels: from each hilum (+-45, 10, 560) a tree grown by a seeded rule: a root of
//!   10 mm, each branch `3 +- 1` diameters long, splitting into two children of
//!   `d * 2^(-1/3)` (Murray's law) turned +-(25..40) deg apart about a random axis,
//!   down to 1.5 mm; a child that would leave the lung (3 mm inside its surface) or
//!   pass within 10 mm of the nodule tries three other turns, then stops. Blood: +40 HU (unenhanced);
//! - the right oblique fissure: the plane through (-85, 0, 560) with normal
//!   (0, 0.6, 0.8), 1 mm thick, -500 HU, inside the right lung;
//! - a bulla: a sphere of -990 HU (`bulla`), in the left lung by default.
//!
//! Limits: a tree of straight cylinders (no tapering within a branch, no veins beside
//! the arteries, no bronchi beyond the main bronchi), one fissure, no lobes' other
//! boundaries.

use collision::phantom::inside_lung;
use kinematics::rng::SplitMix64;
use nalgebra::{Rotation3, Unit, Vector3};
use std::collections::HashMap;

/// One straight vessel branch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Branch {
    /// Start of the centre line (LPS mm).
    pub a: Vector3<f64>,
    /// End of the centre line (LPS mm).
    pub b: Vector3<f64>,
    /// Diameter (mm).
    pub diameter_mm: f64,
}

impl Branch {
    /// Distance from `p` to the centre line (mm).
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        let ab = self.b - self.a;
        let t = ((p - self.a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
        (p - (self.a + ab * t)).norm()
    }
}

/// The thoracic detail (see the module documentation).
#[derive(Clone, Debug)]
pub struct Thorax {
    /// The vessel branches.
    pub vessels: Vec<Branch>,
    /// Trachea and main bronchi (centre lines and diameters).
    pub airways: Vec<Branch>,
    /// The fissure plane: a point and the unit normal (LPS mm).
    pub fissure: Option<(Vector3<f64>, Vector3<f64>)>,
    /// A bulla: centre (LPS mm) and radius (mm).
    pub bulla: Option<(Vector3<f64>, f64)>,
    bins: HashMap<[i32; 3], Vec<u32>>,
}

/// Bin size of the vessel lookup (mm).
const BIN_MM: f64 = 12.0;

fn bin(p: &Vector3<f64>) -> [i32; 3] {
    [
        (p.x / BIN_MM).floor() as i32,
        (p.y / BIN_MM).floor() as i32,
        (p.z / BIN_MM).floor() as i32,
    ]
}

/// Whether `p` (LPS mm) is at least `margin` mm inside a MIRD lung (tested on six
/// points around it).
fn deep_in_lung(p: &Vector3<f64>, left: bool, margin: f64) -> bool {
    let m = p * 1e-3;
    if !inside_lung(&m, left) {
        return false;
    }
    [
        Vector3::x(),
        -Vector3::x(),
        Vector3::y(),
        -Vector3::y(),
        Vector3::z(),
        -Vector3::z(),
    ]
    .iter()
    .all(|d| inside_lung(&((p + d * margin) * 1e-3), left))
}

impl Thorax {
    /// The default thorax for a nodule at `nodule` (centre, radius; branches keep 10 mm
    /// from it), seeded.
    pub fn new(seed: u64, nodule: Option<([f64; 3], f64)>) -> Thorax {
        let mut rng = SplitMix64::new(seed ^ 0x7E55_E15E);
        let mut vessels = Vec::new();
        for left in [false, true] {
            let s = if left { 1.0 } else { -1.0 };
            let root = Vector3::new(s * 45.0, 10.0, 560.0);
            // Into the lung: lateral, a little down.
            let dir = Vector3::new(s, 0.0, -0.25).normalize();
            grow(
                &mut vessels,
                &mut rng,
                root,
                dir,
                10.0,
                left,
                nodule.map(|(c, r)| (Vector3::from(c), r)),
            );
        }
        let airways = vec![
            Branch {
                a: Vector3::new(0.0, 5.0, 700.0),
                b: Vector3::new(0.0, 5.0, 610.0),
                diameter_mm: 18.0,
            },
            Branch {
                a: Vector3::new(0.0, 5.0, 610.0),
                b: Vector3::new(-40.0, 10.0, 575.0),
                diameter_mm: 12.0,
            },
            Branch {
                a: Vector3::new(0.0, 5.0, 610.0),
                b: Vector3::new(40.0, 10.0, 575.0),
                diameter_mm: 12.0,
            },
        ];
        let mut t = Thorax {
            vessels,
            airways,
            fissure: Some((
                Vector3::new(-85.0, 0.0, 560.0),
                Vector3::new(0.0, 0.6, 0.8).normalize(),
            )),
            bulla: Some((Vector3::new(95.0, 20.0, 520.0), 9.0)),
            bins: HashMap::new(),
        };
        t.index();
        t
    }

    fn index(&mut self) {
        self.bins.clear();
        for (n, b) in self.vessels.iter().enumerate() {
            let r = b.diameter_mm / 2.0;
            let lo = b.a.inf(&b.b) - Vector3::repeat(r);
            let hi = b.a.sup(&b.b) + Vector3::repeat(r);
            let (l, h) = (bin(&lo), bin(&hi));
            for i in l[0]..=h[0] {
                for j in l[1]..=h[1] {
                    for k in l[2]..=h[2] {
                        self.bins.entry([i, j, k]).or_default().push(n as u32);
                    }
                }
            }
        }
    }

    /// The CT number the detail gives `p` (LPS mm), if any, for a point of lung
    /// (`in_lung`) or of other soft tissue.
    pub fn hu(&self, p: &Vector3<f64>, in_lung: bool) -> Option<f32> {
        if self
            .airways
            .iter()
            .any(|b| b.distance(p) <= b.diameter_mm / 2.0)
        {
            return Some(-1000.0);
        }
        if !in_lung {
            return None;
        }
        if let Some(v) = self.bins.get(&bin(p))
            && v.iter().any(|&n| {
                let b = &self.vessels[n as usize];
                b.distance(p) <= b.diameter_mm / 2.0
            })
        {
            return Some(40.0);
        }
        if let Some((c, r)) = self.bulla
            && (p - c).norm() <= r
        {
            return Some(-990.0);
        }
        if let Some((c, n)) = self.fissure
            && p.x < 0.0
            && (p - c).dot(&n).abs() <= 0.5
        {
            return Some(-500.0);
        }
        None
    }
}

/// How much of a branch a vessel mask finds: the fraction of its centre-line points
/// (every 0.5 mm, leaving out a radius at each end where branches join) with a set
/// voxel in the 3 x 3 x 3 voxels around them.
pub fn branch_found(b: &Branch, mask: &crate::volume::Mask) -> f64 {
    let g = &mask.grid;
    let len = (b.b - b.a).norm();
    let r = b.diameter_mm / 2.0;
    let (s0, s1) = (r.min(len / 2.0), (len - r).max(len / 2.0));
    let n = (((s1 - s0) / 0.5).ceil() as usize).max(1);
    let mut hit = 0;
    for t in 0..=n {
        let p = b.a + (b.b - b.a) * ((s0 + (s1 - s0) * t as f64 / n as f64) / len);
        let c = g.to_ijk(&p).map(|v| v.round() as i64);
        let found = (-1..=1).any(|a| {
            (-1..=1).any(|bb| {
                (-1..=1).any(|cc| {
                    let (i, j, k) = (c.x + a, c.y + bb, c.z + cc);
                    i >= 0
                        && j >= 0
                        && k >= 0
                        && (i as usize) < g.dims[0]
                        && (j as usize) < g.dims[1]
                        && (k as usize) < g.dims[2]
                        && mask.data[g.index(i as usize, j as usize, k as usize)] != 0
                })
            })
        });
        hit += found as usize;
    }
    hit as f64 / (n + 1) as f64
}

fn grow(
    out: &mut Vec<Branch>,
    rng: &mut SplitMix64,
    a: Vector3<f64>,
    dir: Vector3<f64>,
    d: f64,
    left: bool,
    nodule: Option<(Vector3<f64>, f64)>,
) {
    if d < 1.5 || out.len() > 4000 {
        return;
    }
    let len = d * (3.0 + (2.0 * rng.next_f64() - 1.0));
    let b = a + dir * len;
    // The root starts at the hilum, outside the lung; its children must be inside.
    let root = d >= 10.0;
    if !root && !deep_in_lung(&b, left, 3.0) {
        return;
    }
    let branch = Branch {
        a,
        b,
        diameter_mm: d,
    };
    if let Some((c, r)) = nodule
        && branch.distance(&c) < r + 10.0 + d / 2.0
    {
        return;
    }
    out.push(branch);
    let child = d * 2f64.powf(-1.0 / 3.0);
    // Children turned apart about a random axis perpendicular to the branch.
    let any = if dir.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = dir.cross(&any).normalize();
    let phi = rng.next_f64() * std::f64::consts::TAU;
    let axis = Unit::new_normalize(Rotation3::from_axis_angle(&Unit::new_normalize(dir), phi) * u);
    let half = (25.0 + 15.0 * rng.next_f64()).to_radians() / 2.0 + 0.2;
    for sgn in [-1.0, 1.0] {
        // A child that would leave the lung tries up to three other turns.
        for attempt in 0..4 {
            let ax2 = Rotation3::from_axis_angle(
                &Unit::new_normalize(dir),
                attempt as f64 * std::f64::consts::FRAC_PI_2 * 0.9,
            ) * axis;
            let nd = Rotation3::from_axis_angle(&ax2, sgn * half) * dir;
            let before = out.len();
            grow(out, rng, b, nd, child, left, nodule);
            if out.len() > before {
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tree_spans_the_diameters_and_stays_in_the_lungs() {
        let t = Thorax::new(7, Some(([-85.0, -30.0, 570.0], 5.0)));
        let big = t.vessels.iter().filter(|b| b.diameter_mm >= 3.0).count();
        let small = t
            .vessels
            .iter()
            .filter(|b| (1.5..3.0).contains(&b.diameter_mm))
            .count();
        assert!(big >= 20 && small >= 20, "{big} >= 3 mm, {small} 1.5-3 mm");
        for b in t.vessels.iter().filter(|b| b.diameter_mm < 10.0) {
            assert!(inside_lung(&(b.b * 1e-3), b.b.x > 0.0));
        }
        let nodule = Vector3::new(-85.0, -30.0, 570.0);
        assert!(t.vessels.iter().all(|b| b.distance(&nodule) > 15.0 - 1e-9));
        // The lookup finds what a scan of every branch finds.
        let p = (t.vessels[3].a + t.vessels[3].b) / 2.0;
        assert_eq!(t.hu(&p, true), Some(40.0));
    }
}
