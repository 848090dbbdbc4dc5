//! Challenge-response authentication with a pre-shared key (HMAC-SHA256).
//!
//! ```text
//! host  -> board  Hello   { version, role, rate, client_nonce (16 B) }
//! board -> host   Welcome { version, challenge (32 B, random per session) }
//! host  -> board  Auth    { host_mac  = HMAC(key, "ctbot-host-v1" | challenge | client_nonce | role) }
//! board -> host   AuthResult { ok, granted,
//!                              board_mac = HMAC(key, "ctbot-board-v1" | client_nonce | challenge | granted) }
//! ```
//!
//! The board's random challenge stops replay of an old `Auth`; the host's nonce lets the
//! host check that it talks to a board that knows the key. Tags are compared in constant
//! time.

use crate::Role;
use hmac::{Hmac, KeyInit, Mac};
use sha2::Sha256;

type HmacSha256 = Hmac<Sha256>;

/// Length of an authentication tag.
pub const MAC_LEN: usize = 32;

/// Smallest accepted pre-shared key, bytes.
pub const MIN_KEY_LEN: usize = 16;

fn mac(key: &[u8], label: &[u8], a: &[u8], b: &[u8], role: Role) -> HmacSha256 {
    // HMAC accepts keys of any length; new_from_slice cannot fail for HMAC.
    let mut m = match HmacSha256::new_from_slice(key) {
        Ok(m) => m,
        Err(_) => HmacSha256::new(&Default::default()),
    };
    m.update(label);
    m.update(a);
    m.update(b);
    m.update(&[role.as_u8()]);
    m
}

/// The host's tag over the board's challenge.
pub fn host_mac(
    key: &[u8],
    challenge: &[u8; 32],
    client_nonce: &[u8; 16],
    role: Role,
) -> [u8; MAC_LEN] {
    mac(key, b"ctbot-host-v1", challenge, client_nonce, role)
        .finalize()
        .into_bytes()
        .into()
}

/// Constant-time check of a host tag.
pub fn verify_host_mac(
    key: &[u8],
    challenge: &[u8; 32],
    client_nonce: &[u8; 16],
    role: Role,
    tag: &[u8; MAC_LEN],
) -> bool {
    mac(key, b"ctbot-host-v1", challenge, client_nonce, role)
        .verify_slice(tag)
        .is_ok()
}

/// The board's tag proving it knows the key too.
pub fn board_mac(
    key: &[u8],
    challenge: &[u8; 32],
    client_nonce: &[u8; 16],
    granted: Role,
) -> [u8; MAC_LEN] {
    mac(key, b"ctbot-board-v1", client_nonce, challenge, granted)
        .finalize()
        .into_bytes()
        .into()
}

/// Constant-time check of a board tag.
pub fn verify_board_mac(
    key: &[u8],
    challenge: &[u8; 32],
    client_nonce: &[u8; 16],
    granted: Role,
    tag: &[u8; MAC_LEN],
) -> bool {
    mac(key, b"ctbot-board-v1", client_nonce, challenge, granted)
        .verify_slice(tag)
        .is_ok()
}

/// Parses a key written as hexadecimal (whitespace ignored). Returns the number of bytes
/// written to `out`, or `None` on a malformed string or one longer than `out`.
pub fn parse_hex_key(s: &str, out: &mut [u8]) -> Option<usize> {
    let mut n = 0;
    let mut hi: Option<u8> = None;
    for c in s.bytes().filter(|c| !c.is_ascii_whitespace()) {
        let v = match c {
            b'0'..=b'9' => c - b'0',
            b'a'..=b'f' => c - b'a' + 10,
            b'A'..=b'F' => c - b'A' + 10,
            _ => return None,
        };
        match hi.take() {
            None => hi = Some(v),
            Some(h) => {
                *out.get_mut(n)? = (h << 4) | v;
                n += 1;
            }
        }
    }
    if hi.is_some() { None } else { Some(n) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tags_verify_and_differ_by_role_and_key() {
        let key = b"0123456789abcdef0123";
        let ch = [7u8; 32];
        let nonce = [3u8; 16];
        let t = host_mac(key, &ch, &nonce, Role::Commander);
        assert!(verify_host_mac(key, &ch, &nonce, Role::Commander, &t));
        assert!(!verify_host_mac(key, &ch, &nonce, Role::Observer, &t));
        assert!(!verify_host_mac(
            b"another key of 16+",
            &ch,
            &nonce,
            Role::Commander,
            &t
        ));
        let b = board_mac(key, &ch, &nonce, Role::Commander);
        assert_ne!(b, t, "host and board tags are domain-separated");
        assert!(verify_board_mac(key, &ch, &nonce, Role::Commander, &b));
    }

    #[test]
    fn hex_keys() {
        let mut k = [0u8; 8];
        assert_eq!(parse_hex_key("de ad BE ef", &mut k), Some(4));
        assert_eq!(&k[..4], &[0xde, 0xad, 0xbe, 0xef]);
        assert_eq!(parse_hex_key("abc", &mut k), None);
        assert_eq!(parse_hex_key("zz", &mut k), None);
        assert_eq!(parse_hex_key("00112233445566778899", &mut k), None);
    }
}
