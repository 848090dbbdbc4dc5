//! Writes the seed corpus of the fuzz targets (`crates/protocol/fuzz`): valid frames
//! of every message type and whole handshakes with the keys the targets use, so that
//! libFuzzer starts behind the header, length and checksum checks instead of having to
//! discover a valid frame by itself.
//!
//! `cargo run -p protocol --bin fuzz_seeds -- DIR` writes `DIR/<target>/<seed>` for
//! each target (`scripts/fuzz-smoke` passes `DIR/<target>` as a read-only corpus).
//! Nothing here is committed: the seeds follow the code.

use protocol::session::{BoardAwaitAuth, HostHandshake, Sealer};
use protocol::{
    Ack, AuthResult, FaultCode, Heartbeat, Hello, Home, MAX_FRAME, Message, MsgType, N_AXES, Nack,
    NackCode, PROTOCOL_VERSION, ParamId, ParamRef, ParamValue, Reject, RejectReason, Role,
    Setpoints, State, Status, Units, Welcome, decode_plain, encode_plain,
};
use std::path::Path;

/// The pre-shared key of the handshake targets.
const HANDSHAKE_PSK: [u8; 32] = [0x17; 32];
/// The session key of the `open` target.
const SESSION_KEY: [u8; 32] = [0x42; 32];
/// The Hello the `handshake_host` target sends.
const HOST_HELLO: Hello = Hello {
    version: PROTOCOL_VERSION,
    role: Role::Commander,
    status_rate_hz: 100,
    client_nonce: [9; 32],
};
/// The board's challenge in the `handshake_board` target.
const BOARD_CHALLENGE: [u8; 32] = [3; 32];

/// One seed: the target, a name, the bytes.
type Seed = (&'static str, String, Vec<u8>);

fn plain(m: &Message) -> Vec<u8> {
    let mut buf = [0u8; MAX_FRAME];
    let n = encode_plain(m, &mut buf).expect("a handshake message encodes");
    buf[..n].to_vec()
}

fn sealed(m: &Message) -> Vec<u8> {
    let mut buf = [0u8; MAX_FRAME];
    let (n, _) = Sealer::with_key(&SESSION_KEY)
        .seal(m, &mut buf)
        .expect("a session message seals");
    buf[..n].to_vec()
}

/// The same frame with one bit of its proof (the MAC of an Auth or AuthResult) flipped:
/// well formed, but the proof is wrong.
fn wrong_proof(frame: &[u8]) -> Vec<u8> {
    let (f, _) = decode_plain(frame).expect("a plain frame");
    plain(&match f.message {
        Message::Auth(mut a) => {
            a.mac[0] ^= 1;
            Message::Auth(a)
        }
        Message::AuthResult(mut r) => {
            r.board_mac[0] ^= 1;
            Message::AuthResult(r)
        }
        other => other,
    })
}

/// Every message of a session, one or more values each.
fn session_messages() -> Vec<(String, Message)> {
    let mut v = vec![
        ("arm".to_string(), Message::Arm),
        ("disarm".to_string(), Message::Disarm),
        ("reset_fault".to_string(), Message::ResetFault),
        ("home".to_string(), Message::Home(Home { axis_mask: 0x7F })),
        (
            "heartbeat".to_string(),
            Message::Heartbeat(Heartbeat {
                host_time_ns: 123_456_789,
            }),
        ),
    ];
    for (u, units) in Units::ALL.iter().enumerate() {
        v.push((
            format!("setpoints_{u}"),
            Message::Setpoints(Setpoints {
                seq: 7,
                host_time_ns: 1_000_000,
                units: *units,
                axis_mask: 0x7F,
                values: core::array::from_fn(|i| i as f64 * 0.25 - 1.0),
            }),
        ));
    }
    for (i, id) in ParamId::ALL.iter().enumerate() {
        let param = ParamRef { axis: 1, id: *id };
        v.push((format!("get_param_{i}"), Message::GetParam(param)));
        v.push((
            format!("set_param_{i}"),
            Message::SetParam(ParamValue { param, value: 0.5 }),
        ));
        v.push((
            format!("param_value_{i}"),
            Message::ParamValue(ParamValue { param, value: 2.0 }),
        ));
    }
    v.push((
        "ack".to_string(),
        Message::Ack(Ack {
            request_seq: 3,
            request: MsgType::Arm,
        }),
    ));
    for (i, code) in NackCode::ALL.iter().enumerate() {
        v.push((
            format!("nack_{i}"),
            Message::Nack(Nack {
                request_seq: 4,
                request: MsgType::Setpoints,
                code: *code,
            }),
        ));
    }
    for (i, (state, fault)) in State::ALL
        .iter()
        .zip(FaultCode::ALL.iter().cycle())
        .enumerate()
    {
        v.push((
            format!("status_{i}"),
            Message::Status(Status {
                board_time_ns: 5_000_000,
                state: *state,
                fault: *fault,
                enabled_mask: 0x7F,
                position: core::array::from_fn(|a| a as i64 * 1000 - 3000),
                setpoint: [10; N_AXES],
                current: [0.1; N_AXES],
                ..Status::default()
            }),
        ));
    }
    v
}

/// The seeds of every target.
fn seeds() -> Vec<Seed> {
    let mut out: Vec<Seed> = Vec::new();
    let mut buf = [0u8; MAX_FRAME];

    // The whole handshake with the targets' key and nonces.
    let (host, n) = HostHandshake::start(HOST_HELLO, &mut buf).expect("hello");
    let hello = buf[..n].to_vec();
    let (board, n) =
        BoardAwaitAuth::on_hello(&HANDSHAKE_PSK, &hello, BOARD_CHALLENGE, 8, 0x7F, &mut buf)
            .unwrap_or_else(|_| panic!("the board accepts the Hello"));
    let welcome = buf[..n].to_vec();
    let (_, n) = host
        .on_welcome(&HANDSHAKE_PSK, &welcome, &mut buf)
        .expect("the host accepts the Welcome");
    let auth = buf[..n].to_vec();
    let verified = board.on_auth(&auth).expect("the board accepts the Auth");
    let (_, n) = verified.finish(Role::Commander, &mut buf).expect("finish");
    let result = buf[..n].to_vec();

    let reject = |reason| {
        plain(&Message::Reject(Reject {
            reason,
            version: PROTOCOL_VERSION,
        }))
    };
    let failure = plain(&Message::AuthResult(AuthResult {
        ok: false,
        granted: Role::Observer,
        board_mac: [0; 32],
    }));

    // decode_plain: each handshake message, and a sequence of them.
    let handshake = [
        ("hello", hello.clone()),
        ("welcome", welcome.clone()),
        ("auth", auth.clone()),
        ("auth_result", result.clone()),
        ("auth_failure", failure.clone()),
    ];
    for (name, f) in &handshake {
        out.push(("decode_plain", name.to_string(), f.clone()));
    }
    for (i, r) in RejectReason::ALL.iter().enumerate() {
        out.push(("decode_plain", format!("reject_{i}"), reject(*r)));
    }
    out.push((
        "decode_plain",
        "sequence".into(),
        [hello.clone(), welcome.clone(), auth.clone(), result.clone()].concat(),
    ));

    // handshake_board: the Hello, then an Auth whose proof is one bit off (a right one
    // would open a session, which the target asserts a fuzzer can never do).
    let wrong_auth = wrong_proof(&auth);
    out.push((
        "handshake_board",
        "hello_wrong_auth".into(),
        [hello.clone(), wrong_auth].concat(),
    ));
    out.push(("handshake_board", "hello_only".into(), hello.clone()));
    out.push((
        "handshake_board",
        "hello_then_hello".into(),
        [hello.clone(), hello.clone()].concat(),
    ));

    // handshake_host: the board's Welcome, then an AuthResult with a wrong proof, a
    // failure or a Reject.
    let wrong_result = wrong_proof(&result);
    out.push((
        "handshake_host",
        "welcome_wrong_result".into(),
        [welcome.clone(), wrong_result].concat(),
    ));
    out.push((
        "handshake_host",
        "welcome_failure".into(),
        [welcome.clone(), failure].concat(),
    ));
    for (i, r) in RejectReason::ALL.iter().enumerate() {
        out.push(("handshake_host", format!("reject_{i}"), reject(*r)));
        out.push((
            "handshake_host",
            format!("welcome_reject_{i}"),
            [welcome.clone(), reject(*r)].concat(),
        ));
    }
    out.push((
        "handshake_host",
        "other_welcome".into(),
        plain(&Message::Welcome(Welcome {
            version: PROTOCOL_VERSION,
            challenge: [0xAB; 32],
            n_axes: 4,
            enabled_mask: 0x0F,
        })),
    ));

    // open: every session message sealed with the target's key (first counter).
    for (name, m) in session_messages() {
        out.push(("open", name, sealed(&m)));
    }
    out
}

fn write(dir: &Path) -> std::io::Result<usize> {
    let all = seeds();
    for (target, name, bytes) in &all {
        let d = dir.join(target);
        std::fs::create_dir_all(&d)?;
        std::fs::write(d.join(name), bytes)?;
    }
    Ok(all.len())
}

fn main() {
    let Some(dir) = std::env::args_os().nth(1) else {
        eprintln!("usage: fuzz_seeds DIR");
        std::process::exit(2);
    };
    match write(Path::new(&dir)) {
        Ok(n) => println!("{n} seeds in {}", Path::new(&dir).display()),
        Err(e) => {
            eprintln!("fuzz_seeds: {}: {e}", Path::new(&dir).display());
            std::process::exit(1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::parse_header;
    use protocol::session::HandshakeError;
    use protocol::session::Opener;

    fn of(target: &str) -> Vec<(String, Vec<u8>)> {
        seeds()
            .into_iter()
            .filter(|s| s.0 == target)
            .map(|s| (s.1, s.2))
            .collect()
    }

    /// Splits like the handshake targets: the first whole frame, then the rest.
    fn split(data: &[u8]) -> (&[u8], &[u8]) {
        let n = parse_header(data)
            .map(|h| h.frame_len)
            .unwrap_or(data.len().min(64));
        data.split_at(n.min(data.len()))
    }

    #[test]
    fn every_plain_seed_decodes_to_its_end() {
        for (name, data) in of("decode_plain") {
            let mut rest = &data[..];
            while !rest.is_empty() {
                let (_, used) = decode_plain(rest).unwrap_or_else(|e| panic!("{name}: {e:?}"));
                rest = &rest[used..];
            }
        }
    }

    #[test]
    fn every_sealed_seed_opens_and_covers_every_session_message() {
        let seeds = of("open");
        let mut types = Vec::new();
        for (name, data) in &seeds {
            let (f, used) = Opener::with_key(&SESSION_KEY)
                .open(data)
                .unwrap_or_else(|e| panic!("{name}: {e:?}"));
            assert_eq!(used, data.len());
            types.push(f.message.msg_type());
        }
        for t in MsgType::ALL.iter().filter(|t| !t.is_handshake()) {
            assert!(types.contains(t), "no seed of {t:?}");
        }
    }

    #[test]
    fn the_board_seeds_reach_the_proof_and_fail_it() {
        let mut reached = 0;
        for (name, data) in of("handshake_board") {
            let (first, second) = split(&data);
            let mut out = [0u8; MAX_FRAME];
            let (hs, _) =
                BoardAwaitAuth::on_hello(&HANDSHAKE_PSK, first, BOARD_CHALLENGE, 8, 0x7F, &mut out)
                    .unwrap_or_else(|_| panic!("{name}: the Hello is refused"));
            let e = hs.on_auth(second).err().expect("never a session");
            reached += usize::from(matches!(e, HandshakeError::AuthFailed));
        }
        assert_eq!(reached, 1, "the wrong Auth fails on its proof");
    }

    #[test]
    fn the_host_seeds_reach_the_proof_and_fail_it() {
        let mut past_welcome = 0;
        for (name, data) in of("handshake_host") {
            let mut out = [0u8; MAX_FRAME];
            let (hs, _) = HostHandshake::start(HOST_HELLO, &mut out).expect("hello");
            let (first, second) = split(&data);
            if let Ok((hs, _)) = hs.on_welcome(&HANDSHAKE_PSK, first, &mut out) {
                past_welcome += 1;
                assert!(hs.on_result(second).is_err(), "{name} opened a session");
            }
        }
        assert!(past_welcome >= 2 + RejectReason::ALL.len());
    }
}
