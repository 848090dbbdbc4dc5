//! The WebSocket layer (RFC 6455) the server needs: the opening handshake with its
//! `Sec-WebSocket-Accept` (SHA-1 and base64 of the key), and the frames (masked from the
//! client, unmasked to it).

/// SHA-1 of `data` (for the handshake only).
pub fn sha1(data: &[u8]) -> [u8; 20] {
    let mut h: [u32; 5] = [
        0x6745_2301,
        0xEFCD_AB89,
        0x98BA_DCFE,
        0x1032_5476,
        0xC3D2_E1F0,
    ];
    let mut msg = data.to_vec();
    msg.push(0x80);
    while msg.len() % 64 != 56 {
        msg.push(0);
    }
    msg.extend_from_slice(&((data.len() as u64) * 8).to_be_bytes());
    for block in msg.chunks(64) {
        let mut w = [0u32; 80];
        for (i, c) in block.chunks(4).enumerate() {
            w[i] = u32::from_be_bytes([c[0], c[1], c[2], c[3]]);
        }
        for i in 16..80 {
            w[i] = (w[i - 3] ^ w[i - 8] ^ w[i - 14] ^ w[i - 16]).rotate_left(1);
        }
        let [mut a, mut b, mut c, mut d, mut e] = h;
        for (i, wi) in w.iter().enumerate() {
            let (f, k) = match i {
                0..=19 => ((b & c) | (!b & d), 0x5A82_7999),
                20..=39 => (b ^ c ^ d, 0x6ED9_EBA1),
                40..=59 => ((b & c) | (b & d) | (c & d), 0x8F1B_BCDC),
                _ => (b ^ c ^ d, 0xCA62_C1D6),
            };
            let t = a
                .rotate_left(5)
                .wrapping_add(f)
                .wrapping_add(e)
                .wrapping_add(k)
                .wrapping_add(*wi);
            e = d;
            d = c;
            c = b.rotate_left(30);
            b = a;
            a = t;
        }
        for (x, y) in h.iter_mut().zip([a, b, c, d, e]) {
            *x = x.wrapping_add(y);
        }
    }
    let mut out = [0u8; 20];
    for (i, x) in h.iter().enumerate() {
        out[4 * i..4 * i + 4].copy_from_slice(&x.to_be_bytes());
    }
    out
}

/// Standard base64 with padding.
pub fn base64(data: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in data.chunks(3) {
        let n = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for i in 0..4 {
            if i <= c.len() {
                s.push(A[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

/// The `Sec-WebSocket-Accept` of a `Sec-WebSocket-Key`.
pub fn accept_key(key: &str) -> String {
    base64(&sha1(
        format!("{key}258EAFA5-E914-47DA-95CA-C5AB0DC85B11").as_bytes(),
    ))
}

/// A request's header value (case-insensitive name).
fn header<'a>(req: &'a str, name: &str) -> Option<&'a str> {
    req.lines().skip(1).find_map(|l| {
        let (k, v) = l.split_once(':')?;
        k.trim().eq_ignore_ascii_case(name).then(|| v.trim())
    })
}

/// The answer to an opening handshake `req` (the text up to the blank line), choosing the
/// first of `protocols` the client offers; `Err` with a 400 response otherwise.
pub fn handshake(req: &str, protocols: &[&'static str]) -> Result<(String, &'static str), String> {
    let bad = |why: &str| {
        format!(
            "HTTP/1.1 400 Bad Request\r\nContent-Length: {}\r\n\r\n{why}",
            why.len()
        )
    };
    if !req.starts_with("GET ") {
        return Err(bad("not a GET request"));
    }
    let Some(key) = header(req, "Sec-WebSocket-Key") else {
        return Err(bad("not a WebSocket upgrade (no Sec-WebSocket-Key)"));
    };
    let offered: Vec<&str> = header(req, "Sec-WebSocket-Protocol")
        .map(|v| v.split(',').map(str::trim).collect())
        .unwrap_or_default();
    let Some(&proto) = protocols.iter().find(|p| offered.contains(p)) else {
        return Err(bad(&format!("offer one of the subprotocols {protocols:?}")));
    };
    Ok((
        format!(
            "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {}\r\nSec-WebSocket-Protocol: {proto}\r\n\r\n",
            accept_key(key)
        ),
        proto,
    ))
}

/// Frame opcodes.
pub mod op {
    /// Text frame.
    pub const TEXT: u8 = 1;
    /// Binary frame.
    pub const BINARY: u8 = 2;
    /// Close.
    pub const CLOSE: u8 = 8;
    /// Ping.
    pub const PING: u8 = 9;
    /// Pong.
    pub const PONG: u8 = 10;
}

/// Appends an unmasked, final frame with `opcode` and `payload` to `out`.
pub fn frame(opcode: u8, payload: &[u8], out: &mut Vec<u8>) {
    out.push(0x80 | opcode);
    match payload.len() {
        n if n < 126 => out.push(n as u8),
        n if n <= 0xFFFF => {
            out.push(126);
            out.extend_from_slice(&(n as u16).to_be_bytes());
        }
        n => {
            out.push(127);
            out.extend_from_slice(&(n as u64).to_be_bytes());
        }
    }
    out.extend_from_slice(payload);
}

/// Largest frame a client may send (its subscriptions are small text messages).
pub const MAX_CLIENT_FRAME: u64 = 1 << 20;

/// One frame from a client.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frame {
    /// Final fragment.
    pub fin: bool,
    /// Opcode.
    pub opcode: u8,
    /// Unmasked payload.
    pub payload: Vec<u8>,
}

/// Parses one client frame from the start of `b`: `Ok(None)` when incomplete,
/// `Ok(Some((frame, used)))`, or `Err` for an unmasked or oversized frame.
pub fn parse(b: &[u8]) -> Result<Option<(Frame, usize)>, &'static str> {
    if b.len() < 2 {
        return Ok(None);
    }
    let (fin, opcode) = (b[0] & 0x80 != 0, b[0] & 0x0F);
    if b[1] & 0x80 == 0 {
        return Err("client frames must be masked");
    }
    let (len, mut pos) = match b[1] & 0x7F {
        126 if b.len() >= 4 => (u16::from_be_bytes([b[2], b[3]]) as u64, 4),
        127 if b.len() >= 10 => {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[2..10]);
            (u64::from_be_bytes(a), 10)
        }
        126 | 127 => return Ok(None),
        n => (n as u64, 2),
    };
    if len > MAX_CLIENT_FRAME {
        return Err("frame too large");
    }
    if b.len() < pos + 4 + len as usize {
        return Ok(None);
    }
    let mask = [b[pos], b[pos + 1], b[pos + 2], b[pos + 3]];
    pos += 4;
    let payload = b[pos..pos + len as usize]
        .iter()
        .enumerate()
        .map(|(i, x)| x ^ mask[i % 4])
        .collect();
    Ok(Some((
        Frame {
            fin,
            opcode,
            payload,
        },
        pos + len as usize,
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rfc_6455_example_key_is_accepted() {
        assert_eq!(
            accept_key("dGhlIHNhbXBsZSBub25jZQ=="),
            "s3pPLMBiTxaQ9kYGzzhZRbK+xOo="
        );
        assert_eq!(base64(b"ab"), "YWI=");
        assert_eq!(base64(b"abc"), "YWJj");
        assert_eq!(base64(b"a"), "YQ==");
    }

    #[test]
    fn a_masked_client_frame_is_parsed_and_an_unmasked_one_refused() {
        let payload = b"{\"op\":\"subscribe\"}";
        let mask = [1u8, 2, 3, 4];
        let mut b = vec![0x81, 0x80 | payload.len() as u8];
        b.extend_from_slice(&mask);
        b.extend(payload.iter().enumerate().map(|(i, x)| x ^ mask[i % 4]));
        for cut in 0..b.len() {
            assert_eq!(parse(&b[..cut]), Ok(None));
        }
        let (f, used) = parse(&b).expect("ok").expect("whole");
        assert_eq!(used, b.len());
        assert_eq!(
            (f.fin, f.opcode, f.payload.as_slice()),
            (true, op::TEXT, &payload[..])
        );
        let mut unmasked = Vec::new();
        frame(op::TEXT, payload, &mut unmasked);
        assert!(parse(&unmasked).is_err());
    }
}
