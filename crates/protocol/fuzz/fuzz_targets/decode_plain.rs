//! Fuzz the plain (handshake) frame decoder: it never panics, and whatever it accepts
//! re-encodes to the same bytes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::{MAX_FRAME, decode_plain, encode_plain};

fuzz_target!(|data: &[u8]| {
    let mut rest = data;
    while let Ok((frame, used)) = decode_plain(rest) {
        let mut buf = [0u8; MAX_FRAME];
        let n = encode_plain(&frame.message, &mut buf).expect("decoded message re-encodes");
        assert_eq!(&buf[..n], &rest[..used]);
        rest = &rest[used..];
    }
});
