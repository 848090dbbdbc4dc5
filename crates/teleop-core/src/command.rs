//! Command frames and the pivot: what the device's twist means.
//!
//! The guarded twist `[v, w]` (m/s, rad/s) is expressed in a command frame and turned into
//! the frame-6 twist of the paper's law (base frame, linear velocity of frame 6's origin):
//!
//! - `base`: the robot base's axes, about frame 6 (the paper);
//! - `tool`: the needle tip frame's axes (z = the needle axis), about the tip: a rotation
//!   swings the needle about its tip;
//! - `patient`: the patient's axes (the CT's LPS axes through the registration's rotation
//!   when one is configured, otherwise the scene frame), about frame 6.
//!
//! **Pivot** (a virtual remote centre of motion): with a pivot point `E` (a fixed skin
//! entry point), the needle line keeps passing through `E`: the rotation turns the needle
//! about `E`, only the translation along the needle axis is kept (advance and withdraw
//! through `E`), and a drift of the line off `E` is corrected.

use kinematics::{Pose, Real, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// The frame the device's twist is expressed in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CommandFrame {
    /// Robot base axes, about frame 6 (the paper).
    #[default]
    Base,
    /// Needle tip axes, about the tip.
    Tool,
    /// Patient axes (registration or scene frame), about frame 6.
    Patient,
}

/// Share of the pivot line's drift corrected per cycle.
const PIVOT_CORRECTION: Real = 0.2;

/// The frame-6 twist (base frame) for the device twist `v`, `w` given in `frame`.
/// `frames` are `fk_all` of the commanded configuration, `patient` the rotation base <-
/// patient axes, `pivot` the fixed point the needle line must pass through, `dt` the
/// period (s).
pub fn frame6_twist(
    frame: CommandFrame,
    patient: &Rotation3,
    pivot: Option<&Vector3>,
    frames: &[Pose; 8],
    v: &Vector3,
    w: &Vector3,
    dt: Real,
) -> (Vector3, Vector3) {
    let tip = &frames[7];
    let p6 = frames[5].translation.vector;
    let pt = tip.translation.vector;
    let (rot, about_tip) = match frame {
        CommandFrame::Base => (Rotation3::identity(), false),
        CommandFrame::Tool => (tip.rotation, true),
        CommandFrame::Patient => (*patient, false),
    };
    let (v, w) = (rot * v, rot * w);
    if let Some(e) = pivot {
        let a: Vector3 = tip.rotation.matrix().column(2).into_owned();
        let off = e - pt;
        let lateral = off - a * a.dot(&off);
        let v_tip = w.cross(&(pt - e)) + a * a.dot(&v) + lateral * (PIVOT_CORRECTION / dt);
        return (v_tip + w.cross(&(p6 - pt)), w);
    }
    if about_tip {
        (v + w.cross(&(p6 - pt)), w)
    } else {
        (v, w)
    }
}

/// `euler2mat(roll, pitch, yaw)`: rotation about x, then y, then z (fixed axes).
pub fn euler2mat(r: &Vector3) -> Rotation3 {
    Rotation3::from_euler_angles(r.x, r.y, r.z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kinematics::{JointVector, RobotModel, fk_all};

    fn frames() -> [Pose; 8] {
        let q = JointVector::from_column_slice(&[0.0, 0.0, 0.2, 0.1, -0.2, 0.15, 0.01]);
        fk_all(&RobotModel::paper(), &q)
    }

    /// Velocity of a point `p` of the body moving with frame 6's twist `(v6, w)`.
    fn at(v6: &Vector3, w: &Vector3, p6: &Vector3, p: &Vector3) -> Vector3 {
        v6 + w.cross(&(p - p6))
    }

    #[test]
    fn base_is_the_paper_and_tool_rotates_about_the_tip_in_tip_axes() {
        let f = frames();
        let (v, w) = (Vector3::new(0.01, 0.0, 0.0), Vector3::new(0.0, 0.1, 0.0));
        let id = Rotation3::identity();
        assert_eq!(
            frame6_twist(CommandFrame::Base, &id, None, &f, &v, &w, 0.0025),
            (v, w)
        );
        let (v6, w6) = frame6_twist(CommandFrame::Tool, &id, None, &f, &v, &w, 0.0025);
        let r = f[7].rotation;
        assert!((w6 - r * w).norm() < 1e-15);
        // The tip moves with the tool-frame translation only.
        let tip = at(&v6, &w6, &f[5].translation.vector, &f[7].translation.vector);
        assert!((tip - r * v).norm() < 1e-12);
    }

    #[test]
    fn the_pivot_keeps_the_entry_point_on_the_needle_line() {
        let f = frames();
        let a: Vector3 = f[7].rotation.matrix().column(2).into_owned();
        let e = f[7].translation.vector + a * 0.02;
        let (v, w) = (
            Vector3::new(0.01, -0.005, 0.002),
            Vector3::new(0.05, 0.1, -0.02),
        );
        let id = Rotation3::identity();
        let (v6, w6) = frame6_twist(CommandFrame::Base, &id, Some(&e), &f, &v, &w, 0.0025);
        // The needle point at E moves only along the needle axis.
        let ve = at(&v6, &w6, &f[5].translation.vector, &e);
        assert!((ve - a * a.dot(&ve)).norm() < 1e-12, "{ve}");
        assert!((a.dot(&ve) - a.dot(&v)).abs() < 1e-12);
    }
}
