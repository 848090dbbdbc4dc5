//! Fuzz the sealed frame path: arbitrary bytes are opened as they come (they must fail
//! the tag unless they are a frame sealed with the key), and then sealed with the sender's key (what a peer holding the key could
//! send) so the header and payload decoders behind the tag are reached. Nothing panics;
//! whatever opens re-seals to the same bytes; a replay of it is refused.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::session::{Opener, Sealer};
use protocol::{DecodeError, HEADER_LEN, MAX_FRAME, TAG_LEN};

fuzz_target!(|data: &[u8]| {
    let key = [0x42u8; 32];
    let mut rx = Opener::with_key(&key);
    if let Ok((f, used)) = rx.open(data) {
        // Only a frame sealed with the key opens (the seeds are such frames, first
        // counter): it is exactly what a sealer with the key makes of its message.
        let mut again = Sealer::with_key(&key);
        let mut buf = [0u8; MAX_FRAME];
        let (n, _) = again.seal(&f.message, &mut buf).expect("re-seal");
        assert_eq!(&buf[..n], &data[..used], "a frame opened that the key did not seal");
        return;
    }
    if data.len() < HEADER_LEN + TAG_LEN || data.len() > MAX_FRAME {
        return;
    }
    let mut frame = data.to_vec();
    let mut tx = Sealer::with_key(&key);
    tx.seal_bytes(&mut frame).expect("seal");
    if let Ok((f, used)) = rx.open(&frame) {
        let mut again = Sealer::with_key(&key);
        let mut buf = [0u8; MAX_FRAME];
        let (n, c) = again.seal(&f.message, &mut buf).expect("re-seal");
        assert_eq!((c, n), (1, used));
        assert_eq!(&buf[..n], &frame[..used]);
        assert!(matches!(rx.open(&frame), Err(DecodeError::Replayed { .. })));
    }
});
