//! Fuzz the host's side of the handshake with two arbitrary board frames (Welcome or
//! Reject, then AuthResult): it never panics and never accepts a session without the
//! board's Finished tag.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::session::HostHandshake;
use protocol::{Hello, MAX_FRAME, PROTOCOL_VERSION, Role, parse_header};

fuzz_target!(|data: &[u8]| {
    let psk = [0x17u8; 32];
    let mut out = [0u8; MAX_FRAME];
    let hello = Hello {
        version: PROTOCOL_VERSION,
        role: Role::Commander,
        status_rate_hz: 100,
        client_nonce: [9; 32],
    };
    let (hs, _) = HostHandshake::start(hello, &mut out).expect("hello");
    let split = parse_header(data).map(|h| h.frame_len).unwrap_or(data.len().min(64));
    let (first, second) = data.split_at(split.min(data.len()));
    let Ok((hs, _)) = hs.on_welcome(&psk, first, &mut out) else {
        return;
    };
    assert!(hs.on_result(second).is_err());
});
