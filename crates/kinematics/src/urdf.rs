//! URDF export of the kinematic chain, so ROS tools, Pinocchio and roboticstoolbox load
//! the same robot.
//!
//! Each modified-DH row `Rx(alpha) Tx(a) Rz(theta) Tz(d)` becomes a URDF joint whose
//! origin is the row at q = 0 and whose axis is the child's z: for a revolute joint
//! `Rz(theta0 + q) Tz(d0) = Rz(theta0) Tz(d0) Rz(q)`, and for a prismatic one
//! `Rz(theta0) Tz(d0 + q) = Rz(theta0) Tz(d0) Tz(q)`, so the chain is exact.
//! Links are `base_link`, `link1`..`link7` and `needle_tip` (a fixed joint). Written
//! to any [`core::fmt::Write`]: no allocation.

use crate::math::{N_JOINTS, Pose, Real, Rotation3, Vector3};
use crate::model::{DhRow, JointKind, RobotModel};
use core::fmt::{self, Write};
use nalgebra::Translation3;

/// No-load speed of the Maxon RE 339152 at the gearbox output: 10 900 rpm / 479, in rad/s.
pub const ACTUATOR_NO_LOAD_SPEED: Real = 10_900.0 / 479.0 * 2.0 * core::f64::consts::PI / 60.0;
/// Rated torque of the Maxon 370805 gearbox output (Nm).
pub const ACTUATOR_RATED_TORQUE: Real = 3.4;

/// A collision or visual shape attached to one link, in that link's frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum UrdfShape {
    /// A cylinder along the shape frame's z axis.
    Cylinder {
        /// Radius (m).
        radius: Real,
        /// Length (m).
        length: Real,
    },
    /// A box with full side lengths (m).
    Box {
        /// Side lengths x, y, z (m).
        size: Vector3,
    },
    /// A sphere.
    Sphere {
        /// Radius (m).
        radius: Real,
    },
}

/// One shape placed in a link frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UrdfGeometry {
    /// Link index: 0 = `base_link`, 1..=7 = `link1`..`link7`, 8 = `needle_tip`.
    pub link: usize,
    /// Pose of the shape in the link frame.
    pub origin: Pose,
    /// The shape.
    pub shape: UrdfShape,
}

fn row_pose(row: &DhRow) -> Pose {
    let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), row.alpha);
    let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), row.theta);
    let tx = Pose::from_parts(Translation3::new(row.a, 0.0, 0.0), Rotation3::identity());
    let tz = Pose::from_parts(Translation3::new(0.0, 0.0, row.d), Rotation3::identity());
    Pose::from_parts(Translation3::identity(), rx)
        * tx
        * Pose::from_parts(Translation3::identity(), rz)
        * tz
}

/// Cleans values that are zero up to rounding, so the file reads `0` rather than `6e-17`.
fn c(v: Real) -> Real {
    if v.abs() < 1e-15 { 0.0 } else { v }
}

fn write_origin(w: &mut impl Write, p: &Pose) -> fmt::Result {
    let t = p.translation.vector;
    let (r, pi, y) = p.rotation.euler_angles();
    write!(
        w,
        "<origin xyz=\"{} {} {}\" rpy=\"{} {} {}\"/>",
        c(t.x),
        c(t.y),
        c(t.z),
        c(r),
        c(pi),
        c(y)
    )
}

fn link_name(i: usize) -> LinkName {
    LinkName(i)
}

struct LinkName(usize);
impl fmt::Display for LinkName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            0 => f.write_str("base_link"),
            8 => f.write_str("needle_tip"),
            i => write!(f, "link{i}"),
        }
    }
}

fn write_shape(w: &mut impl Write, g: &UrdfGeometry) -> fmt::Result {
    w.write_str("    <collision>")?;
    write_origin(w, &g.origin)?;
    match g.shape {
        UrdfShape::Cylinder { radius, length } => write!(
            w,
            "<geometry><cylinder radius=\"{radius}\" length=\"{length}\"/></geometry>"
        )?,
        UrdfShape::Box { size } => write!(
            w,
            "<geometry><box size=\"{} {} {}\"/></geometry>",
            size.x, size.y, size.z
        )?,
        UrdfShape::Sphere { radius } => {
            write!(w, "<geometry><sphere radius=\"{radius}\"/></geometry>")?
        }
    }
    w.write_str("</collision>\n")
}

/// Writes the robot as URDF: the kinematic chain with joint limits, effort and velocity
/// limits (rated torque and no-load speed of the drive through the diagonal of the
/// mixing matrix), and the given collision shapes.
pub fn write_urdf(
    model: &RobotModel,
    name: &str,
    geometry: &[UrdfGeometry],
    w: &mut impl Write,
) -> fmt::Result {
    writeln!(w, "<?xml version=\"1.0\"?>")?;
    writeln!(
        w,
        "<!-- Generated from the kinematics crate's robot model (modified DH). -->"
    )?;
    writeln!(w, "<robot name=\"{name}\">")?;
    for link in 0..=N_JOINTS + 1 {
        writeln!(w, "  <link name=\"{}\">", link_name(link))?;
        for g in geometry.iter().filter(|g| g.link == link) {
            write_shape(w, g)?;
        }
        writeln!(w, "  </link>")?;
    }
    for i in 0..N_JOINTS {
        let j = model.joint(i);
        let kind = match j.kind {
            JointKind::Revolute => "revolute",
            JointKind::Prismatic => "prismatic",
        };
        let ratio = model.mixing()[(i, i)].abs();
        writeln!(w, "  <joint name=\"q{}\" type=\"{kind}\">", i + 1)?;
        writeln!(
            w,
            "    <parent link=\"{}\"/><child link=\"{}\"/>",
            link_name(i),
            link_name(i + 1)
        )?;
        w.write_str("    ")?;
        write_origin(w, &row_pose(&j.dh))?;
        writeln!(w)?;
        writeln!(w, "    <axis xyz=\"0 0 1\"/>")?;
        writeln!(
            w,
            "    <limit lower=\"{}\" upper=\"{}\" effort=\"{}\" velocity=\"{}\"/>",
            j.lower,
            j.upper,
            ACTUATOR_RATED_TORQUE / ratio,
            ACTUATOR_NO_LOAD_SPEED * ratio
        )?;
        writeln!(w, "  </joint>")?;
    }
    writeln!(w, "  <joint name=\"tool\" type=\"fixed\">")?;
    writeln!(
        w,
        "    <parent link=\"link7\"/><child link=\"needle_tip\"/>"
    )?;
    w.write_str("    ")?;
    write_origin(w, &row_pose(&model.params().tool))?;
    writeln!(w)?;
    writeln!(w, "  </joint>")?;
    writeln!(w, "</robot>")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{JointVector, fk_all};

    /// The URDF origins, composed with Rz(q)/Tz(q), reproduce FK.
    #[test]
    fn joint_origins_compose_to_fk() {
        let m = RobotModel::paper();
        let q = JointVector::from_column_slice(&[0.01, -0.02, 0.3, 0.2, -0.4, 0.5, 0.03]);
        let mut t = Pose::identity();
        let frames = fk_all(&m, &q);
        for i in 0..N_JOINTS {
            let motion = match m.joint(i).kind {
                JointKind::Revolute => Pose::from_parts(
                    Translation3::identity(),
                    Rotation3::from_axis_angle(&Vector3::z_axis(), q[i]),
                ),
                JointKind::Prismatic => {
                    Pose::from_parts(Translation3::new(0.0, 0.0, q[i]), Rotation3::identity())
                }
            };
            t = t * row_pose(&m.joint(i).dh) * motion;
            assert!(
                (t.to_homogeneous() - frames[i].to_homogeneous())
                    .abs()
                    .max()
                    < 1e-12
            );
        }
        t *= row_pose(&m.params().tool);
        assert!(
            (t.to_homogeneous() - frames[7].to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
    }

    struct Counter(usize, usize);
    impl Write for Counter {
        fn write_str(&mut self, s: &str) -> fmt::Result {
            self.0 += s.matches("<joint ").count();
            self.1 += s.matches("<link ").count();
            Ok(())
        }
    }

    #[test]
    fn writes_eight_joints_and_nine_links() {
        let mut c = Counter(0, 0);
        write_urdf(&RobotModel::paper(), "ctbot", &[], &mut c).expect("write");
        assert_eq!((c.0, c.1), (8, 9));
    }
}
