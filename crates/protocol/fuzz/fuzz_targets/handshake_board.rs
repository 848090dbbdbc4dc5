//! Fuzz the board's side of the handshake with two arbitrary frames (Hello, then Auth):
//! it never panics and never opens a session without the key's Finished tag.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::session::BoardAwaitAuth;
use protocol::{MAX_FRAME, parse_header};

fuzz_target!(|data: &[u8]| {
    let psk = [0x17u8; 32];
    let mut out = [0u8; MAX_FRAME];
    let split = parse_header(data).map(|h| h.frame_len).unwrap_or(data.len().min(64));
    let (first, second) = data.split_at(split.min(data.len()));
    let Ok((hs, _)) = BoardAwaitAuth::on_hello(&psk, first, [3; 32], 8, 0x7F, &mut out) else {
        return;
    };
    // Without the key a fuzzer cannot produce the Finished tag.
    assert!(hs.on_auth(second).is_err());
});
