//! The handshake and the authenticated session (both `no_std`, sans-IO: the caller
//! moves the bytes; the state machines only look at frames).
//!
//! ```text
//! host  -> board  Hello      { version, role, status rate, client_nonce (32 B) }   plain
//! board -> host   Welcome    { version, challenge (32 B), axes, enabled mask }     plain
//!                 (or Reject { reason, version })
//! host  -> board  Auth       { HMAC(k_confirm, "ctbot/2 host finished") }          plain
//! board -> host   AuthResult { ok, granted,
//!                              HMAC(k_confirm, "ctbot/2 board finished" | ok | granted) }
//! then every frame in both directions is sealed:
//!                 header (counter) | payload | HMAC-SHA256(k_dir, header | payload)[..16]
//! ```
//!
//! Key schedule (HKDF-SHA256, RFC 5869):
//!
//! ```text
//! th   = SHA-256(Hello frame | Welcome frame)                  transcript
//! prk  = HKDF-Extract(salt = client_nonce | challenge, ikm = PSK)
//! k_hb = HKDF-Expand(prk, "ctbot/2 host->board" | th, 32)      host -> board frames
//! k_bh = HKDF-Expand(prk, "ctbot/2 board->host" | th, 32)      board -> host frames
//! k_confirm = HKDF-Expand(prk, "ctbot/2 confirm" | th, 32)     the two Finished tags
//! ```
//!
//! Both nonces are fresh per session, so every session has its own keys and a frame of
//! one session never verifies in another; the two directions have different keys, so a
//! frame cannot be reflected back to its sender; the counter (8 bytes in the header,
//! covered by the tag) must strictly increase, so no frame can be replayed or reordered
//! within a session. The transcript hash binds every handshake field (role, versions,
//! status rate, enabled mask) to the keys: a relay that changes any of them makes the
//! Finished tags fail. Tags are compared in constant time (`hmac`'s `verify`).

use crate::frame::{
    HEADER_LEN, Header, TAG_LEN, decode_payload, decode_plain, encode_body, encode_plain,
    split_frame,
};
use crate::{
    Auth, AuthResult, DecodeError, EncodeError, Frame, Hello, Message, MsgType, PROTOCOL_VERSION,
    Reject, RejectReason, Role, Version, Welcome,
};
use hmac::{Hmac, KeyInit, Mac};
use sha2::{Digest, Sha256};

type HmacSha256 = Hmac<Sha256>;

/// Length of a nonce or challenge.
pub const NONCE_LEN: usize = 32;
/// Length of a Finished tag (full HMAC-SHA256).
pub const FINISHED_LEN: usize = 32;

const LABEL_HB: &[u8] = b"ctbot/2 host->board";
const LABEL_BH: &[u8] = b"ctbot/2 board->host";
const LABEL_CONFIRM: &[u8] = b"ctbot/2 confirm";
const HOST_FINISHED: &[u8] = b"ctbot/2 host finished";
const BOARD_FINISHED: &[u8] = b"ctbot/2 board finished";

fn keyed(key: &[u8; 32]) -> HmacSha256 {
    // HMAC takes keys of any length: this cannot fail.
    match <HmacSha256 as KeyInit>::new_from_slice(key) {
        Ok(m) => m,
        Err(_) => <HmacSha256 as KeyInit>::new(&Default::default()),
    }
}

/// The three keys of a session.
struct Keys {
    host_to_board: [u8; 32],
    board_to_host: [u8; 32],
    confirm: [u8; 32],
}

fn derive(psk: &[u8], nonce: &[u8; NONCE_LEN], challenge: &[u8; NONCE_LEN], th: &[u8]) -> Keys {
    let mut salt = [0u8; 2 * NONCE_LEN];
    salt[..NONCE_LEN].copy_from_slice(nonce);
    salt[NONCE_LEN..].copy_from_slice(challenge);
    let hk = hkdf::Hkdf::<Sha256>::new(Some(&salt), psk);
    let mut out = [[0u8; 32]; 3];
    for (o, label) in out.iter_mut().zip([LABEL_HB, LABEL_BH, LABEL_CONFIRM]) {
        // 32 bytes is far below HKDF-SHA256's 8160-byte limit: this cannot fail.
        let _ = hk.expand_multi_info(&[label, th], o);
    }
    Keys {
        host_to_board: out[0],
        board_to_host: out[1],
        confirm: out[2],
    }
}

fn finished(confirm: &[u8; 32], label: &[u8], tail: &[u8]) -> HmacSha256 {
    let mut m = keyed(confirm);
    m.update(label);
    m.update(tail);
    m
}

fn host_finished(k: &Keys) -> [u8; FINISHED_LEN] {
    finished(&k.confirm, HOST_FINISHED, &[])
        .finalize()
        .into_bytes()
        .into()
}

fn board_finished_mac(k: &Keys, ok: bool, granted: Role) -> HmacSha256 {
    finished(&k.confirm, BOARD_FINISHED, &[ok as u8, granted.as_u8()])
}

/// Seals outgoing frames of one direction.
#[derive(Clone)]
pub struct Sealer {
    mac: HmacSha256,
    last: u64,
}

impl Sealer {
    /// A sealer over a raw direction key (benchmarks and tests; a session gets its keys
    /// from the handshake).
    pub fn with_key(key: &[u8; 32]) -> Sealer {
        Sealer {
            mac: keyed(key),
            last: 0,
        }
    }

    /// Seals `msg` with the next counter into `out`; returns the frame length and the
    /// counter used (Ack/Nack of the peer refer to it).
    pub fn seal(&mut self, msg: &Message, out: &mut [u8]) -> Result<(usize, u64), EncodeError> {
        if msg.msg_type().is_handshake() {
            return Err(EncodeError::HandshakeOnly(msg.msg_type()));
        }
        let counter = self
            .last
            .checked_add(1)
            .ok_or(EncodeError::CounterExhausted)?;
        let body = encode_body(counter, msg, out)?;
        let mut m = self.mac.clone();
        m.update(&out[..body]);
        let tag = m.finalize().into_bytes();
        out[body..body + TAG_LEN].copy_from_slice(&tag[..TAG_LEN]);
        self.last = counter;
        Ok((body + TAG_LEN, counter))
    }

    /// The counter of the last sealed frame (0 before the first).
    pub fn last_counter(&self) -> u64 {
        self.last
    }

    /// Seals a frame of arbitrary content: writes the next counter into its header and
    /// the tag into its last [`TAG_LEN`] bytes (tests and fuzzing: a peer holding the key
    /// can send any bytes, so the receiver's checks behind the tag must hold on their
    /// own). `frame` must be at least header + trailer long.
    pub fn seal_bytes(&mut self, frame: &mut [u8]) -> Result<u64, EncodeError> {
        let n = frame.len();
        if n < HEADER_LEN + TAG_LEN {
            return Err(EncodeError::BufferTooSmall {
                needed: HEADER_LEN + TAG_LEN,
            });
        }
        let counter = self
            .last
            .checked_add(1)
            .ok_or(EncodeError::CounterExhausted)?;
        frame[4..12].copy_from_slice(&counter.to_le_bytes());
        let mut m = self.mac.clone();
        m.update(&frame[..n - TAG_LEN]);
        let tag = m.finalize().into_bytes();
        frame[n - TAG_LEN..].copy_from_slice(&tag[..TAG_LEN]);
        self.last = counter;
        Ok(counter)
    }
}

/// Opens incoming frames of one direction.
#[derive(Clone)]
pub struct Opener {
    mac: HmacSha256,
    last: u64,
}

impl Opener {
    /// An opener over a raw direction key (benchmarks, tests and fuzzing; a session
    /// gets its keys from the handshake).
    pub fn with_key(key: &[u8; 32]) -> Opener {
        Opener {
            mac: keyed(key),
            last: 0,
        }
    }

    /// Verifies and decodes one sealed frame from the start of `buf`; returns it and
    /// the bytes consumed.
    ///
    /// [`DecodeError::Incomplete`] asks for more bytes; every other error means the
    /// stream can no longer be trusted and the session must end. A frame is accepted
    /// only if its tag verifies (constant time) and its counter is the last accepted one
    /// plus one (the stream is reliable: a lower one is a replay or a reorder, a higher
    /// one means frames were dropped on the way); only then is the payload decoded.
    /// Never panics.
    pub fn open(&mut self, buf: &[u8]) -> Result<(Frame, usize), DecodeError> {
        let (h, frame) = split_frame(buf)?;
        self.verify(&h, frame)?;
        // The peer sealed this counter: it is used, even if its payload does not decode
        // (which ends the session anyway).
        self.last = h.counter;
        let message = decode_payload(&h, frame)?;
        Ok((
            Frame {
                counter: h.counter,
                message,
            },
            h.frame_len,
        ))
    }

    fn verify(&self, h: &Header, frame: &[u8]) -> Result<(), DecodeError> {
        if h.msg_type.is_handshake() {
            return Err(DecodeError::UnexpectedHandshake(h.msg_type));
        }
        let body = h.frame_len - TAG_LEN;
        let mut m = self.mac.clone();
        m.update(&frame[..body]);
        m.verify_truncated_left(&frame[body..])
            .map_err(|_| DecodeError::BadTag)?;
        if h.counter <= self.last {
            return Err(DecodeError::Replayed {
                counter: h.counter,
                last: self.last,
            });
        }
        if h.counter != self.last + 1 {
            return Err(DecodeError::Gap {
                counter: h.counter,
                expected: self.last + 1,
            });
        }
        Ok(())
    }

    /// The counter of the last accepted frame (0 before the first).
    pub fn last_counter(&self) -> u64 {
        self.last
    }
}

/// The two directions of an established session.
#[derive(Clone)]
pub struct Session {
    /// Outgoing frames.
    pub tx: Sealer,
    /// Incoming frames.
    pub rx: Opener,
}

impl Session {
    fn new(tx_key: &[u8; 32], rx_key: &[u8; 32]) -> Session {
        Session {
            tx: Sealer {
                mac: keyed(tx_key),
                last: 0,
            },
            rx: Opener {
                mac: keyed(rx_key),
                last: 0,
            },
        }
    }
}

/// Why a handshake failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HandshakeError {
    /// The peer's frame is not valid at this point (malformed, wrong type).
    Decode(DecodeError),
    /// The peer sent a message other than the one expected now.
    Unexpected(MsgType),
    /// The board refused the session.
    Rejected {
        /// Why.
        reason: RejectReason,
        /// The board's protocol version.
        board_version: Version,
    },
    /// Incompatible major protocol versions.
    VersionMismatch {
        /// The peer's version.
        peer: Version,
    },
    /// The peer's Finished tag is wrong: it does not know the key, or a relay changed a
    /// handshake message.
    AuthFailed,
    /// A frame could not be encoded.
    Encode(EncodeError),
}

impl core::fmt::Display for HandshakeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            HandshakeError::Decode(e) => write!(f, "bad handshake frame: {e}"),
            HandshakeError::Unexpected(t) => write!(f, "unexpected {t:?} during the handshake"),
            HandshakeError::Rejected {
                reason,
                board_version,
            } => fmt_rejected(f, *reason, *board_version),
            HandshakeError::VersionMismatch { peer } => write!(
                f,
                "incompatible protocol {}.{} (ours {}.{})",
                peer.major, peer.minor, PROTOCOL_VERSION.major, PROTOCOL_VERSION.minor
            ),
            HandshakeError::AuthFailed => write!(
                f,
                "authentication failed (wrong pre-shared key, or a handshake message was altered)"
            ),
            HandshakeError::Encode(e) => write!(f, "cannot encode: {e}"),
        }
    }
}

impl core::error::Error for HandshakeError {}

/// The message of a refused handshake (shared with the std client's error).
pub(crate) fn fmt_rejected(
    f: &mut core::fmt::Formatter<'_>,
    reason: RejectReason,
    board_version: Version,
) -> core::fmt::Result {
    write!(
        f,
        "board rejected the session: {reason} (board protocol {}.{}, ours {}.{})",
        board_version.major, board_version.minor, PROTOCOL_VERSION.major, PROTOCOL_VERSION.minor
    )
}

/// Runs a whole handshake in memory and returns (host session, board session, granted
/// role): benchmarks and tests of the sealed path start from here. `hello` and
/// `challenge` stand for the two sides' random values.
pub fn establish_in_memory(
    psk: &[u8],
    hello: Hello,
    challenge: [u8; NONCE_LEN],
    granted: Role,
) -> Result<(Session, Session, Role), HandshakeError> {
    let mut a = [0u8; crate::MAX_FRAME];
    let mut b = [0u8; crate::MAX_FRAME];
    let (h, n) = HostHandshake::start(hello, &mut a)?;
    let (bw, m) = BoardAwaitAuth::on_hello(psk, &a[..n], challenge, 8, 0x7F, &mut b).map_err(
        |r| match r {
            BoardRefusal::Reject(r) => HandshakeError::Rejected {
                reason: r.reason,
                board_version: r.version,
            },
            BoardRefusal::Legacy => HandshakeError::Decode(DecodeError::UnsupportedWireVersion(1)),
            BoardRefusal::Close(e) => e,
        },
    )?;
    let (ha, n) = h.on_welcome(psk, &b[..m], &mut a)?;
    let (board, m) = bw.on_auth(&a[..n])?.finish(granted, &mut b)?;
    let (host, role) = ha.on_result(&b[..m])?;
    Ok((host, board, role))
}

impl From<DecodeError> for HandshakeError {
    fn from(e: DecodeError) -> Self {
        HandshakeError::Decode(e)
    }
}

impl From<EncodeError> for HandshakeError {
    fn from(e: EncodeError) -> Self {
        HandshakeError::Encode(e)
    }
}

fn plain(buf: &[u8]) -> Result<(Message, usize, &[u8]), HandshakeError> {
    let (f, used) = decode_plain(buf)?;
    Ok((f.message, used, &buf[..used]))
}

/// The host's side, after sending Hello.
pub struct HostHandshake {
    hello: Hello,
    transcript: Sha256,
}

/// The host's side, after sending Auth.
pub struct HostAwaitResult {
    keys: Keys,
    welcome: Welcome,
}

impl HostHandshake {
    /// Encodes the Hello (with the caller's fresh random `client_nonce`) into `out`.
    pub fn start(hello: Hello, out: &mut [u8]) -> Result<(HostHandshake, usize), EncodeError> {
        let n = encode_plain(&Message::Hello(hello), out)?;
        let mut transcript = Sha256::new();
        transcript.update(&out[..n]);
        Ok((HostHandshake { hello, transcript }, n))
    }

    /// Takes the board's answer (one whole frame at the start of `frame`, see
    /// [`crate::parse_header`]); on Welcome derives the keys and encodes Auth into `out`.
    pub fn on_welcome(
        mut self,
        psk: &[u8],
        frame: &[u8],
        out: &mut [u8],
    ) -> Result<(HostAwaitResult, usize), HandshakeError> {
        let (msg, _, bytes) = plain(frame)?;
        let welcome = match msg {
            Message::Welcome(w) => w,
            Message::Reject(r) => {
                return Err(HandshakeError::Rejected {
                    reason: r.reason,
                    board_version: r.version,
                });
            }
            other => return Err(HandshakeError::Unexpected(other.msg_type())),
        };
        if welcome.version.major != self.hello.version.major {
            return Err(HandshakeError::VersionMismatch {
                peer: welcome.version,
            });
        }
        self.transcript.update(bytes);
        let th = self.transcript.finalize();
        let keys = derive(psk, &self.hello.client_nonce, &welcome.challenge, &th);
        let n = encode_plain(
            &Message::Auth(Auth {
                mac: host_finished(&keys),
            }),
            out,
        )?;
        Ok((HostAwaitResult { keys, welcome }, n))
    }
}

impl HostAwaitResult {
    /// The board's Welcome.
    pub fn welcome(&self) -> &Welcome {
        &self.welcome
    }

    /// Takes the AuthResult; on success the session and the granted role.
    pub fn on_result(self, frame: &[u8]) -> Result<(Session, Role), HandshakeError> {
        let (msg, _, _) = plain(frame)?;
        let r = match msg {
            Message::AuthResult(r) => r,
            Message::Reject(r) => {
                return Err(HandshakeError::Rejected {
                    reason: r.reason,
                    board_version: r.version,
                });
            }
            other => return Err(HandshakeError::Unexpected(other.msg_type())),
        };
        if !r.ok {
            return Err(HandshakeError::AuthFailed);
        }
        board_finished_mac(&self.keys, true, r.granted)
            .verify_slice(&r.board_mac)
            .map_err(|_| HandshakeError::AuthFailed)?;
        Ok((
            Session::new(&self.keys.host_to_board, &self.keys.board_to_host),
            r.granted,
        ))
    }
}

/// What the board answers to a first frame it cannot accept.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BoardRefusal {
    /// Send this Reject (plain frame), then close.
    Reject(Reject),
    /// The peer speaks wire version 1: send [`crate::encode_legacy_reject`], then close.
    Legacy,
    /// Close without an answer.
    Close(HandshakeError),
}

/// The board's side, after sending Welcome.
pub struct BoardAwaitAuth {
    hello: Hello,
    keys: Keys,
}

/// The board's side after a valid Auth: it decides the role, then finishes.
pub struct BoardVerified {
    hello: Hello,
    keys: Keys,
}

impl BoardAwaitAuth {
    /// Takes the first frame of a connection. On a valid Hello of our major version,
    /// encodes the Welcome (with the caller's fresh random `challenge`) into `out` and
    /// derives the keys; otherwise says how to refuse.
    pub fn on_hello(
        psk: &[u8],
        frame: &[u8],
        challenge: [u8; NONCE_LEN],
        n_axes: u8,
        enabled_mask: u8,
        out: &mut [u8],
    ) -> Result<(BoardAwaitAuth, usize), BoardRefusal> {
        let reject = |reason| {
            BoardRefusal::Reject(Reject {
                reason,
                version: PROTOCOL_VERSION,
            })
        };
        let (msg, _, hello_bytes) = match plain(frame) {
            Ok(m) => m,
            Err(HandshakeError::Decode(DecodeError::UnsupportedWireVersion(1))) => {
                return Err(BoardRefusal::Legacy);
            }
            Err(HandshakeError::Decode(
                DecodeError::ExpectedHandshake(_) | DecodeError::UnsupportedWireVersion(_),
            )) => return Err(reject(RejectReason::ExpectedHello)),
            Err(e) => return Err(BoardRefusal::Close(e)),
        };
        let hello = match msg {
            Message::Hello(h) => h,
            _ => return Err(reject(RejectReason::ExpectedHello)),
        };
        if hello.version.major != PROTOCOL_VERSION.major {
            return Err(reject(RejectReason::VersionMismatch));
        }
        let welcome = Message::Welcome(Welcome {
            version: PROTOCOL_VERSION,
            challenge,
            n_axes,
            enabled_mask,
        });
        let n = encode_plain(&welcome, out)
            .map_err(|e| BoardRefusal::Close(HandshakeError::Encode(e)))?;
        let mut t = Sha256::new();
        t.update(hello_bytes);
        t.update(&out[..n]);
        let th = t.finalize();
        let keys = derive(psk, &hello.client_nonce, &challenge, &th);
        Ok((BoardAwaitAuth { hello, keys }, n))
    }

    /// The host's Hello.
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// Takes the second frame: a valid Auth proves that the host knows the key.
    pub fn on_auth(self, frame: &[u8]) -> Result<BoardVerified, HandshakeError> {
        let (msg, _, _) = plain(frame)?;
        let a = match msg {
            Message::Auth(a) => a,
            other => return Err(HandshakeError::Unexpected(other.msg_type())),
        };
        finished(&self.keys.confirm, HOST_FINISHED, &[])
            .verify_slice(&a.mac)
            .map_err(|_| HandshakeError::AuthFailed)?;
        Ok(BoardVerified {
            hello: self.hello,
            keys: self.keys,
        })
    }
}

/// The AuthResult that tells a host its proof was wrong (no tag: there is nothing to
/// prove to a peer without the key).
pub fn encode_auth_failure(out: &mut [u8]) -> Result<usize, EncodeError> {
    encode_plain(
        &Message::AuthResult(AuthResult {
            ok: false,
            granted: Role::Observer,
            board_mac: [0; FINISHED_LEN],
        }),
        out,
    )
}

impl BoardVerified {
    /// The host's Hello.
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// Encodes the AuthResult granting `granted` into `out`; the session is open.
    pub fn finish(self, granted: Role, out: &mut [u8]) -> Result<(Session, usize), EncodeError> {
        let board_mac: [u8; FINISHED_LEN] = board_finished_mac(&self.keys, true, granted)
            .finalize()
            .into_bytes()
            .into();
        let n = encode_plain(
            &Message::AuthResult(AuthResult {
                ok: true,
                granted,
                board_mac,
            }),
            out,
        )?;
        Ok((
            Session::new(&self.keys.board_to_host, &self.keys.host_to_board),
            n,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{MAX_FRAME, Units};

    const PSK: &[u8; 32] = b"0123456789abcdef0123456789abcdef";

    fn hello(role: Role) -> Hello {
        Hello {
            version: PROTOCOL_VERSION,
            role,
            status_rate_hz: 100,
            client_nonce: [7; NONCE_LEN],
        }
    }

    fn handshake(psk: &[u8]) -> Result<(Session, Session), HandshakeError> {
        let (host, board, role) =
            establish_in_memory(psk, hello(Role::Commander), [9; NONCE_LEN], Role::Commander)?;
        assert_eq!(role, Role::Commander);
        Ok((host, board))
    }

    #[test]
    fn handshake_then_sealed_frames_both_ways() {
        let (mut host, mut board) = handshake(PSK).expect("handshake");
        let mut buf = [0u8; MAX_FRAME];
        let sp = Message::Setpoints(crate::Setpoints {
            seq: 1,
            host_time_ns: 2,
            units: Units::Counts,
            axis_mask: 0xFF,
            values: [1.0; 8],
        });
        let (n, c) = host.tx.seal(&sp, &mut buf).expect("seal");
        assert_eq!(c, 1);
        let (f, used) = board.rx.open(&buf[..n]).expect("open");
        assert_eq!((f.message, f.counter, used), (sp, 1, n));
        // Replay of the same frame.
        assert_eq!(
            board.rx.open(&buf[..n]),
            Err(DecodeError::Replayed {
                counter: 1,
                last: 1
            })
        );
        // Reflection: the board must not accept its own direction's frames.
        let (n, _) = board.tx.seal(&Message::Arm, &mut buf).expect("seal");
        assert_eq!(board.rx.open(&buf[..n]), Err(DecodeError::BadTag));
        assert!(host.rx.open(&buf[..n]).is_ok());
        // Every bit of a sealed frame is covered.
        let (n, _) = host.tx.seal(&Message::Disarm, &mut buf).expect("seal");
        for bit in 0..n * 8 {
            let mut g = buf;
            g[bit / 8] ^= 1 << (bit % 8);
            assert!(board.rx.clone().open(&g[..n]).is_err(), "bit {bit}");
        }
        assert!(board.rx.open(&buf[..n]).is_ok());
    }

    #[test]
    fn wrong_key_fails() {
        let other = b"another key, also 32 bytes long!";
        let mut a = [0u8; MAX_FRAME];
        let mut b = [0u8; MAX_FRAME];
        let (h, n) = HostHandshake::start(hello(Role::Commander), &mut a).expect("hello");
        let (bw, m) =
            BoardAwaitAuth::on_hello(PSK, &a[..n], [9; NONCE_LEN], 8, 0x7F, &mut b).expect("w");
        let (_, n) = h.on_welcome(other, &b[..m], &mut a).expect("auth");
        assert_eq!(bw.on_auth(&a[..n]).err(), Some(HandshakeError::AuthFailed));
    }

    #[test]
    fn sessions_have_distinct_keys() {
        let (mut h1, _) = handshake(PSK).expect("1");
        // Same nonces, but a different challenge: different keys.
        let mut a = [0u8; MAX_FRAME];
        let mut b = [0u8; MAX_FRAME];
        let (h, n) = HostHandshake::start(hello(Role::Commander), &mut a).expect("hello");
        let (bw, m) =
            BoardAwaitAuth::on_hello(PSK, &a[..n], [10; NONCE_LEN], 8, 0x7F, &mut b).expect("w");
        let (ha, n) = h.on_welcome(PSK, &b[..m], &mut a).expect("auth");
        let (mut b2, m) = bw
            .on_auth(&a[..n])
            .expect("ok")
            .finish(Role::Observer, &mut b)
            .expect("r");
        let _ = ha.on_result(&b[..m]).expect("result");
        let (n, _) = h1.tx.seal(&Message::Arm, &mut a).expect("seal");
        assert_eq!(b2.rx.open(&a[..n]), Err(DecodeError::BadTag));
    }

    #[test]
    fn tampered_handshake_fields_fail_authentication() {
        let mut a = [0u8; MAX_FRAME];
        let mut b = [0u8; MAX_FRAME];
        let (h, n) = HostHandshake::start(hello(Role::Observer), &mut a).expect("hello");
        // A relay turns the observer request into a commander request (and fixes the
        // keyless checksum).
        let mut forged = hello(Role::Observer);
        forged.role = Role::Commander;
        let mut f = [0u8; MAX_FRAME];
        let fl = encode_plain(&Message::Hello(forged), &mut f).expect("forge");
        assert_eq!(fl, n);
        let (bw, m) =
            BoardAwaitAuth::on_hello(PSK, &f[..fl], [1; NONCE_LEN], 8, 0x7F, &mut b).expect("w");
        let (_ha, n) = h.on_welcome(PSK, &b[..m], &mut a).expect("auth");
        assert_eq!(bw.on_auth(&a[..n]).err(), Some(HandshakeError::AuthFailed));
    }

    #[test]
    fn old_and_foreign_first_frames_are_refused_with_a_reason() {
        let mut out = [0u8; MAX_FRAME];
        let legacy = crate::encode_legacy_reject(PROTOCOL_VERSION);
        assert!(matches!(
            BoardAwaitAuth::on_hello(PSK, &legacy, [0; 32], 8, 0x7F, &mut out),
            Err(BoardRefusal::Legacy)
        ));
        let mut h = hello(Role::Commander);
        h.version.major = 1;
        let n = encode_plain(&Message::Hello(h), &mut out).expect("enc");
        let f = out;
        assert!(matches!(
            BoardAwaitAuth::on_hello(PSK, &f[..n], [0; 32], 8, 0x7F, &mut out),
            Err(BoardRefusal::Reject(Reject {
                reason: RejectReason::VersionMismatch,
                ..
            }))
        ));
    }
}
