//! The generated MIRD-5 phantom against its equations.

use crate::common::{scene, structure};
use collision::math::Vector3;
use collision::phantom::{self, PhantomConfig, inside_lung, rib_bottom_cm};

/// Volume (cm^3) of a region by the midpoint rule on a cubic grid of step `h` (m).
fn integrate(inside: impl Fn(&Vector3) -> bool, lo: Vector3, hi: Vector3, h: f64) -> f64 {
    let n = ((hi - lo) / h).map(|v| v.ceil() as usize);
    let mut count = 0usize;
    for k in 0..n.z {
        for j in 0..n.y {
            for i in 0..n.x {
                if inside(&(lo + Vector3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * h))
                {
                    count += 1;
                }
            }
        }
    }
    count as f64 * h * h * h * 1e6
}

#[test]
fn lung_volumes_match_the_analytic_value_at_the_default_resolution() {
    let h = PhantomConfig::default().organ_resolution;
    for left in [true, false] {
        let s = if left { 1.0 } else { -1.0 };
        let m = phantom::lung_mesh(left, h).expect("lung mesh");
        let v = m.signed_volume() * 1e6;
        assert!((v - 1689.0).abs() / 1689.0 < 0.02, "lung volume {v} cm^3");
        // The equations themselves give about 1689 cm^3 (numerical integration).
        let a = Vector3::new(s * 0.035, -0.075, 0.435);
        let b = Vector3::new(s * 0.135, 0.075, 0.675);
        let exact = integrate(|p| inside_lung(p, left), a.inf(&b), a.sup(&b), 0.002);
        assert!((exact - 1689.0).abs() / 1689.0 < 0.01, "integrated {exact}");
        assert!((v - exact).abs() / exact < 0.02);
        // Extent as in PATIENT.md.
        let (lo, hi) = m.bbox();
        assert!((lo.z - 0.435).abs() < h && (hi.z - 0.675).abs() < h);
        assert!(
            (lo.x.abs().min(hi.x.abs()) - 0.035).abs() < h
                && (lo.x.abs().max(hi.x.abs()) - 0.135).abs() < h
        );
    }
}

#[test]
fn ribs_lie_at_the_heights_of_the_equations() {
    let s = scene();
    let ribs = &s.structures()[structure(s, "ribs")].mesh;
    let mut seen_bottom = [false; 12];
    let mut seen_top = [false; 12];
    for v in &ribs.vertices {
        let z = v.z * 100.0;
        let n =
            (1..=12).find(|&n| z >= rib_bottom_cm(n) - 1e-6 && z <= rib_bottom_cm(n) + 1.4 + 1e-6);
        let n = n.unwrap_or_else(|| panic!("rib vertex at z = {z} cm outside every rib"));
        seen_bottom[n - 1] |= (z - rib_bottom_cm(n)).abs() < 1e-6;
        seen_top[n - 1] |= (z - rib_bottom_cm(n) - 1.4).abs() < 1e-6;
        let r_out = (v.x / 0.17).powi(2) + (v.y / 0.098).powi(2);
        let r_in = (v.x / 0.164).powi(2) + (v.y / 0.092).powi(2);
        assert!(r_out <= 1.0 + 1e-9 && r_in >= 1.0 - 1e-9);
    }
    assert!(seen_bottom.iter().all(|&b| b) && seen_top.iter().all(|&t| t));
    assert_eq!(rib_bottom_cm(1), 35.3);
    assert!((rib_bottom_cm(12) - 66.1).abs() < 1e-9);
    // Inside test on the scene's mesh: in rib 3 at mid height, not in the gap above it.
    let ri = structure(s, "ribs");
    let mid = (rib_bottom_cm(3) + 0.7) / 100.0;
    let gap = (rib_bottom_cm(3) + 2.1) / 100.0;
    assert!(s.contains(ri, &Vector3::new(0.167, 0.0, mid)));
    assert!(!s.contains(ri, &Vector3::new(0.167, 0.0, gap)));
}

#[test]
fn other_structures_match_their_analytic_volumes() {
    let s = scene();
    let vol = |name: &str| s.structures()[structure(s, name)].mesh.signed_volume() * 1e6;
    let pi = std::f64::consts::PI;
    let checks = [
        ("skin", pi * 20.0 * 10.0 * 70.0, 0.01),
        ("spine", pi * 2.0 * 2.5 * 48.0, 0.02),
        (
            "heart",
            2.0 / 3.0 * pi * (4.0 * 4.0 * 7.0 + 3.99f64.powi(3)),
            0.03,
        ),
        ("ribs", 12.0 * pi * (17.0 * 9.8 - 16.4 * 9.2) * 1.4, 0.02),
    ];
    for (name, exact, tol) in checks {
        let v = vol(name);
        assert!((v - exact).abs() / exact < tol, "{name}: {v} vs {exact}");
    }
    // Scapulae: by integration of their inequality.
    let inside = |p: &Vector3| {
        let (x, y, z) = (p.x * 100.0, p.y * 100.0, p.z * 100.0);
        (x / 17.0).powi(2) + (y / 9.8).powi(2) >= 1.0
            && (x / 19.0).powi(2) + (y / 9.8).powi(2) <= 1.0
            && y > 0.0
            && (0.25..=1.25).contains(&(y / x.abs()))
            && (50.9..=67.3).contains(&z)
    };
    let exact = integrate(
        inside,
        Vector3::new(-0.2, 0.0, 0.505),
        Vector3::new(0.2, 0.1, 0.677),
        0.001,
    );
    let v = vol("scapulae");
    assert!((v - exact).abs() / exact < 0.04, "scapulae {v} vs {exact}");
    // Every structure is closed and outward (validated at generation).
    for st in s.structures() {
        assert!(st.mesh.signed_volume() > 0.0, "{}", st.name);
    }
}
