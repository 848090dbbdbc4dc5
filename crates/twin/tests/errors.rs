//! Each mechanical error source of the twin alone, against its physics.

use kinematics::{ActuatorVector, JointVector, Vector3, fk_tip};
use twin::imperfections::{DhError, Imperfections, Tube};
use twin::{Tissue, Twin, TwinParams};

fn q0() -> JointVector {
    JointVector::from_column_slice(&[0.02, -0.01, 0.2, 0.1, -0.2, 0.15, 0.02])
}

/// A weightless, frictionless twin with `errors`.
fn twin_with(errors: Imperfections) -> Twin {
    let mut p = TwinParams {
        errors,
        ..TwinParams::ideal()
    }
    .without_friction();
    p.gravity = [0.0; 3];
    let mut t = Twin::new(p).expect("twin");
    t.reset(&q0());
    t
}

/// The joints after the motors come to `m` from `m + approach` (settled).
fn settle_from(t: &mut Twin, m: &ActuatorVector, approach: &ActuatorVector) -> JointVector {
    t.set_motors(&(m + approach));
    t.run_for(0.5);
    t.set_motors(m);
    t.run_for(1.0);
    t.joints()
}

#[test]
fn gearbox_backlash_shows_as_the_approach_direction() {
    let mut e = Imperfections::none();
    e.backlash_arcmin[3] = 60.0;
    let mut t = twin_with(e);
    let m = kinematics::mixing::actuators_from_joints(t.model(), &q0());
    let mut up = ActuatorVector::zeros();
    up[3] = 0.1;
    let from_above = settle_from(&mut t, &m, &up);
    let from_below = settle_from(&mut t, &m, &-up);
    // One degree of play at m4 moves q4, q5, q6 and q7 by the mixing's column 4.
    let b = 1.0f64.to_radians();
    let d = from_above - from_below;
    for (j, mix) in [(3, 0.45), (4, -0.35), (5, 0.94)] {
        assert!(
            (d[j] - mix * b).abs() < 2e-5,
            "q{}: {} vs {}",
            j + 1,
            d[j],
            mix * b
        );
    }
    assert!(d[0].abs() < 1e-6 && d[2].abs() < 1e-6);
}

#[test]
fn cable_slack_is_a_play_at_the_joint() {
    let mut e = Imperfections::none();
    e.cables[1].slack_mm = 0.2;
    let play = e.cables[1].play();
    assert!((play - 0.2e-3 / 0.014).abs() < 1e-12);
    let mut t = twin_with(e);
    let m = kinematics::mixing::actuators_from_joints(t.model(), &q0());
    let mut up = ActuatorVector::zeros();
    up[4] = 0.1;
    let d = settle_from(&mut t, &m, &up) - settle_from(&mut t, &m, &-up);
    assert!((d[4] - play).abs() < 2e-5, "{} vs {play}", d[4]);
    assert!(d[3].abs() < 1e-6 && d[5].abs() < 1e-6);
}

#[test]
fn a_pretensioned_pair_is_twice_as_stiff_until_one_cable_unloads() {
    let mut e = Imperfections::none();
    e.cables[0].pretension = 20.0;
    let t = twin_with(e.clone());
    let k = t.params().transmission[3].stiffness;
    let tau_u = e.cables[0].unloading_torque();
    assert!((tau_u - 2.0 * 20.0 * 0.011).abs() < 1e-12);
    // A motor offset that asks for half the unloading torque of a stiff pair, then
    // one that asks for three times it: the effort follows 2k, then k beyond.
    for (x, want) in [
        (0.25 * tau_u / k, 0.5 * tau_u),
        (
            1.5 * tau_u / k,
            tau_u + k * (1.5 * tau_u / k - tau_u / (2.0 * k)),
        ),
    ] {
        let mut t = twin_with(e.clone());
        let mut m = *t.motors();
        m[3] += x / 0.45;
        t.set_motors(&m);
        t.step();
        // The effort of the step, from the joint before it moved.
        let effort = t.transmission_efforts()[3];
        assert!(
            (effort - want).abs() < 0.06 * want,
            "effort {effort} vs {want}"
        );
    }
}

#[test]
fn the_tube_bends_as_a_cantilever_under_a_needle_force() {
    let tube = Tube {
        modulus: 70e9,
        outer_radius: 0.019,
        inner_radius: 0.017,
        length: 0.60,
    };
    let mut e = Imperfections::none();
    e.tube = Some(tube);
    let mut t = twin_with(e);
    let q = JointVector::from_column_slice(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.02]);
    t.reset(&q);
    let rigid = fk_tip(t.model(), &q);
    let axis: Vector3 = rigid.rotation.matrix().column(2).into_owned();
    // The tissue pushes back along the needle: a force along the tube's axis bends it
    // through its lever only; check the deflection against the beam formula.
    t.set_tissue(Some(Tissue::chest_wall(
        rigid.translation.vector - axis * 0.006,
        axis,
    )));
    // Step until the tissue pushes (the force of the last step is the one the tip pose
    // bends the tube with).
    for _ in 0..2000 {
        t.step();
        if t.needle_force().norm() > 0.5 {
            break;
        }
    }
    let f = t.needle_force();
    assert!(f.norm() > 0.5, "the tissue pushes: {f:?}");
    let frames = kinematics::fk_all(t.model(), &t.joints());
    let f3 = frames[2];
    let tip_rigid = fk_tip(t.model(), &t.joints()).translation.vector;
    let bent = t.tip_pose().translation.vector;
    let lever = tip_rigid - f3.translation.vector;
    let fl = f3.rotation.inverse() * f;
    let ml = f3.rotation.inverse() * lever.cross(&f);
    let (dx, ry) = tube.deflection(fl.x, ml.y);
    let (dy, rx) = tube.deflection(fl.y, -ml.x);
    let l3 = f3.rotation.inverse() * lever;
    // Tip displacement: the end's translation plus the end's rotation times the lever.
    let rot = Vector3::new(-rx, ry, 0.0);
    let want = f3.rotation * (Vector3::new(dx, dy, 0.0) + rot.cross(&l3));
    let got = bent - tip_rigid;
    assert!(got.norm() > 1e-6, "the tube bends: {got:?}");
    assert!(
        (got - want).norm() < 0.02 * want.norm() + 1e-9,
        "{got:?} vs {want:?}"
    );
}

#[test]
fn dh_errors_move_the_physical_robot_not_the_nominal_one() {
    let mut e = Imperfections::none();
    e.dh[4] = DhError {
        a: 0.3e-3,
        alpha: 0.0,
        d: 0.0,
        theta: 0.2f64.to_radians(),
    };
    let t = twin_with(e);
    let q = q0();
    let nominal = fk_tip(t.nominal_model(), &q).translation.vector;
    let physical = fk_tip(t.model(), &q).translation.vector;
    assert!((nominal - physical).norm() > 0.2e-3);
    assert!((t.tip_pose().translation.vector - physical).norm() < 1e-5);
    assert_eq!(t.nominal_model().params(), &TwinParams::default().model);
}

#[test]
fn bad_error_sources_are_refused() {
    let mut e = Imperfections::none();
    e.friction[2].static_ratio = 0.5;
    let p = TwinParams {
        errors: e,
        ..TwinParams::ideal()
    };
    let err = Twin::new(p).err().expect("refused").to_string();
    assert!(err.contains("q3") && err.contains("static ratio"), "{err}");
}
