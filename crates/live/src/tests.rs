//! Server tests with a hand-written client.

use super::*;
use std::io::Read;
use std::net::TcpStream;
use std::time::Instant;

/// Frame opcodes (RFC 6455).
const TEXT: u8 = 1;
const BINARY: u8 = 2;
const CLOSE: u8 = 8;
const PING: u8 = 9;
const PONG: u8 = 10;

fn masked(opcode: u8, payload: &[u8]) -> Vec<u8> {
    let mask = [0x11u8, 0x22, 0x33, 0x44];
    let mut b = vec![0x80 | opcode];
    match payload.len() {
        n if n < 126 => b.push(0x80 | n as u8),
        n => {
            b.push(0x80 | 126);
            b.extend_from_slice(&(n as u16).to_be_bytes());
        }
    }
    b.extend_from_slice(&mask);
    b.extend(payload.iter().enumerate().map(|(i, x)| x ^ mask[i % 4]));
    b
}

/// Reads one unmasked server frame.
fn server_frame(s: &mut TcpStream) -> (u8, Vec<u8>) {
    let mut h = [0u8; 2];
    s.read_exact(&mut h).expect("frame header");
    let len = match h[1] & 0x7F {
        126 => {
            let mut b = [0u8; 2];
            s.read_exact(&mut b).expect("len");
            u16::from_be_bytes(b) as usize
        }
        127 => {
            let mut b = [0u8; 8];
            s.read_exact(&mut b).expect("len");
            u64::from_be_bytes(b) as usize
        }
        n => n as usize,
    };
    let mut p = vec![0u8; len];
    s.read_exact(&mut p).expect("payload");
    (h[0] & 0x0F, p)
}

fn connect(addr: SocketAddr, protocol: &str) -> (TcpStream, String) {
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    write!(
        s,
        "GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {protocol}\r\n\r\n"
    )
    .expect("write");
    let mut resp = Vec::new();
    let mut b = [0u8; 1];
    while !resp.ends_with(b"\r\n\r\n") {
        s.read_exact(&mut b).expect("response");
        resp.push(b[0]);
    }
    (s, String::from_utf8_lossy(&resp).into_owned())
}

/// A response header's value (HTTP header names are case-insensitive).
fn header<'a>(resp: &'a str, name: &str) -> Option<&'a str> {
    resp.lines().skip(1).find_map(|l| {
        let (k, v) = l.split_once(':')?;
        k.trim().eq_ignore_ascii_case(name).then(|| v.trim())
    })
}

fn channels() -> Vec<Channel> {
    ["/a", "/b"]
        .iter()
        .map(|t| Channel {
            topic: t.to_string(),
            schema_name: format!("ctbot.{}", &t[1..]),
            schema: "{\"type\":\"object\"}".into(),
        })
        .collect()
}

#[test]
fn a_client_is_advertised_the_channels_and_gets_what_it_subscribed() {
    let srv = LiveServer::start("127.0.0.1:0", channels(), LiveOptions::default()).expect("bind");
    let (mut c, resp) = connect(srv.local_addr(), "foxglove.websocket.v1");
    assert!(resp.starts_with("HTTP/1.1 101"), "{resp}");
    assert_eq!(
        header(&resp, "Sec-WebSocket-Accept"),
        Some("s3pPLMBiTxaQ9kYGzzhZRbK+xOo=")
    );
    assert_eq!(
        header(&resp, "Sec-WebSocket-Protocol"),
        Some("foxglove.websocket.v1")
    );
    let (op, info) = server_frame(&mut c);
    assert_eq!(op, TEXT);
    let info: Value = serde_json::from_slice(&info).expect("json");
    assert_eq!(info["op"], "serverInfo");
    let (_, adv) = server_frame(&mut c);
    let adv: Value = serde_json::from_slice(&adv).expect("json");
    assert_eq!(adv["op"], "advertise");
    assert_eq!(adv["channels"][1]["topic"], "/b");
    assert_eq!(adv["channels"][1]["id"], 2);
    assert_eq!(adv["channels"][1]["schemaEncoding"], "jsonschema");
    c.write_all(&masked(
        TEXT,
        br#"{"op":"subscribe","subscriptions":[{"id":7,"channelId":2}]}"#,
    ))
    .expect("subscribe");
    // Publish on both channels until a message arrives: only /b's, with subscription 7.
    let until = Instant::now() + Duration::from_secs(10);
    c.set_read_timeout(Some(Duration::from_millis(50)))
        .expect("timeout");
    let (op, data) = loop {
        assert!(Instant::now() < until, "nothing arrived");
        srv.publish(0, 5, b"{\"x\":0}");
        srv.publish(1, 42, b"{\"x\":1}");
        let mut h = [0u8; 1];
        if c.peek(&mut h).is_ok() {
            c.set_read_timeout(Some(Duration::from_secs(10)))
                .expect("timeout");
            break server_frame(&mut c);
        }
    };
    assert_eq!(op, BINARY);
    assert_eq!(data[0], 1);
    assert_eq!(u32::from_le_bytes(data[1..5].try_into().expect("4")), 7);
    assert_eq!(u64::from_le_bytes(data[5..13].try_into().expect("8")), 42);
    assert_eq!(&data[13..], b"{\"x\":1}");
    assert!(!srv.publish(2, 0, b"{}"), "no such channel");
}

#[test]
fn a_client_without_the_subprotocol_is_refused_and_a_stuck_one_dropped() {
    let opts = LiveOptions {
        max_pending_bytes: 1 << 20,
        ..LiveOptions::default()
    };
    let srv = LiveServer::start("127.0.0.1:0", channels(), opts).expect("bind");
    let (_c, resp) = connect(srv.local_addr(), "chat");
    assert!(resp.starts_with("HTTP/1.1 400"), "{resp}");
    let (mut stuck, _) = connect(srv.local_addr(), "foxglove.sdk.v1");
    stuck
        .write_all(&masked(
            TEXT,
            br#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":1}]}"#,
        ))
        .expect("subscribe");
    let big = vec![b'x'; 16 * 1024];
    let until = Instant::now() + Duration::from_secs(60);
    while srv.stats().stuck_clients == 0 {
        assert!(Instant::now() < until, "the stuck client was never dropped");
        srv.publish(0, 0, &big);
        std::thread::sleep(Duration::from_micros(500));
    }
    let until = Instant::now() + Duration::from_secs(10);
    while srv.stats().clients != 0 {
        assert!(Instant::now() < until, "still counted");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_plain_http_request_gets_a_400_and_a_ping_its_pong_and_a_close_its_answer() {
    let srv = LiveServer::start("127.0.0.1:0", channels(), LiveOptions::default()).expect("bind");
    let mut plain = TcpStream::connect(srv.local_addr()).expect("connect");
    plain
        .set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    plain
        .write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        .expect("write");
    let mut resp = String::new();
    plain
        .read_to_string(&mut resp)
        .expect("an answer, then the end");
    assert!(resp.starts_with("HTTP/1.1 400"), "{resp}");

    let (mut c, resp) = connect(srv.local_addr(), "foxglove.sdk.v1");
    assert_eq!(
        header(&resp, "Sec-WebSocket-Protocol"),
        Some("foxglove.sdk.v1")
    );
    assert_eq!(server_frame(&mut c).0, TEXT); // serverInfo
    assert_eq!(server_frame(&mut c).0, TEXT); // advertise
    c.write_all(&masked(PING, b"beat")).expect("ping");
    assert_eq!(server_frame(&mut c), (PONG, b"beat".to_vec()));
    c.write_all(&masked(CLOSE, &[])).expect("close");
    assert_eq!(server_frame(&mut c).0, CLOSE);
    let mut rest = Vec::new();
    c.read_to_end(&mut rest).expect("the server closes");
    assert!(rest.is_empty());
    let until = Instant::now() + Duration::from_secs(10);
    while srv.stats().clients != 0 {
        assert!(Instant::now() < until, "still counted");
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(srv.stats().stuck_clients, 0);
}
