//! Scripted input: parse errors, playback, and recorder -> parser round trip.

use crate::common::temp_dir;
use proptest::prelude::*;
use teleop_host::input::script::{ScriptPlayer, ScriptRecorder, load_script, parse_script};
use teleop_host::input::{InputEvent, InputSource, KeyAction, TimedEvent};

fn record(events: &[TimedEvent], t0: f64, end: f64) -> String {
    let mut rec = ScriptRecorder::new(Vec::new(), t0).expect("recorder");
    for e in events {
        rec.record(t0 + e.t, &e.event).expect("record");
    }
    String::from_utf8(rec.finish(t0 + end).expect("finish")).expect("utf8")
}

#[test]
fn recorder_output_parses_back_to_the_same_events() {
    let events = vec![
        TimedEvent {
            t: 0.0,
            event: InputEvent::KeyDown(KeyAction::Deadman),
        },
        TimedEvent {
            t: 0.0025,
            event: InputEvent::Motion {
                axes: [0.1, -0.2, 0.3, 1.0 / 3.0, -1e-7, 0.0],
                period_ms: Some(8),
            },
        },
        TimedEvent {
            t: 0.5,
            event: InputEvent::ButtonPress(0),
        },
        TimedEvent {
            t: 0.6,
            event: InputEvent::ButtonRelease(0),
        },
        TimedEvent {
            t: 0.7,
            event: InputEvent::KeyDown(KeyAction::Insert),
        },
        TimedEvent {
            t: 0.7,
            event: InputEvent::KeyUp(KeyAction::Deadman),
        },
        TimedEvent {
            t: 1.0,
            event: InputEvent::Motion {
                axes: [0.0; 6],
                period_ms: None,
            },
        },
        TimedEvent {
            t: 2.0,
            event: InputEvent::Disconnected {
                reason: "spacenavd closed # the socket".into(),
            },
        },
    ];
    let text = record(&events, 1000.0, 3.0);
    assert!(text.starts_with("# ctbot input script v1"));
    let s = parse_script(&text).expect("parse recorded");
    assert_eq!(s.end, Some(3.0));
    assert_eq!(s.events.len(), events.len());
    for (a, b) in s.events.iter().zip(&events) {
        assert!((a.t - b.t).abs() < 1e-9, "{a:?} vs {b:?}");
        match (&a.event, &b.event) {
            (InputEvent::Disconnected { reason: r }, InputEvent::Disconnected { .. }) => {
                assert_eq!(r, "spacenavd closed the socket");
            }
            (x, y) => assert_eq!(x, y),
        }
    }
}

#[test]
fn file_errors_name_file_and_line() {
    let dir = temp_dir("script");
    let p = dir.join("bad.script");
    std::fs::write(&p, "0 key deadman\n0.5 motion 1 2\n").expect("write");
    let e = load_script(&p).expect_err("bad");
    let msg = e.to_string();
    assert!(
        msg.contains("bad.script: line 2: motion: expected 6 to 7 values, got 2"),
        "{msg}"
    );
    let e = load_script(&dir.join("missing.script")).expect_err("missing");
    assert!(e.to_string().contains("cannot read"));
}

#[test]
fn player_as_input_source_follows_the_clock() {
    let s =
        parse_script("0 key deadman\n0.1 motion 0.5 0 0 0 0 0\n0.3 motion 0 0 0 0 0 0\n0.4 end\n")
            .expect("parse");
    let mut p = ScriptPlayer::new(s);
    let mut ev = Vec::new();
    // Starts at the first poll, whatever the clock says.
    p.poll(50.0, &mut ev).expect("poll");
    assert_eq!(ev, vec![InputEvent::KeyDown(KeyAction::Deadman)]);
    let mut total = 1;
    let mut t = 50.0;
    let mut max_x: f64 = 0.0;
    while !p.finished(t - 50.0) {
        t += 0.0025;
        ev.clear();
        let r = p.poll(t, &mut ev).expect("poll");
        total += ev.len();
        max_x = max_x.max(r.axes[0]);
    }
    assert_eq!(total, 3);
    assert_eq!(max_x, 0.5);
    assert!(t - 50.0 >= 0.4);
}

fn event_strategy() -> impl Strategy<Value = InputEvent> {
    let axis = -2.0f64..2.0;
    prop_oneof![
        (
            proptest::array::uniform6(axis),
            proptest::option::of(0u32..1000)
        )
            .prop_map(|(axes, period_ms)| InputEvent::Motion { axes, period_ms }),
        (0u8..32).prop_map(InputEvent::ButtonPress),
        (0u8..32).prop_map(InputEvent::ButtonRelease),
        proptest::sample::select(KeyAction::ALL.to_vec()).prop_map(InputEvent::KeyDown),
        proptest::sample::select(KeyAction::ALL.to_vec()).prop_map(InputEvent::KeyUp),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn any_event_stream_round_trips(
        steps in proptest::collection::vec((0.0f64..0.5, event_strategy()), 0..40),
        t0 in 0.0f64..1e6,
    ) {
        let mut t = 0.0;
        let events: Vec<TimedEvent> = steps.into_iter().map(|(dt, event)| { t += dt; TimedEvent { t, event } }).collect();
        let text = record(&events, t0, t + 1.0);
        let parsed = parse_script(&text).expect("recorded script parses");
        prop_assert_eq!(parsed.events.len(), events.len());
        for (a, b) in parsed.events.iter().zip(&events) {
            prop_assert!((a.t - b.t).abs() < 1e-6 * (1.0 + t0));
            prop_assert_eq!(&a.event, &b.event);
        }
    }
}

#[test]
fn scripted_session_through_the_guard() {
    use teleop_host::input::guard::GuardConfig;
    use teleop_host::input::{Inhibit, InputGuard};
    // Deadman held, push x, release the deadman mid-push, insert while released (ignored),
    // hold again, a stuck rz deflection, stop.
    let s = parse_script(
        "0 key deadman\n0.1 motion 0.5 0 0 0 0 0\n0.2 keyup deadman\n0.25 key insert\n0.3 key deadman\n\
         0.35 key insert\n0.4 motion 0 0 0 0 0 0.4\n",
    )
    .expect("parse");
    let mut p = ScriptPlayer::new(s);
    let mut g = InputGuard::new(GuardConfig {
        stuck_timeout_s: 1.0,
        ..GuardConfig::default()
    });
    /// (time, twist, inhibit, actions) per update.
    type Sample = (f64, [f64; 6], Option<Inhibit>, Vec<KeyAction>);
    let mut log: Vec<Sample> = Vec::new();
    let mut t = 0.0;
    while t < 2.0 {
        let mut ev = Vec::new();
        let r = p.poll(t, &mut ev).expect("poll");
        let out = g.update(t, &r, &ev);
        log.push((t, out.twist, out.inhibit, out.actions));
        t += 0.0025;
    }
    let at = |time: f64| log.iter().find(|e| e.0 >= time).expect("sample");
    assert!(at(0.15).1[0] > 0.0, "moving while the deadman is held");
    assert_eq!(at(0.22).2, Some(Inhibit::NoDeadman));
    assert_eq!(at(0.22).1, [0.0; 6]);
    let inserts: Vec<f64> = log
        .iter()
        .filter(|e| e.3.contains(&KeyAction::Insert))
        .map(|e| e.0)
        .collect();
    assert_eq!(inserts.len(), 1, "the insert while released is dropped");
    assert!(inserts[0] >= 0.35 && inserts[0] < 0.36);
    assert!(
        at(0.5).1[5] > 0.0,
        "rz held value keeps moving: no event means unchanged"
    );
    assert!(matches!(
        at(1.45).2,
        Some(Inhibit::StuckAxis { axis: 5, .. })
    ));
    assert_eq!(at(1.9).1, [0.0; 6]);
}
