//! The frames between Slicer and the robot: the CT frame (Slicer's world, mm), the robot
//! base frame and the scene frame (m).
//!
//! The calibration is the CT-to-robot transform `T` (`p_robot = T p_ct`), as Slicer sends
//! it (translation in mm). The robot's base pose `B` places the base in the scene, so a
//! CT point is `B T p_ct` in the scene. Until a calibration arrives, poses are streamed
//! in the robot base frame; on a CT session the scan's placement in the session (its
//! `[registration]` or the nominal placement) is the calibration until Slicer sends one.

use kinematics::{Matrix3, Pose, Rotation3, Vector3};
use nalgebra::{Point3, Translation3};

/// How far `R^T R` may be from the identity for a calibration to count as rigid.
pub const RIGID_TOLERANCE: f64 = 1e-3;

/// The robot base in the scene and the calibration.
#[derive(Clone, Copy, Debug)]
pub struct Frames {
    base: Pose,
    robot_from_ct: Option<Pose>,
    source: &'static str,
}

/// A pose (m) as an OpenIGTLink TRANSFORM (translation in mm).
pub fn igtl_from_pose(p: &Pose) -> [[f32; 4]; 3] {
    let r = p.rotation.matrix();
    let t = p.translation.vector * 1e3;
    let mut m = [[0f32; 4]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        *row = [
            r[(i, 0)] as f32,
            r[(i, 1)] as f32,
            r[(i, 2)] as f32,
            t[i] as f32,
        ];
    }
    m
}

/// An OpenIGTLink TRANSFORM (translation in mm) as a pose (m); a transform that is not
/// rigid (rotation not orthonormal, or a reflection) is refused with the reason.
pub fn pose_from_igtl(m: &[[f32; 4]; 3]) -> Result<Pose, String> {
    let r = Matrix3::from_fn(|i, j| m[i][j] as f64);
    let err = (r.transpose() * r - Matrix3::identity()).amax();
    if err > RIGID_TOLERANCE || r.determinant() <= 0.0 {
        return Err(format!(
            "not a rigid transform (|R^T R - I| = {err:.2e}, det R = {:.3})",
            r.determinant()
        ));
    }
    // Re-orthonormalise the float32 rotation.
    let rot = Rotation3::from_matrix_eps(&r, 1e-12, 100, Rotation3::identity());
    let t = Vector3::new(m[0][3] as f64, m[1][3] as f64, m[2][3] as f64) * 1e-3;
    Ok(Pose::from_parts(Translation3::from(t), rot))
}

impl Frames {
    /// The frames of a robot based at `base` (its pose in the scene), not calibrated.
    pub fn new(base: Pose) -> Self {
        Self {
            base,
            robot_from_ct: None,
            source: "none",
        }
    }

    /// The frames of a CT session: the scan's placement in the session is the CT-to-robot
    /// transform until a calibration arrives; `nominal` says whether the placement is.
    pub fn placed(base: Pose, robot_from_ct: Pose, nominal: bool) -> Self {
        Self {
            base,
            robot_from_ct: Some(robot_from_ct),
            source: if nominal { "nominal" } else { "registration" },
        }
    }

    /// Sets the CT-to-robot transform Slicer sent.
    pub fn set_calibration(&mut self, robot_from_ct: Pose) {
        self.robot_from_ct = Some(robot_from_ct);
        self.source = "calibration";
    }

    /// Where the CT-to-robot transform comes from: `calibration` (Slicer's),
    /// `registration` or `nominal` (the CT session's placement of the scan), or `none`.
    pub fn calibration_source(&self) -> &'static str {
        self.source
    }

    /// The CT-to-robot transform, once received.
    pub fn calibration(&self) -> Option<&Pose> {
        self.robot_from_ct.as_ref()
    }

    /// A CT point (mm) in the scene frame (m); `None` before the calibration.
    pub fn scene_from_ct_mm(&self, p: &[f32; 3]) -> Option<Vector3> {
        let t = self.robot_from_ct?;
        let p = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64) * 1e-3;
        Some((self.base * t * p).coords)
    }

    /// A scene point (m) in the streamed frame (CT once calibrated, else the robot base),
    /// mm.
    pub fn ct_mm_from_scene(&self, p: &Vector3) -> [f32; 3] {
        let robot = self.base.inverse() * Point3::from(*p);
        let q = match &self.robot_from_ct {
            Some(t) => t.inverse() * robot,
            None => robot,
        };
        [(q.x * 1e3) as f32, (q.y * 1e3) as f32, (q.z * 1e3) as f32]
    }

    /// A pose in the robot base frame as streamed: in the CT frame once calibrated.
    pub fn streamed(&self, robot_pose: &Pose) -> Pose {
        match &self.robot_from_ct {
            Some(t) => t.inverse() * robot_pose,
            None => *robot_pose,
        }
    }

    /// The name of the streamed frame (`CT` or `ROBOT`).
    pub fn streamed_frame(&self) -> &'static str {
        if self.robot_from_ct.is_some() {
            "CT"
        } else {
            "ROBOT"
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(axis: Vector3, angle: f64, t: Vector3) -> Pose {
        Pose::from_parts(
            Translation3::from(t),
            Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle),
        )
    }

    #[test]
    fn a_ct_point_goes_to_the_scene_and_back() {
        let base = pose(Vector3::z(), 0.3, Vector3::new(0.1, -0.2, 0.5));
        let calib = pose(
            Vector3::new(1.0, 2.0, 0.5),
            -1.1,
            Vector3::new(0.02, 0.3, -0.1),
        );
        let mut f = Frames::new(base);
        assert!(f.scene_from_ct_mm(&[1.0, 2.0, 3.0]).is_none());
        f.set_calibration(pose_from_igtl(&igtl_from_pose(&calib)).expect("rigid"));
        let p_ct = [-85.0f32, 40.0, 120.0];
        let s = f.scene_from_ct_mm(&p_ct).expect("calibrated");
        let expect = base * calib * Point3::new(-0.085, 0.04, 0.12);
        assert!((s - expect.coords).norm() < 1e-6);
        let back = f.ct_mm_from_scene(&s);
        for i in 0..3 {
            assert!((back[i] - p_ct[i]).abs() < 1e-3, "{back:?}");
        }
        let tip = pose(Vector3::x(), 0.2, Vector3::new(0.3, 0.0, 0.1));
        let st = f.streamed(&tip);
        assert!(((calib * st).translation.vector - tip.translation.vector).norm() < 1e-6);
    }

    #[test]
    fn a_scaled_or_mirrored_calibration_is_refused() {
        let mut m = igtl_from_pose(&Pose::identity());
        m[0][0] = 2.0;
        assert!(pose_from_igtl(&m).is_err());
        let mut m = igtl_from_pose(&Pose::identity());
        m[2][2] = -1.0;
        let e = pose_from_igtl(&m).expect_err("a reflection");
        assert!(e.contains("det"), "{e}");
    }
}
