use super::*;
use imaging::volume::Volume;

fn breath(gating: bool) -> Breath {
    let o = BreathingOptions {
        gating,
        ..BreathingOptions::default()
    };
    let mut b = Breath::new(&o, 4, Vector3::new(-85.0, -30.0, 570.0)).expect("breath");
    b.advance_to(30.0);
    b
}

/// A model from the field itself at two breath values.
fn exact_model(b: &Breath) -> Correspondence {
    let t = Vector3::new(-85.0, -30.0, 570.0);
    Correspondence {
        exhale_surrogate: 0.1,
        exhale_target_lps_mm: (t + b.lung(&t, 0.1)).into(),
        inhale_surrogate: 1.1,
        inhale_target_lps_mm: (t + b.lung(&t, 1.1)).into(),
        exhale_skin_lps_mm: None,
        inhale_skin_lps_mm: None,
    }
}

#[test]
fn the_needle_advances_only_in_the_window_and_the_held_command_is_recorded() {
    let mut b = breath(true);
    let t0 = b.now();
    let n0 = b.samples.len();
    b.insert(5.0).expect("insert");
    let t1 = b.now();
    // Five seconds of advance take more than a breath: held, then resumed.
    assert!(t1 - t0 > 6.0, "{t0} -> {t1}");
    let kinds: Vec<&str> = b.events.iter().map(|e| e.kind.as_str()).collect();
    assert!(kinds.contains(&"insert_held") && kinds.contains(&"insert_resumed"));
    // The open time in between is the advance (to the recording's 25 Hz).
    let open = b.samples[n0..].iter().filter(|s| s.open).count() as f64 / 25.0;
    assert!((open - 5.0).abs() < 0.3, "open {open} s");
    // Every open sample lies in the end-expiration band of its breath.
    let r = b.record(None);
    assert!(
        r.inserts_held >= 1 && r.time_waited_s > 0.0,
        "{}",
        r.inserts_held
    );
    assert!(
        r.gated_duty_cycle > 0.1 && r.gated_duty_cycle < 0.6,
        "{}",
        r.gated_duty_cycle
    );
    let held = kinds.iter().filter(|k| **k == "insert_held").count();
    assert_eq!(held, r.inserts_held);
    // Without gating the same advance takes its own time.
    let mut b = breath(false);
    let t0 = b.now();
    b.insert(5.0).expect("insert");
    assert!((b.now() - t0 - 5.0).abs() < 0.02);
    assert!(b.events.is_empty());
}

#[test]
fn a_gated_scan_is_acquired_at_a_still_end_expiration() {
    let mut b = breath(true);
    for _ in 0..20 {
        let (s, at) = b.acquire().expect("scan");
        let e = b.estimate;
        // The lung over the X-ray time: within the band above the trough, and still.
        let (lo, hi) = s
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, c), &v| {
                (a.min(v), c.max(v))
            });
        assert!(hi - e.trough_level < 0.35 * e.amplitude, "{s:?} vs {e:?}");
        assert!(hi - lo < 0.15 * e.amplitude, "{s:?}");
        assert!((at.surrogate - s[0]).abs() < 0.15, "{at:?} {s:?}");
        b.advance(3.0);
    }
    let kinds: Vec<&str> = b.events.iter().map(|e| e.kind.as_str()).collect();
    assert_eq!(kinds.iter().filter(|k| **k == "breathe").count(), 20);
}

#[test]
fn the_model_predicts_the_target_and_following_it_bounds_the_force() {
    let mut b = breath(true);
    let m = exact_model(&b);
    let t = Vector3::new(-85.0, -30.0, 570.0);
    for s in [0.0, 0.4, 1.0, 1.8] {
        assert!((m.displacement(s) - b.lung(&t, s)).norm() < 1e-9);
    }
    b.set_model(m);
    let place = |b: &mut Breath| {
        let rest = b.relative(&t);
        b.embed(Some(Embedded {
            tip: t,
            dir: Vector3::new(0.09, 0.67, -0.73).normalize(),
            lung_mm: 38.0,
            rest,
        }));
    };
    place(&mut b);
    b.advance(120.0);
    let tracked = b.record(None);
    let mean =
        |b: &Breath| b.samples.iter().map(|s| s.force_n).sum::<f64>() / b.samples.len() as f64;
    // Held still (no tracking): the lung drags the needle to the limit every breath.
    let mut h = breath(false);
    h.set_model(m);
    place(&mut h);
    h.advance(120.0);
    let held = h.record(None);
    assert!(held.max_lateral_force_n <= 1.0 + 1e-12);
    assert!(held.compliant_hold_s > 20.0, "{}", held.compliant_hold_s);
    assert!(held.lateral_force_p95_n >= 0.99);
    // Following the model lowers the force (by 39 % here); the lung's lag behind the
    // belt keeps the rest (the compliant hold bounds it).
    assert!(
        mean(&b) < 0.75 * mean(&h),
        "tracked {} N, held {} N",
        mean(&b),
        mean(&h)
    );
    assert!(
        tracked.compliant_hold_s < 0.5 * held.compliant_hold_s,
        "{} vs {} s",
        tracked.compliant_hold_s,
        held.compliant_hold_s
    );
    assert!((tracked.in_lung_s - 120.0).abs() < 0.05);
    // The target's cranio-caudal travel: the field's at the target, over the breaths.
    assert!(held.target_motion_mm > 10.0, "{}", held.target_motion_mm);
}

#[test]
fn bad_settings_name_the_value_and_a_closed_gate_stops_the_wait() {
    let o = BreathingOptions {
        sample_hz: 5.0,
        ..BreathingOptions::default()
    };
    let e = Breath::new(&o, 1, Vector3::zeros()).err().expect("refused");
    assert!(e.contains("sample_hz"), "{e}");
    // A belt that reads nothing: the gate never opens; the wait ends with why.
    let dir = std::env::temp_dir().join(format!("ctbot-breath-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let flat = dir.join("flat.csv");
    std::fs::write(&flat, "0,0\n300,0\n").expect("csv");
    let o = BreathingOptions {
        max_wait_s: 5.0,
        recorded: Some(flat),
        ..BreathingOptions::default()
    };
    let mut b = Breath::new(&o, 1, Vector3::zeros()).expect("breath");
    let e = b.insert(1.0).expect_err("no window");
    assert!(e.contains("did not open in 5 s"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A closed, outward cube of side `a` (m) at `c` (m).
fn cube(c: Vector3<f64>, a: f64) -> collision::TriMesh {
    let h = a / 2.0;
    let vertices = (0..8)
        .map(|i| {
            c + Vector3::new(
                if i & 1 == 0 { -h } else { h },
                if i & 2 == 0 { -h } else { h },
                if i & 4 == 0 { -h } else { h },
            )
        })
        .collect();
    let triangles = vec![
        [0, 2, 1],
        [1, 2, 3],
        [4, 5, 6],
        [5, 7, 6],
        [0, 1, 4],
        [1, 5, 4],
        [2, 6, 3],
        [3, 6, 7],
        [0, 4, 2],
        [2, 4, 6],
        [1, 3, 5],
        [3, 7, 5],
    ];
    collision::TriMesh {
        vertices,
        triangles,
    }
}

#[test]
fn the_collision_scene_breathes_with_the_field() {
    use collision::{Structure, StructureKind};
    let cfg = collision::SceneConfig {
        patient: collision::scene::PatientConfig::None,
        ..Default::default()
    };
    let placement = imaging::patient::Placement {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0, 0.0, -0.5],
        nominal: true,
    };
    let at = |lps: [f64; 3]| placement.to_scene(&Vector3::from(lps));
    let scene = collision::Scene::from_structures(
        &cfg,
        vec![
            Structure {
                name: "skin".into(),
                kind: StructureKind::Skin,
                mesh: cube(at([0.0, 0.0, 600.0]), 0.3),
            },
            Structure {
                name: "right lung".into(),
                kind: StructureKind::Lung,
                mesh: cube(at([-85.0, -30.0, 570.0]), 0.05),
            },
        ],
    )
    .expect("scene");
    let field = MotionField::default();
    let moved = breathing_scene(&scene, &placement, &field, 1.5).expect("scene at inhale");
    for (a, b) in scene.structures().iter().zip(moved.structures()) {
        for (p, q) in a.mesh.vertices.iter().zip(&b.mesh.vertices) {
            let lps = placement.to_lps(p);
            let want = if a.kind == StructureKind::Lung {
                field.displacement(&lps, 1.5)
            } else {
                field.skin_displacement(1.5)
            };
            assert!((placement.to_lps(q) - lps - want).norm() < 1e-9);
        }
    }
    // The robot's clearance to the body moves by at most the body's motion.
    let q = kinematics::JointVector::zeros();
    let (c0, c1) = (
        patient_clearance(&scene, &q).expect("a body"),
        patient_clearance(&moved, &q).expect("a body"),
    );
    assert!(
        c0.is_finite() && (c0 - c1).abs() <= 0.0065,
        "{c0} -> {c1} m"
    );
    // The skin rose 6 mm anteriorly (-y).
    let skin = &moved.structures()[0].mesh.vertices[0];
    assert!(
        (placement.to_lps(skin).y - placement.to_lps(&scene.structures()[0].mesh.vertices[0]).y
            + 6.0)
            .abs()
            < 1e-9
    );
}

#[test]
fn the_pleura_is_where_the_line_first_meets_the_lung() {
    let grid = imaging::volume::Grid::axis_aligned([40, 4, 4], [1.0; 3], [0.0; 3]);
    let data = (0..40 * 16)
        .map(|i| if i % 40 >= 12 { -800.0 } else { 40.0 })
        .collect();
    let ct = Volume { grid, data };
    let d = pleura_depth(&ct, &Vector3::new(0.0, 2.0, 2.0), &Vector3::x(), 39.0).expect("the lung");
    assert!((d - 11.5).abs() <= 0.5, "{d}");
    assert_eq!(
        pleura_depth(&ct, &Vector3::new(0.0, 2.0, 2.0), &Vector3::x(), 10.0),
        None
    );
}
