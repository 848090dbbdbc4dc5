//! Codec and server tests.

use crate::codec::{self, HEADER_SIZE, crc64, decode, encode};
use crate::*;
use proptest::prelude::*;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

fn msg(device: &str, body: Body) -> Message {
    Message {
        device: DeviceName::new(device),
        timestamp: Timestamp::from_nanos(1_700_000_000_123_456_789),
        body,
    }
}

fn roundtrip(m: &Message) -> Message {
    let mut b = Vec::new();
    let n = encode(m, &mut b);
    assert_eq!(n, b.len());
    let (d, used) = decode(&b).expect("decodes").expect("whole");
    assert_eq!(used, b.len());
    d
}

#[test]
fn the_crc_is_the_check_value_of_openigtlink_crc64() {
    // OpenIGTLink's CRC-64 (igtl_util.c) is CRC-64/ECMA-182: init 0, no reflection, no
    // xorout; its catalogue check value.
    assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
    assert_eq!(crc64(b""), 0);
}

#[test]
fn transform_layout_is_column_major_of_the_upper_3x4() {
    let m = [
        [1.0, 2.0, 3.0, 10.0],
        [4.0, 5.0, 6.0, 20.0],
        [7.0, 8.0, 9.0, 30.0],
    ];
    let mut b = Vec::new();
    encode(&msg("Tip", Body::Transform(m)), &mut b);
    assert_eq!(b.len(), HEADER_SIZE + 48);
    assert_eq!(&b[0..2], &[0, 1]);
    assert_eq!(&b[2..11], b"TRANSFORM");
    assert_eq!(&b[14..17], b"Tip");
    assert_eq!(
        u64::from_be_bytes(b[42..50].try_into().expect("a fixed-size field")),
        48
    );
    assert_eq!(
        u64::from_be_bytes(b[50..58].try_into().expect("a fixed-size field")),
        crc64(&b[58..])
    );
    let f: Vec<f32> = b[58..]
        .chunks(4)
        .map(|c| f32::from_be_bytes(c.try_into().expect("a fixed-size field")))
        .collect();
    // R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ
    assert_eq!(
        f,
        [
            1.0, 4.0, 7.0, 2.0, 5.0, 8.0, 3.0, 6.0, 9.0, 10.0, 20.0, 30.0
        ]
    );
    assert_eq!(
        roundtrip(&msg("Tip", Body::Transform(m))).body,
        Body::Transform(m)
    );
}

#[test]
fn every_body_round_trips() {
    let bodies = [
        Body::Position {
            p: [1.0, -2.0, 3.5],
            q: [0.0, 0.0, 0.70710677, 0.70710677],
        },
        Body::Point(vec![Point {
            name: Name::new("target"),
            group: Name::new("Fiducials"),
            rgba: [255, 0, 0, 255],
            xyz: [-85.0, -30.0, 570.0],
            diameter: 2.0,
            owner: Name::new("Slicer"),
        }]),
        Body::string("CMD_0001 élan"),
        Body::Status {
            code: 13,
            subcode: -4,
            error_name: Name::new("NOT_READY"),
            message: "no calibration".into(),
        },
    ];
    for b in bodies {
        let m = msg("dev", b);
        assert_eq!(roundtrip(&m), m);
    }
}

#[test]
fn timestamps_keep_nanoseconds_to_one() {
    for ns in [0u64, 1, 999_999_999, 1_700_000_000_123_456_789] {
        let back = Timestamp::from_nanos(ns).nanos();
        assert!(back <= ns && ns - back <= 1, "{ns} -> {back}");
    }
}

/// A version-2 message as OpenIGTLink 3 writes it: extended header, content, metadata.
fn v2_string(text: &str) -> Vec<u8> {
    let mut content = Vec::new();
    content.extend_from_slice(&106u16.to_be_bytes());
    content.extend_from_slice(&(text.len() as u16).to_be_bytes());
    content.extend_from_slice(text.as_bytes());
    let mut meta_header = Vec::new();
    meta_header.extend_from_slice(&1u16.to_be_bytes());
    meta_header.extend_from_slice(&3u16.to_be_bytes());
    meta_header.extend_from_slice(&3u16.to_be_bytes());
    meta_header.extend_from_slice(&2u32.to_be_bytes());
    let meta_body = b"keyok";
    let mut body = Vec::new();
    body.extend_from_slice(&12u16.to_be_bytes());
    body.extend_from_slice(&(meta_header.len() as u16).to_be_bytes());
    body.extend_from_slice(&(meta_body.len() as u32).to_be_bytes());
    body.extend_from_slice(&7u32.to_be_bytes());
    body.extend_from_slice(&content);
    body.extend_from_slice(&meta_header);
    body.extend_from_slice(meta_body);
    let mut b = Vec::new();
    b.extend_from_slice(&2u16.to_be_bytes());
    b.extend_from_slice(Name::<12>::new("STRING").bytes());
    b.extend_from_slice(DeviceName::new("CMD_7").bytes());
    b.extend_from_slice(&0u64.to_be_bytes());
    b.extend_from_slice(&(body.len() as u64).to_be_bytes());
    b.extend_from_slice(&crc64(&body).to_be_bytes());
    b.extend_from_slice(&body);
    b
}

#[test]
fn a_version_2_message_is_read_without_its_extended_header_and_metadata() {
    let b = v2_string("TARGETING");
    let (m, used) = decode(&b).expect("decodes").expect("whole");
    assert_eq!(used, b.len());
    assert_eq!(m.device.as_str(), "CMD_7");
    assert_eq!(m.body, Body::string("TARGETING"));
}

#[test]
fn malformed_messages_are_typed_errors_with_their_size() {
    let mut b = Vec::new();
    encode(&msg("x", Body::string("hello")), &mut b);
    let whole = b.len();
    // Partial input: not yet a message.
    for cut in 0..whole {
        assert_eq!(decode(&b[..cut]), Ok(None));
    }
    let mut bad = b.clone();
    bad[whole - 1] ^= 1;
    assert_eq!(decode(&bad), Err((DecodeError::Checksum, whole)));
    let mut bad = b.clone();
    bad[1] = 9;
    assert_eq!(decode(&bad), Err((DecodeError::UnknownVersion(9), whole)));
    let mut bad = b.clone();
    bad[2..14].copy_from_slice(Name::<12>::new("NDARRAY").bytes());
    assert_eq!(
        decode(&bad),
        Err((DecodeError::UnsupportedType("NDARRAY".into()), whole))
    );
    let mut bad = b.clone();
    bad[2..14].copy_from_slice(Name::<12>::new("TRANSFORM").bytes());
    assert!(matches!(decode(&bad), Err((DecodeError::BadBody("TRANSFORM", _), n)) if n == whole));
    let mut bad = b.clone();
    bad[42..50].copy_from_slice(&(codec::MAX_BODY + 1).to_be_bytes());
    assert_eq!(
        decode(&bad),
        Err((DecodeError::TooLarge(codec::MAX_BODY + 1), 0))
    );
    // A non-finite transform is refused.
    let mut b = Vec::new();
    let mut m = [[0.0f32; 4]; 3];
    m[0][3] = f32::NAN;
    encode(&msg("t", Body::Transform(m)), &mut b);
    assert!(matches!(
        decode(&b),
        Err((DecodeError::BadBody("TRANSFORM", "not finite"), _))
    ));
}

fn image() -> Image {
    // 3 x 2 x 2 voxels of 0.5 x 0.8 x 2.5 mm, the i axis turned 90 degrees about z.
    Image::from_ijk_to_world(
        [3, 2, 2],
        true,
        &[
            [0.0, -0.8, 0.0, -100.0],
            [0.5, 0.0, 0.0, 20.5],
            [0.0, 0.0, 2.5, 480.0],
        ],
        (0..12).map(|v| v * 300 - 1024).collect(),
    )
}

#[test]
fn image_carries_the_centre_and_big_endian_voxels_and_round_trips() {
    let img = image();
    let m = msg("CT", Body::Image(img.clone()));
    let mut b = Vec::new();
    encode(&m, &mut b);
    let c = &b[HEADER_SIZE..];
    assert_eq!(&b[2..11], b"IMAGE\0\0\0\0");
    assert_eq!(c.len(), 72 + 2 * 12);
    assert_eq!(&c[..6], &[0, 1, 1, 4, 1, 2]);
    assert_eq!(&c[6..12], &[0, 3, 0, 2, 0, 2]);
    let f = |o: usize| f32::from_be_bytes([c[o], c[o + 1], c[o + 2], c[o + 3]]);
    // t = the i column, s = j, n = k; then the centre: origin + M (size - 1) / 2.
    assert_eq!([f(12), f(16), f(20)], [0.0, 0.5, 0.0]);
    assert_eq!([f(24), f(28), f(32)], [-0.8, 0.0, 0.0]);
    assert_eq!([f(36), f(40), f(44)], [0.0, 0.0, 2.5]);
    for (o, want) in [(48, -100.4f32), (52, 21.0), (56, 481.25)] {
        assert!((f(o) - want).abs() < 1e-4, "{} {want}", f(o));
    }
    assert_eq!(&c[60..72], &[0, 0, 0, 0, 0, 0, 0, 3, 0, 2, 0, 2]);
    // -1024 and -724, big-endian.
    assert_eq!(&c[72..76], &[0xFC, 0x00, 0xFD, 0x2C]);
    assert_eq!(roundtrip(&m), m, "exact: the fields are the wire's");
    let origin = img.ijk_to_world();
    for (r, want) in [-100.0, 20.5, 480.0].into_iter().enumerate() {
        assert!((origin[r][3] - want).abs() < 1e-4, "{origin:?}");
    }
    let q = msg("CT", Body::GetImage);
    let mut b = Vec::new();
    assert_eq!(encode(&q, &mut b), HEADER_SIZE, "an empty body");
    assert_eq!(&b[2..11], b"GET_IMAGE");
    assert_eq!(roundtrip(&q), q);
}

#[test]
fn images_the_codec_does_not_read_are_typed_errors() {
    let mut good = Vec::new();
    crate::image::encode_image(&image(), &mut good);
    let bad = |edit: &dyn Fn(&mut Vec<u8>)| {
        let mut c = good.clone();
        edit(&mut c);
        let why = crate::image::decode_image(&c).expect_err("refused");
        // The codec reports it as a malformed IMAGE body.
        let e = DecodeError::BadBody("IMAGE", why);
        assert!(e.to_string().starts_with("malformed IMAGE body: "), "{e}");
        why.to_string()
    };
    assert!(bad(&|c| c[3] = 10).contains("int16"));
    assert!(bad(&|c| c[2] = 3).contains("scalar"));
    assert!(bad(&|c| c[71] = 1).contains("subvolume"));
    assert!(bad(&|c| c.truncate(80)).contains("size"));
    assert!(bad(&|c| c.truncate(40)).contains("header"));
    assert!(bad(&|c| c[12..16].copy_from_slice(&f32::NAN.to_be_bytes())).contains("finite"));
    // Little-endian voxels read too.
    let mut le = good.clone();
    le[4] = 2;
    for v in le[72..].chunks_exact_mut(2) {
        v.swap(0, 1);
    }
    assert_eq!(
        crate::image::decode_image(&le).expect("little").voxels,
        image().voxels
    );
}

proptest! {
    #[test]
    fn decoding_arbitrary_bytes_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let mut rest = &bytes[..];
        while let Ok(Some((_, used))) | Err((_, used @ 1..)) = decode(rest) {
            rest = &rest[used..];
        }
    }

    #[test]
    fn transforms_round_trip(v in proptest::array::uniform12(-1e6f32..1e6f32)) {
        let m = [[v[0], v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]], [v[8], v[9], v[10], v[11]]];
        let t = msg("T", Body::Transform(m));
        prop_assert_eq!(roundtrip(&t), t);
    }
}

fn wait_event(s: &Server, what: impl Fn(&Event) -> bool) -> Event {
    let until = Instant::now() + Duration::from_secs(10);
    while Instant::now() < until {
        if let Some(e) = s.try_recv() {
            if what(&e) {
                return e;
            }
        } else {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    panic!("no such event within 10 s");
}

fn read_message(c: &mut TcpStream) -> Message {
    let mut buf = Vec::new();
    let mut tmp = [0u8; 4096];
    loop {
        if let Some((m, used)) = decode(&buf).expect("well-formed") {
            assert_eq!(used, buf.len(), "one message at a time in this test");
            return m;
        }
        let n = c.read(&mut tmp).expect("read");
        assert!(n > 0, "closed");
        buf.extend_from_slice(&tmp[..n]);
    }
}

#[test]
fn the_server_delivers_messages_both_ways_and_answers_malformed_ones() {
    let s = Server::start("127.0.0.1:0", ServerOptions::default()).expect("bind");
    let mut c = TcpStream::connect(s.local_addr()).expect("connect");
    let id = match wait_event(&s, |e| matches!(e, Event::Connected(..))) {
        Event::Connected(id, _) => id,
        _ => unreachable!(),
    };
    let mut b = Vec::new();
    encode(&msg("CMD_1", Body::string("START_UP")), &mut b);
    c.write_all(&b).expect("ok");
    let e = wait_event(&s, |e| matches!(e, Event::Message(..)));
    assert_eq!(
        e,
        Event::Message(id, msg("CMD_1", Body::string("START_UP")))
    );
    assert!(s.send(Target::Client(id), msg("ACK_1", Body::string("START_UP"))));
    assert_eq!(read_message(&mut c), msg("ACK_1", Body::string("START_UP")));
    // A corrupted body: a STATUS checksum error, and the stream goes on.
    let mut bad = b.clone();
    let last = bad.len() - 1;
    bad[last] ^= 0x55;
    c.write_all(&bad).expect("ok");
    let st = read_message(&mut c);
    assert!(matches!(st.body, Body::Status { code: 9, .. }), "{st:?}");
    assert_eq!(s.stats().malformed, 1);
    c.write_all(&b).expect("ok");
    wait_event(&s, |e| matches!(e, Event::Message(..)));
    // An absurd body size: a STATUS overflow error and the client is closed.
    let mut huge = b.clone();
    huge[42..50].copy_from_slice(&u64::MAX.to_be_bytes());
    c.write_all(&huge).expect("ok");
    let st = read_message(&mut c);
    assert!(matches!(st.body, Body::Status { code: 8, .. }), "{st:?}");
    assert!(matches!(
        wait_event(&s, |e| matches!(e, Event::Dropped(..))),
        Event::Dropped(i, _) if i == id
    ));
}

#[test]
fn a_client_that_never_reads_is_dropped_and_the_others_keep_their_stream() {
    let opts = ServerOptions {
        max_pending_bytes: 4 << 20,
        ..ServerOptions::default()
    };
    let s = Server::start("127.0.0.1:0", opts).expect("bind");
    let _stuck = TcpStream::connect(s.local_addr()).expect("connect");
    let stuck = match wait_event(&s, |e| matches!(e, Event::Connected(..))) {
        Event::Connected(id, _) => id,
        _ => unreachable!(),
    };
    let mut reader = TcpStream::connect(s.local_addr()).expect("connect");
    wait_event(&s, |e| matches!(e, Event::Connected(..)));
    // The reading client drains its socket on a thread.
    let (tx, rx) = std::sync::mpsc::channel();
    let t = std::thread::spawn(move || {
        let mut tmp = vec![0u8; 1 << 16];
        let mut total = 0usize;
        while let Ok(n) = reader.read(&mut tmp) {
            if n == 0 {
                break;
            }
            total += n;
            let _ = tx.send(total);
        }
    });
    // Large messages (13.6 kB, one per millisecond: the reading client keeps up with
    // hundreds of milliseconds to spare) until the stuck client is dropped; `send` never
    // waits.
    let big = Body::Point(
        (0..100)
            .map(|i| Point {
                name: Name::new(&format!("p{i}")),
                group: Name::new("g"),
                rgba: [0; 4],
                xyz: [i as f32; 3],
                diameter: 1.0,
                owner: Name::new("o"),
            })
            .collect(),
    );
    let m = msg("BULK", big);
    let until = Instant::now() + Duration::from_secs(60);
    let dropped = loop {
        assert!(Instant::now() < until, "the stuck client was never dropped");
        s.send(Target::All, m.clone());
        if let Some(Event::Dropped(id, why)) = s.try_recv() {
            break (id, why);
        }
        std::thread::sleep(Duration::from_millis(1));
    };
    assert_eq!(dropped.0, stuck);
    assert!(dropped.1.contains("not reading"), "{}", dropped.1);
    assert_eq!(s.stats().stuck_clients, 1);
    assert_eq!(s.stats().clients, 1);
    // The reading client still gets what is sent after the drop.
    let before = rx.try_iter().last().unwrap_or(0);
    for _ in 0..10 {
        s.send(Target::All, msg("AFTER", Body::string("still here")));
    }
    let until = Instant::now() + Duration::from_secs(10);
    let mut after = before;
    while after == before && Instant::now() < until {
        if let Ok(n) = rx.recv_timeout(Duration::from_millis(100)) {
            after = n;
        }
    }
    assert!(
        after > before,
        "the reading client got nothing after the drop"
    );
    drop(s);
    t.join().expect("ok");
}
