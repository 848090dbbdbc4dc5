//! Needle localisation on the simulator's check scans (partial volume, streaks, noise,
//! other metal), against its truth: the figures of docs/PROCEDURE.md.

use procedure::eval::{Case, cases};
use procedure::scanner::{Anatomy, ScannerSettings};

fn run(slice_mm: f64, n: usize) -> Vec<Case> {
    let s = ScannerSettings {
        slice_mm,
        ..ScannerSettings::default()
    };
    let an = Anatomy::new(&s, [520.0, 620.0]);
    cases(&an, &s, n, 11)
}

fn check(c: &[Case], max_tip_mm: f64) {
    for x in c {
        eprintln!("{x:?}");
        // A needle is found when there is one, never when there is none (clips, leads).
        assert_eq!(x.found, x.needle, "{x:?}");
        if x.needle {
            assert!(x.tip_error_mm <= max_tip_mm, "{x:?}");
            assert!(x.axis_error_deg <= 2.0, "{x:?}");
        }
    }
    assert!(c.iter().any(|x| !x.needle && x.other_metal));
}

#[test]
fn thin_slices_within_a_millimetre() {
    check(&run(1.25, 12), 1.0);
}

#[test]
fn thick_slices_within_two_millimetres() {
    check(&run(5.0, 12), 2.0);
}
