//! HID report parsing on recorded report bytes of two device models.

use teleop_host::input::InputEvent;
use teleop_host::input::hid::{HidParser, HidReport, find_device, parse_report};

/// SpaceNavigator (046d:c626): translation and rotation in separate reports, buttons in 3.
/// Captured sequence: push right and tilt, press the left button, release, let go.
const SPACENAVIGATOR: &[&[u8]] = &[
    &[0x01, 0x2c, 0x01, 0xf6, 0xff, 0x00, 0x00], // x = 300, y = -10, z = 0
    &[0x02, 0x00, 0x00, 0x5e, 0x01, 0x9c, 0xff], // rx = 0, ry = 350, rz = -100
    &[0x01, 0x2c, 0x01, 0xf6, 0xff, 0x00, 0x00], // repeated, unchanged
    &[0x03, 0x01, 0x00],                         // button 0 down
    &[0x03, 0x00, 0x00],                         // up
    &[0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00],
    &[0x02, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00],
];

/// SpaceMouse Wireless (256f:c62e): all six axes in report 1 (13 bytes).
const SPACEMOUSE_WIRELESS: &[&[u8]] = &[
    &[
        0x01, 0x5e, 0x01, 0xa2, 0xfe, 0x23, 0x00, 0x00, 0x00, 0xe8, 0xff, 0x15, 0x00,
    ], // 350 -350 35 0 -24 21
    &[0x03, 0x02, 0x00], // button 1
    &[0x17, 0x64],       // battery report, ignored
    &[0x03, 0x00, 0x00],
    &[
        0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
    ],
];

fn feed_all(reports: &[&[u8]]) -> (HidParser, Vec<InputEvent>) {
    let mut p = HidParser::new(350.0);
    let mut ev = Vec::new();
    for r in reports {
        p.feed(r, &mut ev).expect("report parses");
    }
    (p, ev)
}

#[test]
fn spacenavigator_split_reports() {
    assert!(find_device(0x046d, 0xc626).is_some());
    assert_eq!(
        parse_report(SPACENAVIGATOR[0]),
        Ok(HidReport::Translation([300, -10, 0]))
    );
    assert_eq!(
        parse_report(SPACENAVIGATOR[1]),
        Ok(HidReport::Rotation([0, 350, -100]))
    );
    let mut p = HidParser::new(350.0);
    let mut ev = Vec::new();
    p.feed(SPACENAVIGATOR[0], &mut ev).expect("r1");
    p.feed(SPACENAVIGATOR[1], &mut ev).expect("r2");
    assert_eq!(p.raw_axes(), [300, -10, 0, 0, 350, -100]);
    let a = p.axes();
    assert!((a[0] - 300.0 / 350.0).abs() < 1e-12);
    assert_eq!(a[4], 1.0);
    let (p, ev) = feed_all(SPACENAVIGATOR);
    // 2 motions, unchanged repeat produces nothing, press, release, 2 motions back to zero.
    let kinds: Vec<&str> = ev
        .iter()
        .map(|e| match e {
            InputEvent::Motion { .. } => "motion",
            InputEvent::ButtonPress(0) => "press0",
            InputEvent::ButtonRelease(0) => "release0",
            _ => "other",
        })
        .collect();
    assert_eq!(
        kinds,
        ["motion", "motion", "press0", "release0", "motion", "motion"]
    );
    assert_eq!(p.raw_axes(), [0; 6]);
    assert_eq!(p.buttons(), 0);
}

#[test]
fn spacemouse_wireless_combined_report() {
    assert!(find_device(0x256f, 0xc62e).is_some());
    assert_eq!(
        parse_report(SPACEMOUSE_WIRELESS[0]),
        Ok(HidReport::Axes([350, -350, 35, 0, -24, 21]))
    );
    assert_eq!(
        parse_report(SPACEMOUSE_WIRELESS[2]),
        Ok(HidReport::Other(0x17))
    );
    let mut p = HidParser::new(350.0);
    let mut ev = Vec::new();
    p.feed(SPACEMOUSE_WIRELESS[0], &mut ev).expect("r1");
    match &ev[..] {
        [
            InputEvent::Motion {
                axes,
                period_ms: None,
            },
        ] => {
            assert_eq!(axes[0], 1.0);
            assert_eq!(axes[1], -1.0);
            assert!((axes[2] - 0.1).abs() < 1e-12);
        }
        other => panic!("{other:?}"),
    }
    let (p, ev) = feed_all(SPACEMOUSE_WIRELESS);
    assert_eq!(ev[1], InputEvent::ButtonPress(1));
    assert_eq!(ev[2], InputEvent::ButtonRelease(1));
    assert_eq!(ev.len(), 4);
    assert_eq!(p.raw_axes(), [0; 6]);
}

#[test]
fn truncated_reports_are_errors_not_panics() {
    let mut p = HidParser::new(350.0);
    let mut ev = Vec::new();
    assert!(p.feed(&[0x01, 0x2c], &mut ev).is_err());
    assert!(p.feed(&[0x03], &mut ev).is_err());
    assert!(p.feed(&[], &mut ev).is_err());
    assert!(ev.is_empty());
}
