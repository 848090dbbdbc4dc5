//! A fake spacenavd that speaks the real socket protocol (written here from the wire format,
//! independently of the client's codec) feeds the client.

use crate::common::temp_dir;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use teleop_host::input::spacenav::{SpacenavClient, SpacenavOptions};
use teleop_host::input::{
    Inhibit, InputEvent, InputGuard, InputReading, InputSource, guard::GuardConfig,
};

const TAG: u32 = 0x7faa_0000;

fn words(w: [i32; 8]) -> Vec<u8> {
    w.iter().flat_map(|x| x.to_ne_bytes()).collect()
}

fn read_words(s: &mut UnixStream) -> Option<[i32; 8]> {
    let mut b = [0u8; 32];
    s.read_exact(&mut b).ok()?;
    let mut w = [0i32; 8];
    for i in 0..8 {
        w[i] = i32::from_ne_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]]);
    }
    Some(w)
}

fn motion(a: [i32; 6], period: i32) -> Vec<u8> {
    words([0, a[0], a[1], a[2], a[3], a[4], a[5], period])
}

fn button(press: bool, n: i32) -> Vec<u8> {
    words([if press { 1 } else { 2 }, n, 0, 0, 0, 0, 0, 0])
}

/// String response chunks: 24 bytes per packet in words 1..6, word 7 = bytes remaining
/// (with 0x10000 on continuation packets).
fn string_response(code: u32, s: &str) -> Vec<u8> {
    let b = s.as_bytes();
    let mut out = Vec::new();
    let mut off = 0;
    loop {
        let rem = b.len() - off;
        let n = rem.min(24);
        let mut chunk = [0u8; 24];
        chunk[..n].copy_from_slice(&b[off..off + n]);
        let mut w = [
            (TAG | code) as i32,
            0,
            0,
            0,
            0,
            0,
            0,
            rem as i32 | if off > 0 { 0x10000 } else { 0 },
        ];
        for i in 0..6 {
            w[1 + i] = i32::from_ne_bytes([
                chunk[4 * i],
                chunk[4 * i + 1],
                chunk[4 * i + 2],
                chunk[4 * i + 3],
            ]);
        }
        out.extend(words(w));
        off += n;
        if off >= b.len() {
            return out;
        }
    }
}

/// What the fake daemon saw.
#[derive(Debug, Default)]
struct Seen {
    proto_request: Option<u32>,
    client_name: Option<String>,
    requests: Vec<u32>,
}

/// Protocol-1 daemon: answers the protocol change (after an event already in flight),
/// the device queries (with an event interleaved), then plays `events` and closes the
/// socket when told to.
fn spawn_v1_daemon(
    path: &Path,
    events: Vec<Vec<u8>>,
    close: mpsc::Receiver<()>,
) -> JoinHandle<Seen> {
    let listener = UnixListener::bind(path).expect("bind");
    std::thread::spawn(move || {
        let mut seen = Seen::default();
        let (mut s, _) = listener.accept().expect("accept");
        let mut w = [0u8; 4];
        s.read_exact(&mut w).expect("proto word");
        let req = u32::from_ne_bytes(w);
        seen.proto_request = Some(req);
        // An event that was on its way before the daemon switched protocols.
        s.write_all(&motion([1, 2, 3, 4, 5, 6], 16)).expect("write");
        s.write_all(&((TAG | 0x5500 | 1) as i32).to_ne_bytes())
            .expect("write");
        let mut name = Vec::new();
        while let Some(p) = read_words(&mut s) {
            let code = (p[0] as u32) & 0xffff;
            assert_eq!(p[0] as u32 & 0xffff_0000, TAG, "request without the tag");
            seen.requests.push(code);
            match code {
                0x1000 => {
                    let n = (p[7] & 0xffff) as usize;
                    let bytes: Vec<u8> = p[1..7].iter().flat_map(|x| x.to_ne_bytes()).collect();
                    name.extend_from_slice(&bytes[..n.min(24)]);
                    if n <= 24 {
                        seen.client_name = Some(String::from_utf8_lossy(&name).into_owned());
                    }
                }
                0x2000 => s
                    .write_all(&string_response(0x2000, "3Dconnexion SpaceMouse Wireless"))
                    .expect("write"),
                0x2002 => {
                    s.write_all(&button(true, 1)).expect("write");
                    s.write_all(&words([(TAG | 0x2002) as i32, 6, 0, 0, 0, 0, 0, 0]))
                        .expect("write");
                }
                0x2003 => s
                    .write_all(&words([(TAG | 0x2003) as i32, 2, 0, 0, 0, 0, 0, 0]))
                    .expect("write"),
                0x2004 => {
                    s.write_all(&words([
                        (TAG | 0x2004) as i32,
                        0x256f,
                        0xc62e,
                        0,
                        0,
                        0,
                        0,
                        0,
                    ]))
                    .expect("write");
                    break;
                }
                other => {
                    s.write_all(&words([(TAG | other) as i32, 0, 0, 0, 0, 0, 0, -1]))
                        .expect("write");
                }
            }
        }
        for e in events {
            s.write_all(&e).expect("write event");
        }
        let _ = close.recv_timeout(Duration::from_secs(10));
        drop(s);
        seen
    })
}

/// Polls until `n` events arrived or 5 s passed (a bound, not a speed requirement).
fn poll_until(c: &mut SpacenavClient, n: usize) -> (Vec<InputEvent>, InputReading) {
    let start = Instant::now();
    let mut all = Vec::new();
    let mut last = InputReading::default();
    while all.len() < n && start.elapsed() < Duration::from_secs(5) {
        let mut ev = Vec::new();
        last = c
            .poll(start.elapsed().as_secs_f64(), &mut ev)
            .expect("poll");
        all.extend(ev);
        std::thread::sleep(Duration::from_millis(2));
    }
    (all, last)
}

fn opts(path: PathBuf) -> SpacenavOptions {
    SpacenavOptions {
        path,
        timeout: Duration::from_millis(2000),
        ..SpacenavOptions::default()
    }
}

#[test]
fn protocol_1_negotiation_device_info_events_and_eof() {
    let dir = temp_dir("snv1");
    let path = dir.join("spnav.sock");
    let (tx, rx) = mpsc::channel();
    let server = spawn_v1_daemon(
        &path,
        vec![
            motion([350, -175, 0, 0, 0, 35], 8),
            button(true, 0),
            button(false, 0),
            motion([0, 0, 0, 0, 0, 0], 8),
        ],
        rx,
    );
    let mut c = SpacenavClient::connect(&opts(path)).expect("connect");
    assert_eq!(c.protocol(), 1);
    let info = c.info().clone();
    assert_eq!(
        info.name.as_deref(),
        Some("3Dconnexion SpaceMouse Wireless")
    );
    assert_eq!(info.axes, Some(6));
    assert_eq!(info.buttons, Some(2));
    assert_eq!(info.usb_id, Some((0x256f, 0xc62e)));

    // The two events that came during setup, then the four played ones.
    let (ev, reading) = poll_until(&mut c, 6);
    assert_eq!(ev.len(), 6, "{ev:?}");
    match &ev[0] {
        InputEvent::Motion { axes, period_ms } => {
            assert!((axes[0] - 1.0 / 350.0).abs() < 1e-12);
            assert_eq!(*period_ms, Some(16));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(ev[1], InputEvent::ButtonPress(1));
    match &ev[2] {
        InputEvent::Motion { axes, period_ms } => {
            assert_eq!(axes[0], 1.0);
            assert_eq!(axes[1], -0.5);
            assert!((axes[5] - 0.1).abs() < 1e-12);
            assert_eq!(*period_ms, Some(8));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(ev[3], InputEvent::ButtonPress(0));
    assert_eq!(ev[4], InputEvent::ButtonRelease(0));
    assert_eq!(reading.axes, [0.0; 6]);
    assert!(reading.button(1), "button 1 still held");
    assert!(reading.connected);

    // The daemon goes away: one Disconnected event, then the reading stays disconnected.
    tx.send(()).expect("signal");
    let (ev, reading) = poll_until(&mut c, 1);
    assert!(
        matches!(&ev[..], [InputEvent::Disconnected { reason }] if reason.contains("closed")),
        "{ev:?}"
    );
    assert!(!reading.connected);
    let mut more = Vec::new();
    assert!(!c.poll(10.0, &mut more).expect("poll").connected);
    assert!(more.is_empty());

    let seen = server.join().expect("server");
    assert_eq!(seen.proto_request, Some(0x7faa_5501));
    assert_eq!(seen.client_name.as_deref(), Some("ctbot"));
    assert_eq!(seen.requests, vec![0x1000, 0x2000, 0x2002, 0x2003, 0x2004]);
}

#[test]
fn old_daemon_without_protocol_1_falls_back_to_protocol_0() {
    let dir = temp_dir("snv0");
    let path = dir.join("spnav.sock");
    let listener = UnixListener::bind(&path).expect("bind");
    let server = std::thread::spawn(move || {
        let (mut s, _) = listener.accept().expect("accept");
        let mut w = [0u8; 4];
        s.read_exact(&mut w).expect("proto word");
        let asked = u32::from_ne_bytes(w);
        // A protocol-0 daemon reads this as a float sensitivity and does not answer; the
        // client then sends sensitivity 1.0.
        s.read_exact(&mut w).expect("sensitivity");
        let sens = f32::from_ne_bytes(w);
        s.write_all(&motion([70, 0, 0, 0, 0, -70], 4))
            .expect("write");
        (asked, sens)
    });
    let mut c = SpacenavClient::connect(&SpacenavOptions {
        path,
        timeout: Duration::from_millis(150),
        ..SpacenavOptions::default()
    })
    .expect("connect");
    assert_eq!(c.protocol(), 0);
    assert_eq!(c.info().name, None);
    let (ev, reading) = poll_until(&mut c, 2);
    match &ev[0] {
        InputEvent::Motion { axes, period_ms } => {
            assert!((axes[0] - 0.2).abs() < 1e-12 && (axes[5] + 0.2).abs() < 1e-12);
            assert_eq!(*period_ms, Some(4));
        }
        other => panic!("{other:?}"),
    }
    assert!(!reading.connected);
    // The server thread ends and closes: the client reports the loss.
    assert!(
        matches!(ev.last(), Some(InputEvent::Disconnected { .. })),
        "{ev:?}"
    );
    let (asked, sens) = server.join().expect("server");
    assert_eq!(asked, 0x7faa_5501);
    assert_eq!(sens, 1.0);
}

#[test]
fn device_removal_and_eof_stop_motion_through_the_guard() {
    let dir = temp_dir("snrm");
    let path = dir.join("spnav.sock");
    let (tx, rx) = mpsc::channel();
    let server = spawn_v1_daemon(
        &path,
        vec![
            motion([175, 0, 0, 0, 0, 0], 8),
            // Device removed (event type 3, op 1) while the daemon stays up.
            words([3, 1, 0, 0, 0, 0, 0, 0]),
        ],
        rx,
    );
    let mut c = SpacenavClient::connect(&opts(path)).expect("connect");
    let mut guard = InputGuard::new(GuardConfig {
        deadman: teleop_host::input::guard::DeadmanSource::None,
        ..GuardConfig::default()
    });
    let start = Instant::now();
    let mut stopped = None;
    while start.elapsed() < Duration::from_secs(5) && stopped.is_none() {
        let mut ev = Vec::new();
        let t = start.elapsed().as_secs_f64();
        let r = c.poll(t, &mut ev).expect("poll");
        let out = guard.update(t, &r, &ev);
        if let Some(Inhibit::Disconnected(reason)) = out.inhibit {
            assert_eq!(out.twist, [0.0; 6]);
            assert!(out.messages.iter().any(|m| m.contains("input device lost")));
            stopped = Some(reason);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    tx.send(()).expect("signal");
    server.join().expect("server");
    assert!(stopped.expect("guard stopped motion").contains("removed"));
}

#[test]
fn connect_to_missing_socket_names_the_path() {
    let dir = temp_dir("snmiss");
    let e = SpacenavClient::connect(&opts(dir.join("none.sock"))).expect_err("no daemon");
    assert!(e.to_string().contains("none.sock"), "{e}");
}
