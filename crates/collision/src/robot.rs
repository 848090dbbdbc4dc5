//! The robot's collision geometry: one capsule (segment + radius) per moving part,
//! placed by the kinematics' forward kinematics and the base pose.
//!
//! Parts and the DH frame each is fixed to (frames numbered as in the paper; `fk_all`
//! index = frame - 1):
//!
//! | part | frame | default geometry (local coordinates of that frame) | source |
//! |---|---|---|---|
//! | carriage | 2 (moves with q1, q2) | lateral bar at the tube's back end, y from -0.08 to 0.08, r = 0.05 | estimate |
//! | trunnion | 3 (rolls with q3) | short capsule on the tube axis around its back end, r = 0.05 | estimate |
//! | tube | 3 | z from -`tube_length` to 0, r = 0.019 (38 mm OD) | paper CAD; length estimate |
//! | link 4 | 4 | origin to the origin of frame 5 (a5 = 0.08 m), r = 0.025 | 50 mm envelope |
//! | link 5 | 5 | origin to the origin of frame 6 (a6 = 0.08 m), r = 0.025 | 50 mm envelope |
//! | bracket | 6 | origin to the needle axis (a7 = 0.0557 m along x6), r = 0.015 | estimate |
//! | needle driver | 6 | along y6 (the needle axis) at x6 = a7, y6 -0.03..0.06, r = 0.015 | estimate |
//! | endoscope | 6 | parallel to the needle, 20 mm beside it along z6, y6 -0.02..0.07, r = 0.0008 | paper (1.6 mm video endoscope, Misumi MD-V1001L-120); placement estimate |
//! | needle | 8 (tip) | z from -`needle_length` to 0, r = outer diameter / 2 (18G: 1.27 mm) | paper / PATIENT.md |
//!
//! Capsules circumscribe the parts, so the geometry is conservative: the 50 mm x 50 mm
//! square link envelope is modelled as a 50 mm round one (its corners, 10 mm beyond the
//! circle along the diagonals, are not covered; raise `link_radius` to 0.0354 to cover
//! them).

use crate::math::{Pose, Vector3};
use kinematics::urdf::{UrdfGeometry, UrdfShape};
use kinematics::{ModelParams, RobotModel};
use nalgebra::{Rotation3, Translation3};
use serde::{Deserialize, Serialize};

/// The moving parts of the robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PartId {
    /// The stage carriage (outside the bore).
    Carriage,
    /// The trunnion (roll joint q3, outside the bore).
    Trunnion,
    /// The carbon-fibre tube reaching into the bore.
    Tube,
    /// The cable-driven link between joints 4 and 5.
    Link4,
    /// The cable-driven link between joints 5 and 6.
    Link5,
    /// The bracket from joint 6 to the needle axis.
    Bracket,
    /// The needle driver (insertion stage of q7).
    Driver,
    /// The endoscope camera parallel to the needle.
    Endoscope,
    /// The needle (tip and shaft).
    Needle,
}

/// Number of parts.
pub const N_PARTS: usize = 9;

impl PartId {
    /// All parts, base to tip.
    pub const ALL: [PartId; N_PARTS] = [
        PartId::Carriage,
        PartId::Trunnion,
        PartId::Tube,
        PartId::Link4,
        PartId::Link5,
        PartId::Bracket,
        PartId::Driver,
        PartId::Endoscope,
        PartId::Needle,
    ];

    /// Index in [`PartId::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// Human-readable name.
    pub fn name(self) -> &'static str {
        match self {
            PartId::Carriage => "carriage",
            PartId::Trunnion => "trunnion",
            PartId::Tube => "tube",
            PartId::Link4 => "link 4",
            PartId::Link5 => "link 5",
            PartId::Bracket => "bracket",
            PartId::Driver => "needle driver",
            PartId::Endoscope => "endoscope",
            PartId::Needle => "needle",
        }
    }

    /// Whether the part may be inside the patient's skin (only the needle).
    pub fn may_enter_skin(self) -> bool {
        self == PartId::Needle
    }

    /// Pairs of parts that are checked against each other (non-adjacent parts). Parts
    /// joined by a joint, or rigidly fixed to each other, are skipped.
    pub fn self_collision_pairs() -> Vec<(PartId, PartId)> {
        use PartId::*;
        let adjacent = [
            (Carriage, Trunnion),
            (Carriage, Tube),
            (Trunnion, Tube),
            (Tube, Link4),
            (Link4, Link5),
            (Link5, Bracket),
            (Link5, Driver),
            (Link5, Endoscope),
            (Bracket, Driver),
            (Bracket, Endoscope),
            (Bracket, Needle),
            (Driver, Endoscope),
            (Driver, Needle),
            (Endoscope, Needle),
        ];
        let mut out = Vec::new();
        for (i, &a) in PartId::ALL.iter().enumerate() {
            for &b in &PartId::ALL[i + 1..] {
                if !adjacent.contains(&(a, b)) {
                    out.push((a, b));
                }
            }
        }
        out
    }
}

/// A capsule in a part's local frame: segment `a -> b` (m) and radius (m).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CapsuleSpec {
    /// First end of the axis (m, local frame).
    pub a: [f64; 3],
    /// Second end of the axis (m, local frame).
    pub b: [f64; 3],
    /// Radius (m).
    pub radius: f64,
}

/// A capsule in the scene frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Capsule {
    /// First end of the axis (m).
    pub a: Vector3,
    /// Second end of the axis (m).
    pub b: Vector3,
    /// Radius (m).
    pub radius: f64,
}

impl Capsule {
    /// The axis point at parameter `t` in [0, 1].
    #[inline]
    pub fn at(&self, t: f64) -> Vector3 {
        self.a + (self.b - self.a) * t
    }
}

/// Dimensions of the robot's collision geometry (defaults documented per field; see the
/// module table for which are estimates).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotGeometry {
    /// The kinematic model (default: the paper's Table I and our joint limits).
    pub model: ModelParams,
    /// Length of the carbon-fibre tube from the DH base (frame 3 origin, the in-bore
    /// end) back to the trunnion (m). Default 0.60 m, our estimate: with the default base
    /// pose it keeps the trunnion outside a 1.0 m deep gantry for every q2 in
    /// [-0.15, 0.15] m while the arm reaches the whole lung height.
    pub tube_length: f64,
    /// Tube radius (m). Default 0.019 (38 mm OD of the original CAD).
    pub tube_radius: f64,
    /// Radius of the cable-driven links (m). Default 0.025 (the 50 mm envelope).
    pub link_radius: f64,
    /// Carriage in frame 2, with z measured from the tube's back end (z = 0 there).
    /// Default a lateral bar y in [-0.08, 0.08] at z = -0.06, r = 0.05 (estimate).
    pub carriage: CapsuleSpec,
    /// Trunnion in frame 3, z measured from the tube's back end. Default z in
    /// [-0.03, 0.03], r = 0.05 (estimate).
    pub trunnion: CapsuleSpec,
    /// Bracket radius (m), from frame 6 to the needle axis. Default 0.015 (estimate).
    pub bracket_radius: f64,
    /// Needle driver in frame 6. Default y6 in [-0.03, 0.06] at x6 = 0.0557, r = 0.015
    /// (estimate).
    pub driver: CapsuleSpec,
    /// Endoscope in frame 6. Default y6 in [-0.02, 0.07] at x6 = 0.0557, z6 = 0.02,
    /// r = 0.0008 (the paper's 1.6 mm video endoscope; the placement is an estimate).
    pub endoscope: CapsuleSpec,
    /// Needle length (m), measured back from the tip. Default 0.15 m.
    pub needle_length: f64,
    /// Needle gauge (Birmingham); used when `needle_outer_diameter` is 0. Default 18.
    pub needle_gauge: u32,
    /// Needle outer diameter (m); 0 = from the gauge.
    pub needle_outer_diameter: f64,
}

impl Default for RobotGeometry {
    fn default() -> Self {
        Self {
            model: ModelParams::PAPER,
            tube_length: 0.60,
            tube_radius: 0.019,
            link_radius: 0.025,
            carriage: CapsuleSpec {
                a: [0.0, -0.08, -0.06],
                b: [0.0, 0.08, -0.06],
                radius: 0.05,
            },
            trunnion: CapsuleSpec {
                a: [0.0, 0.0, -0.03],
                b: [0.0, 0.0, 0.03],
                radius: 0.05,
            },
            bracket_radius: 0.015,
            driver: CapsuleSpec {
                a: [0.0557, -0.03, 0.0],
                b: [0.0557, 0.06, 0.0],
                radius: 0.015,
            },
            endoscope: CapsuleSpec {
                a: [0.0557, -0.02, 0.02],
                b: [0.0557, 0.07, 0.02],
                radius: 0.0008,
            },
            needle_length: 0.15,
            needle_gauge: 18,
            needle_outer_diameter: 0.0,
        }
    }
}

/// Outer diameter (m) of a needle gauge (PATIENT.md values; 16..22G, others
/// interpolated by the Birmingham gauge table).
pub fn gauge_outer_diameter(gauge: u32) -> f64 {
    match gauge {
        14 => 2.11e-3,
        15 => 1.83e-3,
        16 => 1.65e-3,
        17 => 1.47e-3,
        18 => 1.27e-3,
        19 => 1.07e-3,
        20 => 0.91e-3,
        21 => 0.82e-3,
        22 => 0.72e-3,
        23 => 0.64e-3,
        _ => 1.27e-3,
    }
}

/// Why a robot geometry was refused.
#[derive(Debug, thiserror::Error)]
pub enum GeometryError {
    /// The kinematic model is invalid.
    #[error("{0}")]
    Model(kinematics::ModelError),
    /// A dimension is negative, zero where it must not be, or not finite.
    #[error("robot geometry: {0} must be a positive finite number")]
    BadDimension(&'static str),
}

/// The robot geometry resolved against a validated model.
#[derive(Clone, Debug)]
pub struct RobotShape {
    /// The kinematic model.
    pub model: RobotModel,
    /// Local capsules per part, with the fk frame index each is fixed to.
    local: [(usize, Capsule); N_PARTS],
}

impl RobotShape {
    /// Validates the geometry.
    pub fn new(g: &RobotGeometry) -> Result<Self, GeometryError> {
        let model = RobotModel::new(g.model).map_err(GeometryError::Model)?;
        let pos = |v: f64, name| {
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(GeometryError::BadDimension(name))
            }
        };
        let tl = pos(g.tube_length, "tube_length")?;
        pos(g.tube_radius, "tube_radius")?;
        pos(g.link_radius, "link_radius")?;
        pos(g.bracket_radius, "bracket_radius")?;
        pos(g.needle_length, "needle_length")?;
        for (s, n) in [
            (&g.carriage, "carriage"),
            (&g.trunnion, "trunnion"),
            (&g.driver, "driver"),
            (&g.endoscope, "endoscope"),
        ] {
            pos(s.radius, n)?;
            if !s.a.iter().chain(s.b.iter()).all(|v| v.is_finite()) {
                return Err(GeometryError::BadDimension(n));
            }
        }
        let od = if g.needle_outer_diameter > 0.0 {
            g.needle_outer_diameter
        } else {
            gauge_outer_diameter(g.needle_gauge)
        };
        let cap = |s: &CapsuleSpec, dz: f64| Capsule {
            a: Vector3::new(s.a[0], s.a[1], s.a[2] + dz),
            b: Vector3::new(s.b[0], s.b[1], s.b[2] + dz),
            radius: s.radius,
        };
        let seg = |a: Vector3, b: Vector3, r: f64| Capsule { a, b, radius: r };
        let a5 = g.model.joints[4].dh.a;
        let a6 = g.model.joints[5].dh.a;
        let a7 = g.model.joints[6].dh.a;
        let local = [
            (1, cap(&g.carriage, -tl)),
            (2, cap(&g.trunnion, -tl)),
            (
                2,
                seg(Vector3::new(0.0, 0.0, -tl), Vector3::zeros(), g.tube_radius),
            ),
            (
                3,
                seg(Vector3::zeros(), Vector3::new(a5, 0.0, 0.0), g.link_radius),
            ),
            (
                4,
                seg(Vector3::zeros(), Vector3::new(a6, 0.0, 0.0), g.link_radius),
            ),
            (
                5,
                seg(
                    Vector3::zeros(),
                    Vector3::new(a7, 0.0, 0.0),
                    g.bracket_radius,
                ),
            ),
            (5, cap(&g.driver, 0.0)),
            (5, cap(&g.endoscope, 0.0)),
            (
                7,
                seg(
                    Vector3::new(0.0, 0.0, -g.needle_length),
                    Vector3::zeros(),
                    od / 2.0,
                ),
            ),
        ];
        Ok(Self { model, local })
    }

    /// The capsules of all parts in the scene frame for joint vector `q`, with the robot
    /// base at `base` (scene <- DH base), and the needle tip pose.
    pub fn place(&self, base: &Pose, q: &kinematics::JointVector) -> ([Capsule; N_PARTS], Pose) {
        let frames = kinematics::fk_all(&self.model, q);
        let world: [Pose; 8] = core::array::from_fn(|i| base * frames[i]);
        let caps = core::array::from_fn(|i| {
            let (f, c) = self.local[i];
            let p = &world[f];
            Capsule {
                a: (p * nalgebra::Point3::from(c.a)).coords,
                b: (p * nalgebra::Point3::from(c.b)).coords,
                radius: c.radius,
            }
        });
        (caps, world[7])
    }

    /// Needle length (m).
    pub fn needle_length(&self) -> f64 {
        let c = self.local[PartId::Needle.index()].1;
        (c.b - c.a).norm()
    }

    /// The local capsule of a part and its fk frame index.
    pub fn local(&self, part: PartId) -> (usize, Capsule) {
        self.local[part.index()]
    }
}

/// The collision geometry as URDF shapes (each capsule as a cylinder plus a sphere at
/// each end, in the frame of the URDF link it rides on), for
/// [`kinematics::urdf::write_urdf`]. URDF link `i` is kinematics frame `i` (`base_link`
/// = the DH base, `needle_tip` = frame 8), so a part fixed to `fk_all` index `f` goes
/// on link `f + 1`.
pub fn urdf_geometry(g: &RobotGeometry) -> Result<Vec<UrdfGeometry>, GeometryError> {
    Ok(RobotShape::new(g)?.urdf_geometry())
}

/// The whole robot as URDF text: the kinematic chain of `g.model` with joint limits and,
/// when `with_collision`, the capsules of [`urdf_geometry`] (what `ctbot urdf` prints).
pub fn robot_urdf(
    g: &RobotGeometry,
    name: &str,
    with_collision: bool,
) -> Result<String, GeometryError> {
    let shape = RobotShape::new(g)?;
    let geometry = if with_collision {
        shape.urdf_geometry()
    } else {
        Vec::new()
    };
    let mut s = String::new();
    // Writing into a String cannot fail.
    let _ = kinematics::urdf::write_urdf(&shape.model, name, &geometry, &mut s);
    Ok(s)
}

fn capsule_urdf(link: usize, c: &Capsule) -> Vec<UrdfGeometry> {
    let at = |p: Vector3| Pose::from_parts(Translation3::from(p), Rotation3::identity());
    let sphere = |p: Vector3| UrdfGeometry {
        link,
        origin: at(p),
        shape: UrdfShape::Sphere { radius: c.radius },
    };
    let axis = c.b - c.a;
    let len = axis.norm();
    if len <= 1e-12 {
        return vec![sphere(c.a)];
    }
    let rot = Rotation3::rotation_between(&Vector3::z(), &axis)
        .unwrap_or_else(|| Rotation3::from_axis_angle(&Vector3::x_axis(), core::f64::consts::PI));
    vec![
        UrdfGeometry {
            link,
            origin: Pose::from_parts(Translation3::from((c.a + c.b) * 0.5), rot),
            shape: UrdfShape::Cylinder {
                radius: c.radius,
                length: len,
            },
        },
        sphere(c.a),
        sphere(c.b),
    ]
}

impl RobotShape {
    /// The capsules as URDF shapes in their links' frames (see [`urdf_geometry`]), in
    /// part order: a cylinder (axis `a -> b` along the shape's z) and spheres at `a`
    /// and `b` per part (one sphere for a zero-length capsule).
    pub fn urdf_geometry(&self) -> Vec<UrdfGeometry> {
        self.local
            .iter()
            .flat_map(|(f, c)| capsule_urdf(f + 1, c))
            .collect()
    }
}

#[cfg(test)]
mod urdf_tests {
    use super::*;
    use kinematics::JointVector;

    /// URDF shapes placed by FK of their link coincide with the placed capsules.
    #[test]
    fn urdf_shapes_placed_by_fk_coincide_with_the_capsules() {
        let g = RobotGeometry::default();
        let shape = RobotShape::new(&g).expect("geometry");
        let shapes = urdf_geometry(&g).expect("urdf geometry");
        assert_eq!(shapes.len(), 3 * N_PARTS);
        for q in [
            [0.0; 7],
            [0.05, -0.1, 0.7, 0.4, -0.6, 1.1, 0.03],
            [-0.12, 0.13, -2.0, -0.8, 0.8, -0.3, 0.01],
        ] {
            let q = JointVector::from_column_slice(&q);
            let frames = kinematics::fk_all(&shape.model, &q);
            let link_pose = |l: usize| {
                if l == 0 {
                    Pose::identity()
                } else {
                    frames[l - 1]
                }
            };
            let (caps, _) = shape.place(&Pose::identity(), &q);
            for (k, part) in PartId::ALL.iter().enumerate() {
                let cap = caps[part.index()];
                let (cyl, sa, sb) = (&shapes[3 * k], &shapes[3 * k + 1], &shapes[3 * k + 2]);
                let UrdfShape::Cylinder { radius, length } = cyl.shape else {
                    panic!("{part:?}: first shape is not a cylinder");
                };
                assert_eq!(radius, cap.radius);
                let p = link_pose(cyl.link) * cyl.origin;
                let a = p * nalgebra::Point3::new(0.0, 0.0, -0.5 * length);
                let b = p * nalgebra::Point3::new(0.0, 0.0, 0.5 * length);
                assert!((a.coords - cap.a).norm() < 1e-12, "{part:?}");
                assert!((b.coords - cap.b).norm() < 1e-12, "{part:?}");
                for (s, end) in [(sa, cap.a), (sb, cap.b)] {
                    assert_eq!(s.shape, UrdfShape::Sphere { radius: cap.radius });
                    assert_eq!(s.link, cyl.link);
                    let c = (link_pose(s.link) * s.origin).translation.vector;
                    assert!((c - end).norm() < 1e-12, "{part:?}");
                }
            }
        }
        // The frames the module table documents: carriage on link2, tube on link3,
        // links 4/5 on link4/link5, bracket/driver/endoscope on link6, needle on the tip.
        let links: Vec<usize> = shapes.iter().step_by(3).map(|s| s.link).collect();
        assert_eq!(links, [2, 3, 3, 4, 5, 6, 6, 6, 8]);
    }

    #[test]
    fn robot_urdf_has_the_chain_and_the_collision_shapes() {
        let g = RobotGeometry::default();
        let text = robot_urdf(&g, "ctbot", true).expect("urdf");
        assert_eq!(text.matches("<collision>").count(), 3 * N_PARTS);
        assert_eq!(text.matches("<cylinder ").count(), N_PARTS);
        assert_eq!(text.matches("<joint ").count(), 8);
        let bare = robot_urdf(&g, "ctbot", false).expect("urdf");
        assert!(!bare.contains("<collision>") && bare.contains("<robot name=\"ctbot\">"));
        let bad = RobotGeometry {
            tube_radius: -1.0,
            ..RobotGeometry::default()
        };
        assert!(robot_urdf(&bad, "ctbot", true).is_err());
    }
}
