//! Fuzz the frame decoder: it must never panic, and whatever it accepts must re-encode
//! to the same bytes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::{MAX_FRAME, decode_frame, encode_frame};

fuzz_target!(|data: &[u8]| {
    let mut rest = data;
    while let Ok((frame, used)) = decode_frame(rest) {
        let mut buf = [0u8; MAX_FRAME];
        let n = encode_frame(frame.seq, &frame.message, &mut buf).expect("decoded message re-encodes");
        assert_eq!(&buf[..n], &rest[..used]);
        rest = &rest[used..];
    }
});
