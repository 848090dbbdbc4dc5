//! Round-trip properties and malformed-input handling of the wire protocol, in plain
//! (handshake) and sealed (session) frames.

use proptest::prelude::*;
use protocol::session::{Opener, Sealer, Session, establish_in_memory};
use protocol::*;

fn arb_enum<T: Copy + core::fmt::Debug + 'static>(all: &'static [T]) -> impl Strategy<Value = T> {
    proptest::sample::select(all)
}

fn arb_version() -> impl Strategy<Value = Version> {
    (any::<u16>(), any::<u16>()).prop_map(|(major, minor)| Version { major, minor })
}

fn arb_setpoints() -> impl Strategy<Value = Setpoints> {
    (
        any::<u32>(),
        any::<u64>(),
        arb_enum(Units::ALL),
        any::<u8>(),
        prop::array::uniform8(-1.0e3f64..1.0e3),
    )
        .prop_map(|(seq, host_time_ns, units, axis_mask, values)| Setpoints {
            seq,
            host_time_ns,
            units,
            axis_mask,
            values,
        })
}

fn arb_param_ref() -> impl Strategy<Value = ParamRef> {
    (0u8..8, arb_enum(ParamId::ALL)).prop_map(|(axis, id)| ParamRef { axis, id })
}

fn arb_status() -> impl Strategy<Value = Status> {
    (
        (
            any::<u64>(),
            arb_enum(State::ALL),
            arb_enum(FaultCode::ALL),
            prop_oneof![0u8..8, Just(0xFFu8)],
            -1e9f64..1e9,
        ),
        (
            any::<u8>(),
            any::<u8>(),
            any::<u8>(),
            any::<bool>(),
            any::<bool>(),
            any::<bool>(),
            any::<u32>(),
            any::<u32>(),
        ),
        (
            prop::array::uniform8(any::<i64>()),
            prop::array::uniform8(any::<i64>()),
            prop::array::uniform8(any::<i64>()),
        ),
        (
            prop::array::uniform8(-2047i16..=2047),
            prop::array::uniform8(-10.0f32..10.0),
            prop::array::uniform4(any::<i32>()),
        ),
        (
            any::<u64>(),
            prop::array::uniform6(any::<u32>()),
            prop::array::uniform8(any::<u32>()),
        ),
    )
        .prop_map(|(a, b, c, d, e)| Status {
            board_time_ns: a.0,
            state: a.1,
            fault: a.2,
            fault_axis: a.3,
            fault_value: a.4,
            enabled_mask: b.0,
            homed_mask: b.1,
            limit_switches: b.2,
            estop: b.3,
            outputs_enabled: b.4,
            lease_held: b.5,
            last_setpoint_seq: b.6,
            encoder_resets: b.7,
            position: c.0,
            setpoint: c.1,
            target: c.2,
            pwm: d.0,
            current: d.1,
            aux: d.2,
            timing: LoopTiming {
                cycles: e.0,
                overruns: e.1[0],
                period_mean_ns: e.1[1],
                lateness_max_ns: e.1[2],
                lateness_p99_ns: e.1[3],
                compute_max_ns: e.1[4],
                histogram: e.2,
            },
        })
}

fn arb_handshake() -> impl Strategy<Value = Message> {
    prop_oneof![
        (
            arb_version(),
            arb_enum(Role::ALL),
            any::<u16>(),
            any::<[u8; 32]>()
        )
            .prop_map(
                |(version, role, status_rate_hz, client_nonce)| Message::Hello(Hello {
                    version,
                    role,
                    status_rate_hz,
                    client_nonce
                })
            ),
        any::<[u8; 32]>().prop_map(|mac| Message::Auth(Auth { mac })),
        (arb_version(), any::<[u8; 32]>(), any::<u8>(), any::<u8>()).prop_map(
            |(version, challenge, n_axes, enabled_mask)| Message::Welcome(Welcome {
                version,
                challenge,
                n_axes,
                enabled_mask
            })
        ),
        (arb_enum(RejectReason::ALL), arb_version())
            .prop_map(|(reason, version)| Message::Reject(Reject { reason, version })),
        (any::<bool>(), arb_enum(Role::ALL), any::<[u8; 32]>()).prop_map(
            |(ok, granted, board_mac)| Message::AuthResult(AuthResult {
                ok,
                granted,
                board_mac
            })
        ),
    ]
}

fn arb_session_message() -> impl Strategy<Value = Message> {
    prop_oneof![
        Just(Message::Arm),
        Just(Message::Disarm),
        Just(Message::ResetFault),
        any::<u8>().prop_map(|axis_mask| Message::Home(Home { axis_mask })),
        arb_setpoints().prop_map(Message::Setpoints),
        any::<u64>().prop_map(|host_time_ns| Message::Heartbeat(Heartbeat { host_time_ns })),
        arb_param_ref().prop_map(Message::GetParam),
        (arb_param_ref(), -1e12f64..1e12)
            .prop_map(|(param, value)| Message::SetParam(ParamValue { param, value })),
        (arb_param_ref(), -1e12f64..1e12)
            .prop_map(|(param, value)| Message::ParamValue(ParamValue { param, value })),
        (any::<u64>(), arb_enum(MsgType::ALL)).prop_map(|(request_seq, request)| Message::Ack(
            Ack {
                request_seq,
                request
            }
        )),
        (
            any::<u64>(),
            arb_enum(MsgType::ALL),
            arb_enum(NackCode::ALL)
        )
            .prop_map(|(request_seq, request, code)| Message::Nack(Nack {
                request_seq,
                request,
                code
            })),
        arb_status().prop_map(Message::Status),
    ]
}

fn arb_message() -> impl Strategy<Value = Message> {
    prop_oneof![arb_handshake(), arb_session_message()]
}

const PSK: &[u8; 32] = b"protocol test key of 32 bytes ok";

/// An established session: (host side, board side).
fn sessions() -> (Session, Session) {
    let hello = Hello {
        version: PROTOCOL_VERSION,
        role: Role::Commander,
        status_rate_hz: 10,
        client_nonce: [5; 32],
    };
    let (host, board, _) =
        establish_in_memory(PSK, hello, [6; 32], Role::Commander).expect("session");
    (host, board)
}

/// The frame of `m`: plain for handshake messages, sealed by `tx` otherwise.
fn encode(tx: &mut Sealer, m: &Message) -> Vec<u8> {
    let mut buf = [0u8; MAX_FRAME];
    let n = if m.msg_type().is_handshake() {
        encode_plain(m, &mut buf).expect("valid message encodes")
    } else {
        tx.seal(m, &mut buf).expect("valid message encodes").0
    };
    buf[..n].to_vec()
}

fn decode(rx: &mut Opener, bytes: &[u8]) -> Result<(Frame, usize), DecodeError> {
    match parse_header(bytes) {
        Ok(h) if h.msg_type.is_handshake() => decode_plain(bytes),
        _ => rx.open(bytes),
    }
}

/// Re-computes the checksum of a plain frame whose header or payload was modified, so
/// that only the semantic checks can reject it.
fn rechecksum(frame: &mut [u8]) {
    use sha2::Digest;
    let n = frame.len() - TAG_LEN;
    let d = sha2::Sha256::digest(&frame[..n]);
    frame[n..].copy_from_slice(&d[..TAG_LEN]);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn decode_encode_roundtrip(m in arb_message(), skip in 0u64..5) {
        let (mut host, mut board) = sessions();
        // Earlier frames of the stream, each delivered (the stream is consecutive).
        for _ in 0..skip {
            let earlier = encode(&mut host.tx, &Message::Arm);
            decode(&mut board.rx, &earlier).expect("earlier frame");
        }
        let bytes = encode(&mut host.tx, &m);
        prop_assert_eq!(parse_header(&bytes).map(|h| h.frame_len), Ok(bytes.len()));
        let (f, used) = decode(&mut board.rx, &bytes).expect("decodes");
        prop_assert_eq!(used, bytes.len());
        let want = if m.msg_type().is_handshake() { 0 } else { skip + 1 };
        prop_assert_eq!(f.counter, want);
        prop_assert_eq!(f.message, m);
    }

    #[test]
    fn every_truncation_is_incomplete(m in arb_message(), cut in 0usize..600) {
        let (mut host, mut board) = sessions();
        let bytes = encode(&mut host.tx, &m);
        let cut = cut % bytes.len();
        let incomplete = matches!(decode(&mut board.rx, &bytes[..cut]), Err(DecodeError::Incomplete { .. }));
        prop_assert!(incomplete, "cut at {}", cut);
    }

    #[test]
    fn any_single_bit_flip_is_rejected(m in arb_message(), bit in 0usize..5000) {
        let (mut host, mut board) = sessions();
        let mut bytes = encode(&mut host.tx, &m);
        let bit = bit % (bytes.len() * 8);
        bytes[bit / 8] ^= 1 << (bit % 8);
        prop_assert!(decode(&mut board.rx, &bytes).is_err(), "flipped bit {} accepted", bit);
    }

    #[test]
    fn garbage_payload_behind_a_valid_tag_never_panics(t in any::<u8>(), payload in prop::collection::vec(any::<u8>(), 0..400)) {
        let (mut host, mut board) = sessions();
        let mut f = Vec::new();
        f.extend_from_slice(&MAGIC);
        f.push(WIRE_VERSION);
        f.push(t);
        f.extend_from_slice(&0u64.to_le_bytes());
        f.extend_from_slice(&(payload.len() as u16).to_le_bytes());
        f.extend_from_slice(&payload);
        f.extend_from_slice(&[0; TAG_LEN]);
        host.tx.seal_bytes(&mut f).expect("seal");
        // Either a valid message of exactly that layout or a typed error; never a panic.
        if let Ok((frame, used)) = board.rx.open(&f) {
            prop_assert_eq!(used, f.len());
            prop_assert_eq!(frame.message.msg_type().payload_len(), payload.len());
        }
        let mut g = f.clone();
        rechecksum(&mut g);
        let _ = decode_plain(&g);
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..700)) {
        let (_, mut board) = sessions();
        let _ = decode_plain(&bytes);
        let _ = board.rx.open(&bytes);
    }
}

/// A sealed Setpoints frame with raw f64 values patched in (the encoder refuses
/// invalid values, a peer holding the key might not).
fn setpoint_frame(tx: &mut Sealer, values: [f64; 8], units: Units) -> Vec<u8> {
    let sp = Setpoints {
        seq: 1,
        host_time_ns: 2,
        units,
        axis_mask: 0xFF,
        values: [0.0; 8],
    };
    let mut f = encode(&mut tx.clone(), &Message::Setpoints(sp));
    for (i, v) in values.iter().enumerate() {
        let o = HEADER_LEN + 14 + 8 * i;
        f[o..o + 8].copy_from_slice(&v.to_le_bytes());
    }
    tx.seal_bytes(&mut f).expect("seal");
    f
}

#[test]
fn nan_and_infinite_setpoints_are_typed_errors() {
    let (mut host, mut board) = sessions();
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut v = [0.0; 8];
        v[3] = bad;
        assert_eq!(
            board
                .rx
                .open(&setpoint_frame(&mut host.tx, v, Units::Counts)),
            Err(DecodeError::NotFinite { field: "setpoint" })
        );
    }
}

#[test]
fn out_of_range_setpoints_are_typed_errors() {
    let (mut host, mut board) = sessions();
    let mut v = [0.0; 8];
    v[0] = 2.0e16;
    assert_eq!(
        board
            .rx
            .open(&setpoint_frame(&mut host.tx, v, Units::Counts)),
        Err(DecodeError::OutOfRange { field: "setpoint" })
    );
    let mut v = [0.0; 8];
    v[6] = 1.0e4;
    assert_eq!(
        board
            .rx
            .open(&setpoint_frame(&mut host.tx, v, Units::Joint)),
        Err(DecodeError::OutOfRange { field: "setpoint" })
    );
    // The spare axis stays in counts even in joint units.
    let mut v = [0.0; 8];
    v[7] = 1.0e6;
    assert!(
        board
            .rx
            .open(&setpoint_frame(&mut host.tx, v, Units::Joint))
            .is_ok()
    );
    // The encoder refuses to produce such frames in the first place.
    let sp = Setpoints {
        seq: 1,
        host_time_ns: 0,
        units: Units::Counts,
        axis_mask: 1,
        values: [f64::NAN; 8],
    };
    assert_eq!(
        host.tx.seal(&Message::Setpoints(sp), &mut [0u8; MAX_FRAME]),
        Err(EncodeError::InvalidField("setpoint"))
    );
}

#[test]
fn header_errors_are_typed() {
    let (mut host, mut board) = sessions();
    let good = encode(&mut host.tx, &Message::Arm);
    let mut f = good.clone();
    f[0] = b'X';
    assert_eq!(board.rx.open(&f), Err(DecodeError::BadMagic));
    let mut f = good.clone();
    f[2] = 9;
    assert_eq!(
        board.rx.open(&f),
        Err(DecodeError::UnsupportedWireVersion(9))
    );
    let mut f = good.clone();
    f[12..14].copy_from_slice(&600u16.to_le_bytes());
    assert_eq!(parse_header(&f), Err(DecodeError::Oversized(600)));
    let mut f = good.clone();
    f[3] = 0x55;
    assert_eq!(board.rx.open(&f), Err(DecodeError::UnknownType(0x55)));
    let mut f = good.clone();
    let n = f.len();
    f[n - 1] ^= 0xFF;
    assert_eq!(board.rx.open(&f), Err(DecodeError::BadTag));
    // A known type with the wrong payload length.
    let mut f = encode(&mut host.tx, &Message::Home(Home { axis_mask: 3 }));
    f[3] = MsgType::Arm.as_u8();
    assert_eq!(
        board.rx.open(&f),
        Err(DecodeError::BadLength {
            msg: MsgType::Arm,
            got: 1,
            expected: 0
        })
    );
    // A plain frame with a wrong checksum.
    let mut h = encode(&mut host.tx, &Message::Auth(Auth { mac: [1; 32] }));
    let n = h.len();
    h[n - 1] ^= 1;
    assert_eq!(decode_plain(&h), Err(DecodeError::BadChecksum));
}

#[test]
fn session_and_handshake_messages_stay_in_their_frames() {
    let (mut host, mut board) = sessions();
    // A session message in a plain frame (a relay without the key trying to inject).
    let mut f = encode(&mut host.tx.clone(), &Message::Arm);
    f[4..12].copy_from_slice(&0u64.to_le_bytes());
    rechecksum(&mut f);
    assert_eq!(
        decode_plain(&f),
        Err(DecodeError::ExpectedHandshake(MsgType::Arm))
    );
    assert_eq!(board.rx.open(&f), Err(DecodeError::BadTag));
    assert_eq!(
        encode_plain(&Message::Arm, &mut [0u8; MAX_FRAME]),
        Err(EncodeError::RequiresSession(MsgType::Arm))
    );
    // A handshake message inside the session.
    let hello = encode(&mut host.tx, &Message::Auth(Auth { mac: [0; 32] }));
    assert_eq!(
        board.rx.open(&hello),
        Err(DecodeError::UnexpectedHandshake(MsgType::Auth))
    );
    assert_eq!(
        host.tx
            .seal(&Message::Auth(Auth { mac: [0; 32] }), &mut [0u8; MAX_FRAME]),
        Err(EncodeError::HandshakeOnly(MsgType::Auth))
    );
}

#[test]
fn counters_must_be_consecutive() {
    let (mut host, mut board) = sessions();
    let a = encode(&mut host.tx, &Message::Arm);
    let b = encode(&mut host.tx, &Message::Disarm);
    let c = encode(&mut host.tx, &Message::ResetFault);
    // A frame dropped on the way (a relay without the key dropping a Disarm): the next
    // one is refused, and the session ends.
    assert_eq!(
        board.rx.open(&b),
        Err(DecodeError::Gap {
            counter: 2,
            expected: 1
        })
    );
    assert!(board.rx.open(&a).is_ok());
    assert_eq!(
        board.rx.open(&a),
        Err(DecodeError::Replayed {
            counter: 1,
            last: 1
        })
    );
    assert!(board.rx.open(&b).is_ok());
    assert_eq!(
        board.rx.open(&a),
        Err(DecodeError::Replayed {
            counter: 1,
            last: 2
        })
    );
    let (f, _) = board.rx.open(&c).expect("the next counter");
    assert_eq!(f.counter, 3);
}

#[test]
fn invalid_enum_values_are_typed_errors() {
    let (mut host, mut board) = sessions();
    let mut f = encode(
        &mut host.tx.clone(),
        &Message::Setpoints(Setpoints {
            seq: 1,
            host_time_ns: 0,
            units: Units::Counts,
            axis_mask: 1,
            values: [0.0; 8],
        }),
    );
    f[HEADER_LEN + 12] = 7; // units
    host.tx.seal_bytes(&mut f).expect("seal");
    assert_eq!(
        board.rx.open(&f),
        Err(DecodeError::InvalidEnum {
            field: "units",
            value: 7
        })
    );
    let mut f = encode(
        &mut host.tx.clone(),
        &Message::GetParam(ParamRef {
            axis: 0,
            id: ParamId::Kp,
        }),
    );
    f[HEADER_LEN] = 8; // axis out of range
    host.tx.seal_bytes(&mut f).expect("seal");
    assert_eq!(
        board.rx.open(&f),
        Err(DecodeError::OutOfRange { field: "axis" })
    );
}

#[test]
fn two_frames_back_to_back_decode_in_order() {
    let (mut host, mut board) = sessions();
    let mut s = encode(&mut host.tx, &Message::Arm);
    s.extend(encode(
        &mut host.tx,
        &Message::Heartbeat(Heartbeat { host_time_ns: 42 }),
    ));
    let (a, n) = board.rx.open(&s).expect("first");
    let (b, m) = board.rx.open(&s[n..]).expect("second");
    assert_eq!((a.counter, a.message), (1, Message::Arm));
    assert_eq!(
        (b.counter, b.message),
        (2, Message::Heartbeat(Heartbeat { host_time_ns: 42 }))
    );
    assert_eq!(n + m, s.len());
}

#[test]
fn an_old_peer_gets_its_refusal_in_its_own_format() {
    let f = encode_legacy_reject(PROTOCOL_VERSION);
    assert_eq!(legacy_frame_len(&f), Some(f.len()));
    assert_eq!(&f[..4], &[b'C', b'T', 1, MsgType::Reject.as_u8()]);
    assert_eq!(f[10], RejectReason::VersionMismatch.as_u8());
    assert_eq!(u16::from_le_bytes([f[11], f[12]]), PROTOCOL_VERSION.major);
    // Its own parser sees a wire-version-1 frame, not garbage.
    assert_eq!(
        parse_header(&f),
        Err(DecodeError::UnsupportedWireVersion(1))
    );
}

#[test]
fn status_fits_and_default_is_safe() {
    assert!(MsgType::Status.payload_len() <= MAX_PAYLOAD);
    let s = Status::default();
    assert_eq!(s.state, State::Disabled);
    assert!(!s.outputs_enabled);
    assert_eq!(s.pwm, [0; 8]);
}
