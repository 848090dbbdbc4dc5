//! Registration against known transforms with noise; refusals of degenerate sets.

use imaging::register::{RegisterOptions, RegistrationError, register_fiducials, register_points};
use kinematics::rng::SplitMix64;
use nalgebra::{Rotation3, Vector3};

fn gauss(rng: &mut SplitMix64) -> f64 {
    let u1 = rng.next_f64().max(1e-12);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * rng.next_f64()).cos()
}

fn fiducials(rng: &mut SplitMix64, n: usize) -> Vec<Vector3<f64>> {
    (0..n)
        .map(|_| {
            Vector3::new(
                rng.next_f64() - 0.5,
                rng.next_f64() - 0.5,
                rng.next_f64() - 0.5,
            ) * 200.0
        })
        .collect()
}

#[test]
fn recovers_known_transforms_with_noise() {
    let mut rng = SplitMix64::new(11);
    for trial in 0..20 {
        let r = Rotation3::from_euler_angles(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng));
        let t = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * 0.2;
        let lps = fiducials(&mut rng, 8);
        let sigma_mm = 0.3;
        let base: Vector3<f64> = Vector3::zeros();
        let robot: Vec<Vector3<f64>> = lps
            .iter()
            .map(|p| {
                r * (p * 1e-3)
                    + t
                    + base
                    + Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng))
                        * sigma_mm
                        * 1e-3
            })
            .collect();
        let reg = register_points(&robot, &lps, &RegisterOptions::default()).expect("register");
        let angle = (reg.rotation_matrix() * r.matrix().transpose()).trace();
        let angle = ((angle - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(angle < 0.5, "trial {trial}: rotation off by {angle} deg");
        // A point inside the fiducials is mapped within about the noise.
        let q = Vector3::new(10.0, -20.0, 5.0);
        let err = (reg.to_base(&q) - (r * (q * 1e-3) + t)).norm() * 1e3;
        assert!(err < 4.0 * sigma_mm, "trial {trial}: {err} mm");
        assert!(
            reg.fre_mm > 0.1 * sigma_mm && reg.fre_mm < 3.0 * sigma_mm,
            "FRE {}",
            reg.fre_mm
        );
        let tre = reg.tre_loo_mm.expect("8 points");
        assert!(
            tre >= reg.fre_mm,
            "leave-one-out {tre} below FRE {}",
            reg.fre_mm
        );
        assert!(reg.outliers.is_empty(), "{:?}", reg.loo_errors_mm);
    }
}

#[test]
fn flags_an_outlier_and_refuses_degenerate_sets() {
    let mut rng = SplitMix64::new(5);
    let lps = fiducials(&mut rng, 7);
    let mut robot: Vec<Vector3<f64>> = lps
        .iter()
        .map(|p| p * 1e-3 + Vector3::new(0.1, 0.0, 0.3))
        .collect();
    robot[4].x += 0.015; // 15 mm: a fiducial picked wrongly
    let reg = register_points(&robot, &lps, &RegisterOptions::default()).expect("register");
    assert_eq!(reg.outliers, vec![4], "{:?}", reg.loo_errors_mm);
    // The checked registration refuses the same set, naming the fiducial.
    match register_fiducials(&robot, &lps) {
        Err(e @ RegistrationError::Outliers { .. }) => {
            let RegistrationError::Outliers { indices, .. } = &e else {
                unreachable!()
            };
            assert_eq!(indices, &vec![4]);
            assert!(e.to_string().contains("fiducials [4]"), "{e}");
        }
        other => panic!("{other:?}"),
    }
    assert!(register_fiducials(&robot[..4], &lps[..4]).is_ok());
    let o = RegisterOptions::default();
    assert_eq!(
        register_points(&robot[..2], &lps[..2], &o),
        Err(RegistrationError::TooFewPoints(2))
    );
    assert!(matches!(
        register_points(&robot, &lps[..6], &o),
        Err(RegistrationError::CountMismatch { robot: 7, image: 6 })
    ));
    let line: Vec<Vector3<f64>> = (0..5)
        .map(|i| {
            Vector3::new(1.0, 2.0, 3.0) * (i as f64 * 20.0)
                + Vector3::new(0.0, 0.5 * (i % 2) as f64, 0.0)
        })
        .collect();
    let rl: Vec<Vector3<f64>> = line.iter().map(|p| p * 1e-3).collect();
    assert!(matches!(
        register_points(&rl, &line, &o),
        Err(RegistrationError::Collinear { .. })
    ));
    let mut bad = lps.clone();
    bad[1].y = f64::NAN;
    assert_eq!(
        register_points(&robot, &bad, &o),
        Err(RegistrationError::NonFinite(1))
    );
}
