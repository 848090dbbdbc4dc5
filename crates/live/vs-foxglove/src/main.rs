//! `live` against the official Foxglove SDK (`foxglove` crate, WebSocket server) on the
//! same work: one JSON channel, one subscribed WebSocket client on loopback, the same
//! 0.6 kB message (a joint state as the host publishes it).
//!
//! For each server:
//! - **paced**: 1 000 messages/s for 3 s (four times the loop's rate), the cost of each
//!   publish call on the publishing thread (the loop thread's cost: p50, p99, max);
//! - **burst**: 100 000 messages as fast as the caller can publish; the messages the
//!   client received, and its receive rate (messages/s, first to last).
//!
//! `cargo run --release --manifest-path crates/live/vs-foxglove/Cargo.toml --target-dir
//! target/vs-foxglove` (the figures go to
//! docs/BENCHMARKS.md).

use std::net::TcpStream;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

const TOPIC: &str = "/robot/joints";
const SCHEMA_NAME: &str = "ctbot.JointState";
const SCHEMA: &str = r#"{"type":"object","properties":{"timestamp":{"type":"object"},"name":{"type":"array"},"position":{"type":"array"},"velocity":{"type":"array"},"effort":{"type":"array"},"status":{"type":"string"}}}"#;
const PACED_HZ: u64 = 1000;
const PACED_S: u64 = 3;
const BURST: u64 = 100_000;

/// A joint-state message of the size the host publishes (about 0.6 kB).
fn message(i: u64) -> Vec<u8> {
    let q: Vec<f64> = (0..7).map(|j| (i as f64 * 1e-3 + j as f64).sin()).collect();
    serde_json::json!({
        "timestamp": {"sec": i / 1000, "nsec": (i % 1000) * 1_000_000},
        "name": ["q1", "q2", "q3", "q4", "q5", "q6", "q7"],
        "position": q,
        "velocity": q.iter().map(|v| v * 0.1).collect::<Vec<_>>(),
        "effort": q.iter().map(|v| v * 0.01).collect::<Vec<_>>(),
        "status": "following",
        "seq": i,
    })
    .to_string()
    .into_bytes()
}

/// A subscribed client: received messageData frames and the times of the first (since
/// `first_ns` was last reset to 0) and the last (ns since `t0`).
struct Received {
    count: AtomicU64,
    first_ns: AtomicU64,
    last_ns: AtomicU64,
}

fn connect(port: u16) -> WebSocket<TcpStream> {
    let mut req = format!("ws://127.0.0.1:{port}")
        .into_client_request()
        .expect("request");
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.sdk.v1".parse().expect("header"),
    );
    let stream = TcpStream::connect(("127.0.0.1", port)).expect("connect");
    stream.set_nodelay(true).expect("nodelay");
    let (ws, _) = tungstenite::client(req, stream).expect("handshake");
    ws
}

/// Connects, subscribes to [`TOPIC`] and counts its messages on a thread of its own.
fn client(port: u16, t0: Instant) -> Arc<Received> {
    let mut ws = connect(port);
    let rx = Arc::new(Received {
        count: AtomicU64::new(0),
        first_ns: AtomicU64::new(0),
        last_ns: AtomicU64::new(0),
    });
    let channel = loop {
        let Message::Text(t) = ws.read().expect("read") else {
            continue;
        };
        let v: serde_json::Value = serde_json::from_str(&t).expect("json");
        if v["op"] == "advertise" {
            if let Some(c) = v["channels"]
                .as_array()
                .and_then(|cs| cs.iter().find(|c| c["topic"] == TOPIC))
            {
                break c["id"].as_u64().expect("channel id");
            }
        }
    };
    let sub =
        serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel}]});
    ws.send(Message::text(sub.to_string())).expect("subscribe");
    let r = rx.clone();
    std::thread::spawn(move || {
        ws.get_mut()
            .set_read_timeout(Some(Duration::from_secs(3)))
            .expect("timeout");
        while let Ok(m) = ws.read() {
            if let Message::Binary(b) = m {
                if b.first() == Some(&1) {
                    let now = t0.elapsed().as_nanos() as u64;
                    r.count.fetch_add(1, Ordering::Relaxed);
                    let _ =
                        r.first_ns
                            .compare_exchange(0, now, Ordering::Relaxed, Ordering::Relaxed);
                    r.last_ns.store(now, Ordering::Relaxed);
                }
            }
        }
    });
    rx
}

/// What one server did.
struct Figures {
    paced_ns: Vec<u64>,
    paced_received: u64,
    burst_sent: u64,
    burst_received: u64,
    burst_rate: f64,
}

/// Runs the paced and the burst phases through `publish`.
fn measure(port: u16, publish: &dyn Fn(u64, &[u8])) -> Figures {
    let t0 = Instant::now();
    let rx = client(port, t0);
    // Let the subscription reach the server.
    std::thread::sleep(Duration::from_millis(300));
    let msgs: Vec<Vec<u8>> = (0..256).map(message).collect();
    let mut paced_ns = Vec::with_capacity((PACED_HZ * PACED_S) as usize);
    let period = Duration::from_nanos(1_000_000_000 / PACED_HZ);
    let start = Instant::now();
    for i in 0..PACED_HZ * PACED_S {
        let due = start + period * i as u32;
        while Instant::now() < due {
            std::hint::spin_loop();
        }
        let m = &msgs[(i % 256) as usize];
        let t = Instant::now();
        publish(i, m);
        paced_ns.push(t.elapsed().as_nanos() as u64);
    }
    std::thread::sleep(Duration::from_millis(500));
    let before = rx.count.load(Ordering::Relaxed);
    let paced_received = before;
    rx.first_ns.store(0, Ordering::Relaxed);
    for i in 0..BURST {
        publish(i, &msgs[(i % 256) as usize]);
    }
    // Wait until the client has had nothing for a second.
    let mut last = u64::MAX;
    loop {
        std::thread::sleep(Duration::from_secs(1));
        let n = rx.count.load(Ordering::Relaxed);
        if n == last {
            break;
        }
        last = n;
    }
    let received = rx.count.load(Ordering::Relaxed) - before;
    let span =
        (rx.last_ns.load(Ordering::Relaxed) - rx.first_ns.load(Ordering::Relaxed)) as f64 * 1e-9;
    Figures {
        paced_ns,
        paced_received,
        burst_sent: BURST,
        burst_received: received,
        burst_rate: received as f64 / span.max(1e-9),
    }
}

fn quantile(sorted: &[u64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize] as f64 * 1e-3
}

fn report(name: &str, mut f: Figures) {
    f.paced_ns.sort_unstable();
    let mean = f.paced_ns.iter().sum::<u64>() as f64 / f.paced_ns.len() as f64 * 1e-3;
    println!(
        "{name:<12} publish at {PACED_HZ} Hz: mean {mean:.2} us, p50 {:.2} us, p99 {:.2} us, max {:.1} us, received {} of {} | burst {}: received {} ({:.1} %), {:.0} messages/s",
        quantile(&f.paced_ns, 0.5),
        quantile(&f.paced_ns, 0.99),
        quantile(&f.paced_ns, 1.0),
        f.paced_received,
        f.paced_ns.len(),
        f.burst_sent,
        f.burst_received,
        100.0 * f.burst_received as f64 / f.burst_sent as f64,
        f.burst_rate
    );
}

fn main() {
    let channel = live::Channel {
        topic: TOPIC.into(),
        schema_name: SCHEMA_NAME.into(),
        schema: SCHEMA.into(),
    };
    let server =
        live::LiveServer::start("127.0.0.1:0", vec![channel], live::LiveOptions::default())
            .expect("live server");
    let port = server.local_addr().port();
    let f = measure(port, &|i, m| {
        server.publish(0, i * 1000, m);
    });
    let dropped = server.stats().dropped;
    report("live", f);
    println!("             (live: {dropped} messages dropped at the queue)");
    drop(server);

    let ctx = foxglove::Context::new();
    let sdk = foxglove::WebSocketServer::new()
        .context(&ctx)
        .bind("127.0.0.1", 0)
        .message_backlog_size(8192)
        .start_blocking()
        .expect("foxglove server");
    let ch = foxglove::ChannelBuilder::new(TOPIC)
        .message_encoding("json")
        .schema(foxglove::Schema::new(
            SCHEMA_NAME,
            "jsonschema",
            SCHEMA.as_bytes().to_vec(),
        ))
        .context(&ctx)
        .build_raw()
        .expect("channel");
    let f = measure(sdk.port(), &|_, m| ch.log(m));
    report("foxglove SDK", f);
    sdk.stop().wait_blocking();
}
