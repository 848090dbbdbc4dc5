//! Forward kinematics.
//!
//! Frame `n+1` from frame `n` (modified DH): `T = Rx(alpha) Tx(a) Rz(theta) Tz(d)`, i.e.
//!
//! ```text
//!     [ ct      -st      0    a      ]
//! T = [ st*ca    ct*ca  -sa  -sa*d   ]
//!     [ st*sa    ct*sa   ca   ca*d   ]
//!     [ 0        0       0    1      ]
//! ```

use crate::math::{JointVector, Matrix3, N_FRAMES, N_JOINTS, Pose, Real, Rotation3, Vector3};
use crate::model::{JointKind, RobotModel};
use nalgebra::Translation3;

/// One DH row with its trigonometry evaluated.
struct Row {
    a: Real,
    ca: Real,
    sa: Real,
    ct: Real,
    st: Real,
    d: Real,
}

/// Applies one DH row to the running rotation `r` and position `p` in place, column
/// by column: with `u = ca r1 + sa r2`, the new columns are `ct r0 + st u`,
/// `ct u - st r0`, `ca r2 - sa r1`, and the origin moves by `a r0 + d z'`.
#[inline(always)]
fn apply_row(r: &mut Matrix3, p: &mut Vector3, row: Row) {
    let Row {
        a,
        ca,
        sa,
        ct,
        st,
        d,
    } = row;
    let r0 = r.column(0).into_owned();
    let r1 = r.column(1).into_owned();
    let r2 = r.column(2).into_owned();
    let u = r1 * ca + r2 * sa;
    let z = r2 * ca - r1 * sa;
    *p += r0 * a + z * d;
    r.set_column(0, &(r0 * ct + u * st));
    r.set_column(1, &(u * ct - r0 * st));
    r.set_column(2, &z);
}

#[inline(always)]
fn joint_row(model: &RobotModel, i: usize, q: Real) -> Row {
    let j = model.joint(i);
    let (ct, st, d) = match j.kind {
        JointKind::Revolute => {
            let (st, ct) = libm::sincos(j.dh.theta + q);
            (ct, st, j.dh.d)
        }
        // theta is constant: its cosine and sine were computed with the model.
        JointKind::Prismatic => (model.cos_theta[i], model.sin_theta[i], j.dh.d + q),
    };
    Row {
        a: j.dh.a,
        ca: model.cos_alpha[i],
        sa: model.sin_alpha[i],
        ct,
        st,
        d,
    }
}

#[inline(always)]
fn pose(r: Matrix3, p: Vector3) -> Pose {
    Pose::from_parts(Translation3::from(p), Rotation3::from_matrix_unchecked(r))
}

/// Runs the chain up to and including joint frame `n_joints` (1..=7), calling `visit`
/// with each frame's rotation and origin.
#[inline(always)]
pub(crate) fn chain(
    model: &RobotModel,
    q: &JointVector,
    n_joints: usize,
    mut visit: impl FnMut(usize, &Matrix3, &Vector3),
) -> (Matrix3, Vector3) {
    let mut r = Matrix3::identity();
    let mut p = Vector3::zeros();
    for i in 0..n_joints {
        apply_row(&mut r, &mut p, joint_row(model, i, q[i]));
        visit(i, &r, &p);
    }
    (r, p)
}

#[inline(always)]
pub(crate) fn apply_tool(model: &RobotModel, r: &mut Matrix3, p: &mut Vector3) {
    let t = &model.params().tool;
    let (ct, st) = model.tool_cs;
    let row = Row {
        a: t.a,
        ca: model.cos_alpha[7],
        sa: model.sin_alpha[7],
        ct,
        st,
        d: t.d,
    };
    apply_row(r, p, row);
}

/// All eight frames in one pass: index `k` holds frame `k+1` in the base frame
/// (`[0..7]` are the joint frames 1..7, `[7]` is the needle tip, frame 8).
pub fn fk_all(model: &RobotModel, q: &JointVector) -> [Pose; N_FRAMES] {
    let mut out = [Pose::identity(); N_FRAMES];
    let (mut r, mut p) = chain(model, q, N_JOINTS, |i, r, p| out[i] = pose(*r, *p));
    apply_tool(model, &mut r, &mut p);
    out[N_FRAMES - 1] = pose(r, p);
    out
}

/// The needle tip (frame 8) in the base frame. Its z axis is the needle axis, pointing
/// toward the patient.
pub fn fk_tip(model: &RobotModel, q: &JointVector) -> Pose {
    let (mut r, mut p) = chain(model, q, N_JOINTS, |_, _, _| {});
    apply_tool(model, &mut r, &mut p);
    pose(r, p)
}

/// Frame 6 (the frame the teleoperation target moves; q7 does not affect it).
pub fn fk_frame6(model: &RobotModel, q: &JointVector) -> Pose {
    let (r, p) = chain(model, q, 6, |_, _, _| {});
    pose(r, p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_check_value_at_zero() {
        let m = RobotModel::paper();
        let tip = fk_tip(&m, &JointVector::zeros());
        let t = tip.translation.vector;
        assert!(
            (t - Vector3::new(-0.0557, 0.0, 0.3024)).norm() < 1e-12,
            "{t}"
        );
        let expected = Matrix3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        assert!((tip.rotation.matrix() - expected).norm() < 1e-12);
        let f6 = fk_frame6(&m, &JointVector::zeros());
        assert!((f6.translation.vector - Vector3::new(0.0, 0.0, 0.16)).norm() < 1e-12);
        let all = fk_all(&m, &JointVector::zeros());
        assert_eq!(all[7], tip);
        assert_eq!(all[5], f6);
    }
}
