//! Fuzz the OpenIGTLink decoder: it never panics, a malformed message reports its size
//! (or 0 when the stream cannot go on), and whatever it accepts re-encodes and decodes
//! to the same message.
#![no_main]

use igtl::codec::{decode, encode};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut rest = data;
    loop {
        match decode(rest) {
            Ok(None) => break,
            Ok(Some((m, used))) => {
                assert!(used > 0 && used <= rest.len());
                let mut b = Vec::new();
                encode(&m, &mut b);
                let (again, n) = decode(&b).expect("re-encoded message decodes").expect("whole");
                assert_eq!(n, b.len());
                assert_eq!(again, m);
                rest = &rest[used..];
            }
            Err((_, 0)) => break,
            Err((_, used)) => {
                assert!(used <= rest.len());
                rest = &rest[used..];
            }
        }
    }
});
