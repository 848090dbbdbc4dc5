//! Cost of protecting one frame: seal (encode + HMAC tag) and open (verify + decode) of
//! a Setpoints frame (the host's 400 Hz command) and of a Status frame (the board's
//! largest, up to 1 kHz), and one whole handshake.
//!
//! `cargo bench -p protocol --bench seal`; under qemu-arm:
//! `cargo bench -p protocol --bench seal --target armv7-unknown-linux-gnueabihf`.

use criterion::{Criterion, criterion_group, criterion_main};
use protocol::session::{Session, establish_in_memory};
use protocol::{Hello, MAX_FRAME, Message, PROTOCOL_VERSION, Role, Setpoints, Status, Units};
use std::hint::black_box;

const PSK: &[u8; 32] = b"benchmark pre-shared key 32 byte";

fn handshake() -> (Session, Session) {
    let hello = Hello {
        version: PROTOCOL_VERSION,
        role: Role::Commander,
        status_rate_hz: 250,
        client_nonce: [1; 32],
    };
    let (host, board, _) =
        establish_in_memory(PSK, hello, [2; 32], Role::Commander).expect("handshake");
    (host, board)
}

fn round_trip(c: &mut Criterion, name: &str, msg: Message) {
    let (mut host, mut board) = handshake();
    let mut buf = [0u8; MAX_FRAME];
    c.bench_function(name, |bch| {
        bch.iter(|| {
            let (n, _) = host.tx.seal(black_box(&msg), &mut buf).expect("seal");
            let (f, _) = board.rx.open(black_box(&buf[..n])).expect("open");
            black_box(f);
        })
    });
}

fn bench(c: &mut Criterion) {
    round_trip(
        c,
        "seal+open Setpoints (108-byte frame)",
        Message::Setpoints(Setpoints {
            seq: 1,
            host_time_ns: 2,
            units: Units::Joint,
            axis_mask: 0x7F,
            values: [0.01; 8],
        }),
    );
    round_trip(
        c,
        "seal+open Status (frame of the largest message)",
        Message::Status(Status::default()),
    );
    c.bench_function("whole handshake (both sides, HKDF + 4 frames)", |b| {
        b.iter(|| black_box(handshake()))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
