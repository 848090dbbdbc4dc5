//! Cycle-to-socket latency of the pose stream on loopback: a 400 Hz loop hands a
//! TRANSFORM stamped with the wall clock to the server every cycle (`Server::send`, which
//! never waits), a client reads them and takes the difference between its receive time
//! and the stamp. A second client that never reads is connected all along.
//!
//! `cargo run --release -p igtl --example latency [SECONDS]` prints p50, p99 and max.

use igtl::codec::decode;
use igtl::{Body, DeviceName, Message, Server, ServerOptions, Target, Timestamp};
use std::io::Read;
use std::net::TcpStream;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn main() -> std::io::Result<()> {
    let seconds: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10.0);
    let server = Server::start("127.0.0.1:0", ServerOptions::default())?;
    let _stuck = TcpStream::connect(server.local_addr())?;
    let mut client = TcpStream::connect(server.local_addr())?;
    let reader = std::thread::spawn(move || {
        let mut lat = Vec::new();
        let mut buf = Vec::new();
        let mut tmp = vec![0u8; 1 << 16];
        while let Ok(n) = client.read(&mut tmp) {
            if n == 0 {
                break;
            }
            let now = wall_ns();
            buf.extend_from_slice(&tmp[..n]);
            let mut pos = 0;
            while let Ok(Some((m, used))) = decode(&buf[pos..]) {
                pos += used;
                if m.device.as_str() == "NeedleTip" {
                    lat.push(now.saturating_sub(m.timestamp.nanos()) as f64 * 1e-6);
                }
            }
            buf.drain(..pos);
        }
        lat
    });
    std::thread::sleep(Duration::from_millis(100));
    let dt = Duration::from_micros(2500);
    let t0 = Instant::now();
    let mut k = 0u32;
    while t0.elapsed().as_secs_f64() < seconds {
        let deadline = t0 + dt * k;
        if let Some(w) = deadline.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
        let m = Message {
            device: DeviceName::new("NeedleTip"),
            timestamp: Timestamp::from_nanos(wall_ns()),
            body: Body::Transform([
                [1.0, 0.0, 0.0, 10.0],
                [0.0, 1.0, 0.0, 20.0],
                [0.0, 0.0, 1.0, 30.0],
            ]),
        };
        server.send(Target::All, m);
        k += 1;
    }
    let stats = server.stats();
    drop(server);
    let mut lat = reader.join().unwrap_or_default();
    lat.sort_by(|a, b| a.total_cmp(b));
    if lat.is_empty() {
        eprintln!("no samples");
        std::process::exit(1);
    }
    let p = |q: f64| lat[((lat.len() - 1) as f64 * q).round() as usize];
    println!(
        "{} transforms at 400 Hz: cycle-to-socket latency p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms; queue drops {}",
        lat.len(),
        p(0.5),
        p(0.99),
        p(1.0),
        stats.dropped_outgoing
    );
    Ok(())
}
