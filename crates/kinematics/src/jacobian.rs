//! The analytic geometric Jacobian.
//!
//! Column `i` for joint `i` with axis `z_i` and origin `o_i` (frame `i` of the modified
//! DH chain, in the base frame), at the point `p`:
//! revolute `[z_i x (p - o_i); z_i]`, prismatic `[z_i; 0]`. Joints after the point's
//! frame have zero columns. `v = J qdot` gives the linear velocity of `p` and the angular
//! velocity of its frame, both in the base frame.

use crate::fk::{apply_tool, chain};
use crate::math::{Jacobian, JointVector, N_JOINTS, Pose, Vector3};
use crate::model::{JointKind, RobotModel};

/// Where the Jacobian's linear part is taken.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JacobianPoint {
    /// At the needle tip (frame 8).
    Tip,
    /// At the origin of frame 6 (column 7 is zero).
    Frame6,
}

/// Geometric Jacobian at `point` for configuration `q`.
pub fn jacobian(model: &RobotModel, q: &JointVector, point: JacobianPoint) -> Jacobian {
    // One pass of the chain keeping only each joint's axis and origin.
    let mut axes = [Vector3::zeros(); N_JOINTS];
    let mut origins = [Vector3::zeros(); N_JOINTS];
    let (n, stop) = match point {
        JacobianPoint::Tip => (N_JOINTS, N_JOINTS),
        JacobianPoint::Frame6 => (6, 6),
    };
    let (mut r, mut p) = chain(model, q, stop, |i, r, p| {
        axes[i] = r.column(2).into_owned();
        origins[i] = *p;
    });
    if point == JacobianPoint::Tip {
        apply_tool(model, &mut r, &mut p);
    }
    let mut j = Jacobian::zeros();
    for i in 0..n {
        fill_column(&mut j, i, model.joint(i).kind, &axes[i], &(p - origins[i]));
    }
    j
}

#[inline(always)]
fn fill_column(j: &mut Jacobian, i: usize, kind: JointKind, z: &Vector3, lever: &Vector3) {
    match kind {
        JointKind::Revolute => {
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&z.cross(lever));
            j.fixed_view_mut::<3, 1>(3, i).copy_from(z);
        }
        JointKind::Prismatic => {
            j.fixed_view_mut::<3, 1>(0, i).copy_from(z);
        }
    }
}

/// Geometric Jacobian at a point `p` (base frame) rigidly fixed to the frame of
/// [`crate::fk_all`] index `frame` (frame `frame + 1`; the tip, index 7, rides on frame
/// 7), from the frames [`crate::fk_all`] computed: joints `0..=min(frame, 6)` move it, the
/// others have zero columns. For velocity dampers on a robot part's witness point.
pub fn jacobian_at_point(
    model: &RobotModel,
    frames: &[Pose; 8],
    frame: usize,
    p: &Vector3,
) -> Jacobian {
    let mut j = Jacobian::zeros();
    for (i, f) in frames.iter().enumerate().take((frame + 1).min(N_JOINTS)) {
        let z: Vector3 = f.rotation.matrix().column(2).into_owned();
        fill_column(
            &mut j,
            i,
            model.joint(i).kind,
            &z,
            &(p - f.translation.vector),
        );
    }
    j
}

/// Geometric Jacobian from frames already computed by [`crate::fk_all`] (saves a second FK when
/// the caller needs both).
pub fn jacobian_from_frames(
    model: &RobotModel,
    frames: &[Pose; 8],
    point: JacobianPoint,
) -> Jacobian {
    let frame = match point {
        JacobianPoint::Tip => 7,
        JacobianPoint::Frame6 => 5,
    };
    jacobian_at_point(model, frames, frame, &frames[frame].translation.vector)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fk::fk_all;

    #[test]
    fn the_point_jacobian_is_the_tip_jacobian_at_the_tip_and_a_finite_difference_elsewhere() {
        let m = RobotModel::paper();
        let q = JointVector::from_column_slice(&[0.02, -0.01, 0.3, 0.2, -0.3, 0.1, 0.02]);
        let frames = fk_all(&m, &q);
        let tip = frames[7].translation.vector;
        let jt = jacobian_at_point(&m, &frames, 7, &tip);
        assert!((jt - jacobian(&m, &q, JacobianPoint::Tip)).abs().max() < 1e-12);
        // A point fixed in frame 5 (index 4): its velocity by finite differences.
        let local = Vector3::new(0.03, -0.01, 0.02);
        let at = |q: &JointVector| fk_all(&m, q)[4] * nalgebra::Point3::from(local);
        let p = at(&q).coords;
        let j = jacobian_at_point(&m, &frames, 4, &p);
        for i in 0..N_JOINTS {
            let mut qh = q;
            qh[i] += 1e-7;
            let fd = (at(&qh).coords - p) / 1e-7;
            let col: Vector3 = j.fixed_view::<3, 1>(0, i).into_owned();
            assert!((fd - col).norm() < 1e-6, "joint {i}: {fd} vs {col}");
        }
    }
}
