//! The respiratory surrogate's real sources against their protocols: a tracked marker
//! sent as OpenIGTLink TRANSFORM and POSITION messages by a server on a socket, a UDP
//! stream, a CSV file; the estimator and the gate on each find the breath.

use breathing::trace::LujanOptions;
use breathing::{EstimatorOptions, GateOptions, LujanTrace};
use igtl::codec::{Body, DeviceName, Message, Timestamp, encode};
use procedure::surrogate::{CsvReplay, Source, Surrogate, UdpStream, monitor, open, sampled};
use std::io::Write;
use std::net::{TcpListener, UdpSocket};
use std::time::Duration;

const PERIOD_S: f64 = 4.0;
/// The marker's anterior travel (mm) for a breath.
const TRAVEL_MM: f64 = 6.0;

fn trace() -> LujanTrace {
    LujanTrace::new(LujanOptions::regular(PERIOD_S, 3), 60.0, 1).expect("trace")
}

fn run(s: &mut dyn Surrogate) -> procedure::surrogate::MonitorReport {
    let mut changes = 0;
    let r = monitor(
        s,
        EstimatorOptions::default(),
        GateOptions::default(),
        Duration::from_secs(20),
        &mut |_, _, _| changes += 1,
    )
    .expect("monitor");
    // Every opening is a change, and every closing but perhaps the last.
    let o = r.openings.len();
    assert!(
        changes == 2 * o || changes + 1 == 2 * o,
        "{changes} changes, {r:?}"
    );
    r
}

fn check(r: &procedure::surrogate::MonitorReport, amplitude: f64, samples: usize) {
    assert_eq!(r.samples, samples, "{r:?}");
    assert!(r.cycles >= 8, "{r:?}");
    assert!((r.period_s - PERIOD_S).abs() < 0.05, "{r:?}");
    assert!((r.amplitude - amplitude).abs() < 0.03 * amplitude, "{r:?}");
    // The gate opens once a breath from the third on, at end-expiration.
    assert!(r.openings.len() >= r.cycles - 3, "{r:?}");
    for w in r.openings.windows(2) {
        assert!((w[1] - w[0] - PERIOD_S).abs() < 0.3, "{r:?}");
    }
    assert!(r.duty_cycle > 0.3 && r.duty_cycle < 0.7, "{r:?}");
}

/// A server that sends the marker as TRANSFORM messages of device `Marker` (anterior is
/// -y in LPS), with a STRING and another device's POSITION interleaved, then closes.
#[test]
fn a_tracked_marker_over_openigtlink_is_followed() {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = listener.local_addr().expect("addr");
    let samples = sampled(&trace(), 50.0, 40.0);
    let n = samples.len();
    let server = std::thread::spawn(move || {
        let (mut c, _) = listener.accept().expect("accept");
        let mut out = Vec::new();
        for (i, &(t, v)) in samples.iter().enumerate() {
            let ts = Timestamp::from_nanos(1_700_000_000_000_000_000 + (t * 1e9) as u64);
            let y = -(TRAVEL_MM * v) as f32;
            encode(
                &Message {
                    device: DeviceName::new("Marker"),
                    timestamp: ts,
                    body: Body::Transform([
                        [1.0, 0.0, 0.0, 12.0],
                        [0.0, 1.0, 0.0, y - 80.0],
                        [0.0, 0.0, 1.0, 600.0],
                    ]),
                },
                &mut out,
            );
            if i % 10 == 0 {
                encode(
                    &Message {
                        device: DeviceName::new("Stylus"),
                        timestamp: ts,
                        body: Body::Position {
                            p: [0.0, 500.0, 0.0],
                            q: [0.0, 0.0, 0.0, 1.0],
                        },
                    },
                    &mut out,
                );
                encode(
                    &Message {
                        device: DeviceName::new("Marker"),
                        timestamp: ts,
                        body: Body::string("tracking OK"),
                    },
                    &mut out,
                );
            }
            if out.len() > 8192 {
                c.write_all(&out).expect("send");
                out.clear();
            }
        }
        c.write_all(&out).expect("send");
    });
    let src = Source::parse(
        &format!("igtl:{addr}"),
        Some("Marker".into()),
        [0.0, -2.0, 0.0],
    )
    .expect("spec");
    let mut s = open(&src).expect("connect");
    let r = run(s.as_mut());
    server.join().expect("server");
    // The marker's anterior position: -y, the mean offset 80 mm and all; the amplitude in
    // mm of travel.
    check(&r, TRAVEL_MM, n);
}

#[test]
fn a_udp_stream_and_a_csv_file_are_read() {
    let samples = sampled(&trace(), 25.0, 40.0);
    let mut udp = UdpStream::bind("127.0.0.1:0").expect("bind");
    let to = udp.local_addr().expect("addr");
    let tx = UdpSocket::bind("127.0.0.1:0").expect("sender");
    let sent = samples.clone();
    let sender = std::thread::spawn(move || {
        for chunk in sent.chunks(5) {
            let text: String = chunk.iter().map(|(t, v)| format!("{t},{v}\n")).collect();
            tx.send_to(text.as_bytes(), to).expect("send");
            std::thread::sleep(Duration::from_millis(2));
        }
        tx.send_to(b"not a sample\n", to).expect("send");
    });
    let mut got = Vec::new();
    let mut out = Vec::new();
    while got.len() < samples.len() {
        out.clear();
        udp.poll(Duration::from_millis(200), &mut out)
            .expect("poll");
        if out.is_empty() && sender.is_finished() {
            break;
        }
        got.extend_from_slice(&out);
    }
    sender.join().expect("sender");
    udp.poll(Duration::from_millis(100), &mut out)
        .expect("poll");
    assert_eq!(got.len(), samples.len(), "every datagram read");
    assert_eq!(udp.rejected, 1, "the stray line counted, not fatal");
    let mut replay = procedure::surrogate::CsvReplay::open(&{
        let dir = std::env::temp_dir().join(format!("ctbot-surrogate-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let p = dir.join("belt.csv");
        let mut text = String::from("t_s,value\n");
        for (t, v) in &got {
            text.push_str(&format!("{t},{v}\n"));
        }
        std::fs::write(&p, text).expect("csv");
        p
    })
    .expect("csv");
    let r = run(&mut replay);
    check(&r, 1.0, samples.len());
    // Lines without a time take the receive time.
    let mut udp = UdpStream::bind("127.0.0.1:0").expect("bind");
    let to = udp.local_addr().expect("addr");
    UdpSocket::bind("127.0.0.1:0")
        .expect("sender")
        .send_to(b"0.5\n0.25\n", to)
        .expect("send");
    let mut out = Vec::new();
    udp.poll(Duration::from_millis(500), &mut out)
        .expect("poll");
    assert_eq!(out.iter().map(|s| s.1).collect::<Vec<_>>(), vec![0.5, 0.25]);
}

#[test]
fn bad_sources_are_refused_with_the_reason() {
    for (spec, want) in [
        ("tcp:1.2.3.4:5", "expected igtl"),
        ("igtl:", "expected igtl"),
        ("marker", "expected igtl"),
    ] {
        let e = Source::parse(spec, None, [0.0, -1.0, 0.0]).expect_err(spec);
        assert!(e.to_string().contains(want), "{spec}: {e}");
    }
    let e = Source::parse("igtl:127.0.0.1:1", None, [0.0, 0.0, 0.0]).expect_err("axis");
    assert!(e.to_string().contains("no direction"), "{e}");
    // Nobody listening: the connection's error names the server.
    let free = TcpListener::bind("127.0.0.1:0")
        .expect("bind")
        .local_addr()
        .expect("addr");
    let src = Source::parse(&format!("igtl:{free}"), None, [0.0, -1.0, 0.0]).expect("spec");
    let e = open(&src).err().expect("refused");
    assert!(e.to_string().contains(&free.to_string()), "{e}");
    // A CSV with a bad line names it.
    let dir = std::env::temp_dir().join(format!("ctbot-surrogate-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let p = dir.join("bad.csv");
    std::fs::write(&p, "0,0\n0.1,x\n").expect("csv");
    let e = CsvReplay::open(&p).err().expect("bad csv");
    assert!(e.to_string().contains("bad.csv"), "{e}");
}
