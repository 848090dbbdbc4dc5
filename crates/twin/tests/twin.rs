//! The multibody against the kinematic model, and its static behaviour.

use kinematics::{JointVector, Vector3, fk_all, fk_tip};
use twin::{Tissue, Twin, TwinParams};

fn q_test() -> JointVector {
    JointVector::from_column_slice(&[0.05, -0.04, 0.3, 0.2, -0.3, 0.25, 0.03])
}

#[test]
fn links_follow_the_dh_model() {
    let mut t = Twin::new(TwinParams::default()).expect("twin");
    let q = q_test();
    t.reset(&q);
    let frames = fk_all(t.model(), &q);
    for (i, f) in frames.iter().take(7).enumerate() {
        let p = t.link_pose(i).expect("link");
        let dp = (p.translation.vector - f.translation.vector).norm();
        let dr = (p.rotation.matrix() - f.rotation.matrix()).norm();
        assert!(dp < 1e-5 && dr < 1e-5, "link {}: {dp} m, {dr}", i + 1);
    }
    assert!((t.joints() - q).norm() < 1e-6);
}

#[test]
fn motors_drive_the_joints_through_the_transmission() {
    let mut t = Twin::new(TwinParams::ideal().without_friction()).expect("twin");
    let q = q_test();
    let m = kinematics::mixing::actuators_from_joints(t.model(), &q);
    t.set_motors(&m);
    t.run_for(1.5);
    let err = t.joints() - q;
    // Gravity deflects the joints by g-load / k only: well below a millimetre / milliradian.
    assert!(err.amax() < 2e-3, "joints {:?} vs {:?}", t.joints(), q);
    assert!(
        t.joint_rates().amax() < 1e-3,
        "settled: {:?}",
        t.joint_rates()
    );
}

#[test]
fn more_compliance_more_deflection_under_a_tip_load() {
    let deflect = |scale: f64| {
        let mut p = TwinParams::ideal()
            .without_friction()
            .with_compliance_scale(scale);
        p.gravity = [0.0; 3];
        let mut t = Twin::new(p).expect("twin");
        let q = JointVector::from_column_slice(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.02]);
        t.reset(&q);
        let tip = fk_tip(t.model(), &q).translation.vector;
        let axis = Vector3::z();
        // The entry 10 mm above the tip: the tip is past the skin's tenting.
        t.set_tissue(Some(Tissue::chest_wall(tip - axis * 0.006, axis)));
        t.run_for(1.0);
        (t.tip_pose().translation.vector - tip).norm()
    };
    let stiff = deflect(1.0);
    let soft = deflect(4.0);
    assert!(stiff > 1e-6, "a load deflects: {stiff}");
    // The tissue's lateral spring at the entry holds the tip too, so four times the
    // compliance gives less than four times the deflection.
    assert!(soft > 1.5 * stiff, "{soft} vs {stiff}");
}
