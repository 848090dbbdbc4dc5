//! Integration tests of the kinematics crate: FK against an independent DH product,
//! the Jacobian against finite differences, mixing and encoder units, and IK round trips.

mod common {
    use kinematics::{JointVector, RobotModel};
    use proptest::prelude::*;

    /// Random configurations within the limits of the paper's model.
    pub fn in_limits() -> impl Strategy<Value = JointVector> {
        let m = RobotModel::paper();
        let (lo, hi) = (m.lower_limits(), m.upper_limits());
        proptest::collection::vec(0.0f64..=1.0, 7)
            .prop_map(move |u| JointVector::from_fn(|i, _| lo[i] + u[i] * (hi[i] - lo[i])))
    }
}

mod fk {
    use super::common::in_limits;
    use kinematics::{JointVector, RobotModel, fk_all, fk_frame6, fk_tip};
    use nalgebra::Matrix4;
    use proptest::prelude::*;
    use std::f64::consts::FRAC_PI_2;

    /// The paper's table written out again, independently of the crate's model, as
    /// homogeneous 4x4 products Rx(alpha) * Tx(a) * Rz(theta) * Tz(d).
    fn reference(q: &JointVector) -> [Matrix4<f64>; 8] {
        fn rx(a: f64) -> Matrix4<f64> {
            let (s, c) = a.sin_cos();
            Matrix4::new(1., 0., 0., 0., 0., c, -s, 0., 0., s, c, 0., 0., 0., 0., 1.)
        }
        fn rz(t: f64) -> Matrix4<f64> {
            let (s, c) = t.sin_cos();
            Matrix4::new(c, -s, 0., 0., s, c, 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.)
        }
        fn tx(a: f64) -> Matrix4<f64> {
            Matrix4::new(
                1., 0., 0., a, 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
            )
        }
        fn tz(d: f64) -> Matrix4<f64> {
            Matrix4::new(
                1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., d, 0., 0., 0., 1.,
            )
        }
        // (a, alpha, d, theta) per frame with q substituted.
        let rows = [
            (0.0, FRAC_PI_2, q[0], 0.0),
            (0.0, -FRAC_PI_2, q[1], 0.0),
            (0.0, 0.0, 0.0, q[2]),
            (0.0, FRAC_PI_2, 0.0, q[3] + FRAC_PI_2),
            (0.08, FRAC_PI_2, 0.0, q[4]),
            (0.08, FRAC_PI_2, 0.0, q[5] - FRAC_PI_2),
            (0.0557, -FRAC_PI_2, 0.0274 + q[6], 0.0),
            (0.0, 0.0, 0.115, FRAC_PI_2),
        ];
        let mut t = Matrix4::identity();
        let mut out = [Matrix4::identity(); 8];
        for (k, (a, alpha, d, theta)) in rows.iter().enumerate() {
            t = t * rx(*alpha) * tx(*a) * rz(*theta) * tz(*d);
            out[k] = t;
        }
        out
    }

    #[test]
    fn check_value_at_zero() {
        let m = RobotModel::paper();
        let tip = fk_tip(&m, &JointVector::zeros());
        let p = tip.translation.vector;
        assert!(
            (p.x + 0.0557).abs() < 1e-12 && p.y.abs() < 1e-12 && (p.z - 0.3024).abs() < 1e-12,
            "{p}"
        );
        let r = tip.rotation.matrix();
        let expected = [[0., 1., 0.], [-1., 0., 0.], [0., 0., 1.]];
        for i in 0..3 {
            for j in 0..3 {
                assert!((r[(i, j)] - expected[i][j]).abs() < 1e-12);
            }
        }
        assert!((fk_frame6(&m, &JointVector::zeros()).translation.vector.z - 0.16).abs() < 1e-12);
    }

    proptest! {
        #[test]
        fn all_frames_match_the_independent_product(q in in_limits()) {
            let m = RobotModel::paper();
            let frames = fk_all(&m, &q);
            let refs = reference(&q);
            for k in 0..8 {
                let diff = (frames[k].to_homogeneous() - refs[k]).abs().max();
                prop_assert!(diff < 1e-12, "frame {} differs by {}", k + 1, diff);
            }
            prop_assert_eq!(fk_tip(&m, &q), frames[7]);
            prop_assert_eq!(fk_frame6(&m, &q), frames[5]);
        }

        #[test]
        fn insertion_moves_the_tip_along_the_needle_axis(q in in_limits(), dq in 0.0f64..0.01) {
            let m = RobotModel::paper();
            let mut q2 = q;
            q2[6] = (q[6] + dq).min(0.1);
            let a = fk_tip(&m, &q);
            let b = fk_tip(&m, &q2);
            let axis = a.rotation.matrix().column(2).into_owned();
            let moved = b.translation.vector - a.translation.vector;
            prop_assert!((moved - axis * (q2[6] - q[6])).norm() < 1e-12);
        }
    }
}

mod jacobian {
    use super::common::in_limits;
    use kinematics::{JacobianPoint, JointVector, RobotModel, fk_frame6, fk_tip, jacobian};
    use nalgebra::Vector3;
    use proptest::prelude::*;

    /// Angular velocity from the skew-symmetric matrix (dR/dq) R^T, by central differences.
    fn angular(
        rp: &nalgebra::Rotation3<f64>,
        rm: &nalgebra::Rotation3<f64>,
        r: &nalgebra::Rotation3<f64>,
        h: f64,
    ) -> Vector3<f64> {
        let w = (rp.matrix() - rm.matrix()) / (2.0 * h) * r.matrix().transpose();
        Vector3::new(w[(2, 1)], w[(0, 2)], w[(1, 0)])
    }

    proptest! {
        #[test]
        fn matches_central_differences(q in in_limits()) {
            let m = RobotModel::paper();
            let h = 1e-6;
            for (point, f) in [
                (JacobianPoint::Tip, fk_tip as fn(&RobotModel, &JointVector) -> kinematics::Pose),
                (JacobianPoint::Frame6, fk_frame6),
            ] {
                let j = jacobian(&m, &q, point);
                for i in 0..7 {
                    let mut qp = q;
                    let mut qm = q;
                    qp[i] += h;
                    qm[i] -= h;
                    let (tp, tm) = (f(&m, &qp), f(&m, &qm));
                    let v = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
                    let w = angular(&tp.rotation, &tm.rotation, &f(&m, &q).rotation, h);
                    for r in 0..3 {
                        prop_assert!((j[(r, i)] - v[r]).abs() < 1e-7, "{:?} linear ({},{}): {} vs {}", point, r, i, j[(r, i)], v[r]);
                        prop_assert!((j[(r + 3, i)] - w[r]).abs() < 1e-7, "{:?} angular ({},{})", point, r, i);
                    }
                }
            }
        }
    }
}

mod mixing {
    use kinematics::mixing::*;
    use kinematics::{ActuatorVector, JointVector, Matrix7, RobotModel};
    use proptest::prelude::*;

    #[test]
    fn inverse_is_exact() {
        let m = RobotModel::paper();
        let prod = m.mixing() * m.mixing_inverse();
        assert!((prod - Matrix7::identity()).abs().max() < 1e-14);
        // Lower-triangular inverse.
        for r in 0..7 {
            for c in r + 1..7 {
                assert_eq!(m.mixing_inverse()[(r, c)], 0.0);
            }
        }
    }

    #[test]
    fn resolution_is_the_papers() {
        let m = RobotModel::paper();
        let deg = actuator_resolution_deg(&m);
        for i in 0..7 {
            // 360 deg / (2000 * 479) = 3.758e-4 deg, which the paper writes as 3.7e-4.
            assert!((deg[i] - 360.0 / 958_000.0).abs() < 1e-15);
            assert_eq!((deg[i] * 1e5).floor() / 1e5, 3.7e-4);
        }
        // Joint resolutions: q1 moves 5.73e-3 m per actuator radian.
        let jr = joint_resolution(&m);
        assert!((jr[0] - 5.73e-3 * 2.0 * std::f64::consts::PI / 958_000.0).abs() < 1e-18);
    }

    #[test]
    fn unrepresentable_counts_are_refused() {
        let m = RobotModel::paper();
        let mut q = JointVector::zeros();
        q[2] = f64::NAN;
        assert_eq!(
            counts_from_joints(&m, &q),
            Err(CountsError::NonFiniteJoint { joint: 2 })
        );
        let mut a = ActuatorVector::zeros();
        a[5] = 1e300;
        assert_eq!(
            counts_from_actuators(&m, &a),
            Err(CountsError::Unrepresentable { actuator: 5 })
        );
    }

    proptest! {
        #[test]
        fn positions_round_trip(q in super::common::in_limits()) {
            let m = RobotModel::paper();
            let back = joints_from_actuators(&m, &actuators_from_joints(&m, &q));
            prop_assert!((back - q).abs().max() < 1e-13);
        }

        #[test]
        fn counts_joint_counts_round_trip(c in proptest::array::uniform7(-50_000_000i64..50_000_000)) {
            let m = RobotModel::paper();
            let q = joints_from_counts(&m, &c);
            prop_assert_eq!(counts_from_joints(&m, &q), Ok(c));
        }

        #[test]
        fn efforts_conserve_power(tq in proptest::array::uniform7(-5.0f64..5.0), qd in proptest::array::uniform7(-1.0f64..1.0)) {
            let m = RobotModel::paper();
            let tau_q = JointVector::from_column_slice(&tq);
            let qdot = JointVector::from_column_slice(&qd);
            let tau_m = actuator_efforts_from_joint_efforts(&m, &tau_q);
            let mdot = actuators_from_joints(&m, &qdot);
            prop_assert!((tau_q.dot(&qdot) - tau_m.dot(&mdot)).abs() < 1e-10);
            let back = joint_efforts_from_actuator_efforts(&m, &tau_m);
            prop_assert!((back - tau_q).abs().max() < 1e-10);
        }
    }
}

mod ik {
    use kinematics::ik::{self, IkError, IkOptions, SolveOptions, Target, TaskFrame};
    use kinematics::rng::SplitMix64;
    use kinematics::{JointVector, Pose, RobotModel, Vector3, fk_frame6, fk_tip};

    const TOL_P: f64 = 1e-6;
    const TOL_R: f64 = 1e-5;

    fn needle_target(m: &RobotModel, q: &JointVector) -> Target {
        let tip = fk_tip(m, q);
        Target::Needle {
            tip: tip.translation.vector,
            axis: tip.rotation.matrix().column(2).into_owned(),
        }
    }

    fn check_needle(m: &RobotModel, q: &JointVector, t: &Target) -> bool {
        let Target::Needle { tip, axis } = t else {
            return false;
        };
        let f = fk_tip(m, q);
        let z = f.rotation.matrix().column(2).into_owned();
        (f.translation.vector - tip).norm() <= TOL_P && z.angle(axis) <= TOL_R && m.within_limits(q)
    }

    /// Angle between two rotations from the Frobenius distance: |Ra - Rb| = 2 sqrt(2) sin(a/2).
    fn angle_between(a: &nalgebra::Rotation3<f64>, b: &nalgebra::Rotation3<f64>) -> f64 {
        2.0 * ((a.matrix() - b.matrix()).norm() / (2.0 * 2f64.sqrt()))
            .min(1.0)
            .asin()
    }

    fn check_pose(m: &RobotModel, q: &JointVector, goal: &Pose) -> bool {
        let f = fk_tip(m, q);
        (f.translation.vector - goal.translation.vector).norm() <= TOL_P
            && angle_between(&f.rotation, &goal.rotation) <= TOL_R
            && m.within_limits(q)
    }

    /// Round trips from random reachable targets and independent random seeds; reports
    /// the success rates and asserts the goal of at least 99.9 %.
    #[test]
    fn round_trip_success_rate() {
        let m = RobotModel::paper();
        let opts = SolveOptions::default();
        let n = 10_000;
        let mut rng = SplitMix64::new(42);
        let (mut ok_needle, mut ok_pose) = (0, 0);
        for _ in 0..n {
            let answer = m.random_config(&mut rng);
            let seed = m.random_config(&mut rng);
            let t = needle_target(&m, &answer);
            if let Ok(s) = ik::solve(&m, &seed, &t, &opts) {
                assert!(
                    check_needle(&m, &s.q, &t),
                    "solution does not meet the tolerance"
                );
                ok_needle += 1;
            }
            let goal = fk_tip(&m, &answer);
            let t = Target::Pose {
                frame: TaskFrame::Tip,
                pose: goal,
            };
            if let Ok(s) = ik::solve(&m, &seed, &t, &opts) {
                assert!(check_pose(&m, &s.q, &goal), "{s:?}");
                ok_pose += 1;
            }
        }
        let rate_needle = ok_needle as f64 / n as f64;
        let rate_pose = ok_pose as f64 / n as f64;
        println!(
            "IK success: needle {:.2} %, pose {:.2} % of {n}",
            rate_needle * 100.0,
            rate_pose * 100.0
        );
        assert!(rate_needle >= 0.999, "needle success {rate_needle}");
        assert!(rate_pose >= 0.999, "pose success {rate_pose}");
    }

    #[test]
    fn teleop_steps_follow_a_moving_frame6_target() {
        let m = RobotModel::paper();
        let opts = IkOptions {
            locked: 1 << 6,
            ..IkOptions::default()
        };
        let mut q = JointVector::from_column_slice(&[0.01, -0.02, 0.3, 0.2, -0.3, 0.25, 0.02]);
        let mut target = fk_frame6(&m, &q);
        // 400 Hz for one second at 20 mm/s along x and 10 deg/s about z.
        let dp = Vector3::new(0.02 / 400.0, 0.0, 0.0);
        let dr =
            nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 10f64.to_radians() / 400.0);
        for _ in 0..400 {
            target = Pose::from_parts(
                (target.translation.vector + dp).into(),
                dr * target.rotation,
            );
            let s = ik::step(
                &m,
                &q,
                &Target::Pose {
                    frame: TaskFrame::Frame6,
                    pose: target,
                },
                &opts,
                2,
            )
            .expect("step");
            assert!(s.position_error < 1e-6, "lags by {}", s.position_error);
            assert!(s.orientation_error < 1e-5);
            assert_eq!(s.q[6], q[6], "q7 is locked");
            q = s.q;
        }
    }

    #[test]
    fn step_against_a_limit_is_flagged_and_stays_inside() {
        let m = RobotModel::paper();
        let q = JointVector::from_column_slice(&[0.149, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let f6 = fk_frame6(&m, &q);
        // Ask frame 6 to move 5 cm in the direction q1 moves it: beyond q1's limit.
        let dir = kinematics::jacobian(&m, &q, kinematics::JacobianPoint::Frame6)
            .fixed_view::<3, 1>(0, 0)
            .into_owned();
        let goal = Pose::from_parts((f6.translation.vector + dir * 0.05).into(), f6.rotation);
        let s = ik::step(
            &m,
            &q,
            &Target::Pose {
                frame: TaskFrame::Frame6,
                pose: goal,
            },
            &IkOptions::default(),
            3,
        )
        .expect("step");
        assert!(m.within_limits(&s.q));
        assert!(s.at_limit & 1 == 1, "q1 is at its limit: {:b}", s.at_limit);
    }

    #[test]
    fn unreachable_target_fails_with_a_typed_error_and_no_nan() {
        let m = RobotModel::paper();
        let far = Target::Needle {
            tip: Vector3::new(2.0, 0.0, 0.0),
            axis: Vector3::z(),
        };
        let opts = SolveOptions {
            max_restarts: 3,
            ..SolveOptions::default()
        };
        match ik::solve(&m, &JointVector::zeros(), &far, &opts) {
            Err(IkError::NotConverged {
                best,
                position_error,
                ..
            })
            | Err(IkError::JointLimit {
                best,
                position_error,
                ..
            }) => {
                assert!(position_error > 1.0);
                assert!(best.iter().all(|v| v.is_finite()) && m.within_limits(&best));
            }
            other => panic!("expected a convergence failure, got {other:?}"),
        }
    }

    #[test]
    fn bad_inputs_are_rejected() {
        let m = RobotModel::paper();
        let opts = SolveOptions::default();
        let zero_axis = Target::Needle {
            tip: Vector3::zeros(),
            axis: Vector3::zeros(),
        };
        assert!(matches!(
            ik::solve(&m, &JointVector::zeros(), &zero_axis, &opts),
            Err(IkError::InvalidInput(_))
        ));
        let nan = Target::Needle {
            tip: Vector3::new(f64::NAN, 0.0, 0.0),
            axis: Vector3::z(),
        };
        assert!(matches!(
            ik::solve(&m, &JointVector::zeros(), &nan, &opts),
            Err(IkError::InvalidInput(_))
        ));
        let mut q = JointVector::zeros();
        q[3] = f64::INFINITY;
        let t = Target::Needle {
            tip: Vector3::zeros(),
            axis: Vector3::z(),
        };
        assert!(matches!(
            ik::step(&m, &q, &t, &IkOptions::default(), 1),
            Err(IkError::InvalidInput(_))
        ));
        let bad = IkOptions {
            damping: -1.0,
            ..IkOptions::default()
        };
        assert!(matches!(
            ik::step(&m, &JointVector::zeros(), &t, &bad, 1),
            Err(IkError::InvalidInput(_))
        ));
    }

    #[test]
    fn null_space_motion_moves_away_from_limits_without_moving_the_needle() {
        let m = RobotModel::paper();
        let mut q = JointVector::from_column_slice(&[0.14, -0.14, 0.2, 0.8, -0.8, 0.8, 0.05]);
        let t = needle_target(&m, &q);
        let opts = IkOptions {
            null_space_gain: 0.05,
            ..IkOptions::default()
        };
        let dist = |q: &JointVector| -> f64 {
            (0..7)
                .map(|i| {
                    let j = m.joint(i);
                    ((q[i] - 0.5 * (j.lower + j.upper)) / (0.5 * (j.upper - j.lower))).powi(2)
                })
                .sum()
        };
        let before = dist(&q);
        for _ in 0..400 {
            let s = ik::step(&m, &q, &t, &opts, 2).expect("step");
            assert!(
                s.position_error < 1e-6 && s.orientation_error < 1e-5,
                "the needle stays put: {s:?}"
            );
            q = s.q;
        }
        assert!(
            dist(&q) < before * 0.99,
            "limit distance {before} -> {}",
            dist(&q)
        );
        assert!(check_needle(&m, &q, &t));
    }
}
