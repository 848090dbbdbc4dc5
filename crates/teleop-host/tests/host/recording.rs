//! MCAP recordings read back with the mcap crate and with the crate's reader, including a
//! file whose writer never finished (as after a crash or kill).

use crate::common::temp_dir;
use kinematics::{JointVector, RobotModel, fk_tip};
use teleop_host::config::Compression;
use teleop_host::input::{InputEvent, InputReading, KeyAction};
use teleop_host::recording::{
    CHANNELS, Fault, LogLevel, LoopTiming, Recorder, RecorderOptions, SceneEntity, SceneUpdate,
    Stream, Time, read_recording, read_recording_bytes, topic,
};

const T0: u64 = 1_000_000_000_000;
const MS: u64 = 1_000_000;

fn write_session(rec: &mut Recorder, steps: u64) {
    let model = RobotModel::paper();
    for k in 0..steps {
        let t = T0 + k * 2 * MS + 500_000; // 400 Hz
        let mut q = JointVector::zeros();
        q[6] = k as f64 * 1e-5;
        rec.record_input(
            t,
            &InputReading {
                axes: [0.1, 0.0, 0.0, 0.0, 0.0, 0.0],
                buttons: 1,
                t: k as f64,
                connected: true,
            },
        )
        .expect("input");
        rec.record_joints(t, Stream::Commanded, &q).expect("joints");
        rec.record_tip_pose(t, &fk_tip(&model, &q)).expect("tip");
        rec.record_loop_timing(
            t,
            &LoopTiming {
                timestamp: Time::from_ns(t),
                iteration: k,
                period_us: 2500.0,
                compute_us: 30.0,
                overruns: 0,
                dropped_records: 0,
            },
        )
        .expect("timing");
    }
}

#[test]
fn finished_file_reads_back_with_the_mcap_crate() {
    let dir = temp_dir("mcap");
    let path = dir.join("s.mcap");
    let mut rec = Recorder::create(&path, &RecorderOptions::default()).expect("create");
    write_session(&mut rec, 100);
    rec.record_input_event(T0, &InputEvent::KeyDown(KeyAction::Arm))
        .expect("event");
    rec.record_scene(
        T0,
        &SceneUpdate {
            deletions: vec![],
            entities: vec![SceneEntity::new(Time::from_ns(T0), "base", "bore")],
        },
    )
    .expect("scene");
    rec.record_fault(
        T0 + 5 * MS,
        &Fault {
            timestamp: Time::from_ns(T0),
            source: "link".into(),
            code: "TIMEOUT".into(),
            reason: "no heartbeat".into(),
            latched: true,
        },
    )
    .expect("fault");
    rec.finish().expect("finish");

    let bytes = std::fs::read(&path).expect("read");
    // Summary with statistics and every channel with its schema.
    let summary = mcap::Summary::read(&bytes)
        .expect("summary parses")
        .expect("summary present");
    let stats = summary.stats.as_ref().expect("stats");
    // 100 x (input + joints + tip + tf + timing) + event + scene + fault + log of the fault
    assert_eq!(stats.message_count, 100 * 5 + 4);
    assert_eq!(summary.channels.len(), CHANNELS.len());
    for c in summary.channels.values() {
        let s = c.schema.as_ref().expect("schema");
        assert_eq!(s.encoding, "jsonschema");
        assert_eq!(c.message_encoding, "json");
        let spec = CHANNELS
            .iter()
            .find(|x| x.topic == c.topic)
            .expect("known topic");
        assert_eq!(s.name, spec.schema_name);
        let schema: serde_json::Value = serde_json::from_slice(&s.data).expect("schema is JSON");
        assert_eq!(schema["type"], "object");
    }
    let tf = summary
        .channels
        .values()
        .find(|c| c.topic == topic::TF)
        .expect("tf");
    assert_eq!(
        tf.schema.as_ref().expect("schema").name,
        "foxglove.FrameTransform"
    );

    // Messages through the mcap crate's stream.
    let mut tf_msgs = 0;
    for m in mcap::MessageStream::new(&bytes).expect("stream") {
        let m = m.expect("message");
        if m.channel.topic == topic::TF {
            tf_msgs += 1;
            let v: serde_json::Value = serde_json::from_slice(&m.data).expect("json");
            assert_eq!(v["parent_frame_id"], "base");
            assert_eq!(v["child_frame_id"], "needle_tip");
            assert!(v["timestamp"]["sec"].is_u64() && v["timestamp"]["nsec"].is_u64());
            for k in ["x", "y", "z", "w"] {
                assert!(v["rotation"][k].is_f64(), "{v}");
            }
            assert!(v["translation"]["z"].as_f64().expect("z") > 0.2);
        }
    }
    assert_eq!(tf_msgs, 100);

    // The crate's reader.
    let data = read_recording(&path).expect("read");
    assert_eq!(data.truncated, None);
    assert_eq!(data.messages(topic::INPUT_READING).len(), 100);
    let q6 = data.messages(topic::JOINTS_COMMANDED)[3].1["q"][6]
        .as_f64()
        .expect("q7");
    assert!((q6 - 3e-5).abs() < 1e-15);
    let logs = data.messages(topic::LOG);
    assert_eq!(logs.len(), 1);
    assert_eq!(logs[0].1["level"], LogLevel::Error as u8);
    assert_eq!(data.messages(topic::INPUT_EVENT)[0].1["action"], "arm");
    let tip = &data.channels[topic::TIP_POSE];
    assert_eq!(tip.schema_name, "foxglove.PoseInFrame");
    assert_eq!(tip.message_encoding, "json");
    assert_eq!(tip.messages[0].1["frame_id"], "base");
    let scene = &data.messages(topic::SCENE)[0].1;
    assert!(scene["entities"][0]["cylinders"].is_array());
    // Log times are what the caller gave.
    assert_eq!(
        data.messages(topic::LOOP_TIMING)[1].0,
        T0 + 2 * MS + 500_000
    );
}

#[test]
fn unfinished_file_loses_at_most_the_flush_period() {
    for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
        let dir = temp_dir("crash");
        let path = dir.join("killed.mcap");
        let opts = RecorderOptions {
            flush_period_s: 0.5,
            compression,
        };
        let mut rec = Recorder::create(&path, &opts).expect("create");
        // 3 s of 400 Hz data; the last message has log time ~ T0 + 3 s.
        let steps = 1200;
        write_session(&mut rec, steps);
        let last_t = T0 + (steps - 1) * 2 * MS + 500_000;
        // What a kill -9 now would leave on disk: no summary, no footer.
        let bytes = std::fs::read(&path).expect("read");
        assert!(
            mcap::Summary::read(&bytes)
                .map(|s| s.is_none())
                .unwrap_or(true),
            "no summary yet"
        );
        let data = read_recording_bytes(&bytes, "killed.mcap").expect("readable without summary");
        assert!(
            data.truncated.is_some(),
            "the reader notices the missing end"
        );
        let inputs = data.messages(topic::INPUT_READING);
        let newest = inputs.last().expect("some messages survived").0;
        assert!(
            last_t - newest <= 500 * MS + 2 * MS,
            "{compression:?}: lost {} ms",
            (last_t - newest) / MS
        );
        // Everything before the cut is there, in order, without gaps.
        for (k, (t, v)) in inputs.iter().enumerate() {
            assert_eq!(*t, T0 + k as u64 * 2 * MS + 500_000);
            assert_eq!(v["t"], k as f64);
        }
        // An explicit flush makes everything durable.
        rec.flush().expect("flush");
        let bytes = std::fs::read(&path).expect("read");
        let data = read_recording_bytes(&bytes, "killed.mcap").expect("read");
        assert_eq!(data.messages(topic::INPUT_READING).len(), steps as usize);
        drop(rec);
    }
}

#[test]
fn file_cut_anywhere_reads_a_prefix() {
    let dir = temp_dir("cut");
    let path = dir.join("cut.mcap");
    let mut rec = Recorder::create(
        &path,
        &RecorderOptions {
            flush_period_s: 0.05,
            compression: Compression::Zstd,
        },
    )
    .expect("create");
    write_session(&mut rec, 400);
    rec.finish().expect("finish");
    let bytes = std::fs::read(&path).expect("read");
    let mut prev = 0;
    for cut in (0..bytes.len()).step_by(bytes.len() / 97 + 1) {
        match read_recording_bytes(&bytes[..cut], "cut") {
            Ok(d) => {
                let n = d.messages(topic::INPUT_READING).len();
                assert!(n >= prev, "more bytes never mean fewer messages");
                prev = n;
            }
            Err(e) => assert!(
                cut < 8,
                "only a file without its magic is refused: {cut}: {e}"
            ),
        }
    }
    assert!(prev > 0);
    let e = read_recording_bytes(b"not an mcap file at all", "junk").expect_err("junk");
    assert!(
        e.to_string().contains("junk: not a readable MCAP file"),
        "{e}"
    );
}

#[test]
fn unknown_topic_is_an_error() {
    let dir = temp_dir("topic");
    let mut rec =
        Recorder::create(&dir.join("t.mcap"), &RecorderOptions::default()).expect("create");
    let e = rec
        .write_json("/nope", T0, &serde_json::json!({}))
        .expect_err("unknown");
    assert!(e.to_string().contains("/nope"));
}

/// A recorder without a file (a live view of a session that does not record) streams
/// each message on the recording's channel, as the recording would hold it.
#[test]
fn a_recorder_without_a_file_streams_every_message_live() {
    use std::time::{Duration, Instant};
    use tungstenite::Message as Ws;
    use tungstenite::client::IntoClientRequest;
    let server = std::sync::Arc::new(
        live::LiveServer::start(
            "127.0.0.1:0",
            teleop_host::recording::live_channels(),
            live::LiveOptions::default(),
        )
        .expect("live view"),
    );
    let mut rec = Recorder::live_only(Some(server.clone()));
    assert!(rec.path().is_none());
    let addr = server.local_addr();
    let mut req = format!("ws://{addr}/")
        .into_client_request()
        .expect("request");
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.websocket.v1".parse().expect("header"),
    );
    let stream = std::net::TcpStream::connect(addr).expect("connect");
    let (mut ws, _) = tungstenite::client::client(req, stream).expect("handshake");
    let mut advertised = None;
    while advertised.is_none() {
        if let Ws::Text(t) = ws.read().expect("read") {
            let v: serde_json::Value = serde_json::from_str(t.as_str()).expect("json");
            if v["op"] == "advertise" {
                advertised = Some(v);
            }
        }
    }
    let advertised = advertised.expect("advertised");
    let ids: Vec<u64> = advertised["channels"]
        .as_array()
        .expect("channels")
        .iter()
        .map(|c| c["id"].as_u64().expect("id"))
        .collect();
    assert_eq!(ids.len(), CHANNELS.len());
    let subs: Vec<serde_json::Value> = ids
        .iter()
        .map(|id| serde_json::json!({"id": id, "channelId": id}))
        .collect();
    ws.send(Ws::text(
        serde_json::json!({"op": "subscribe", "subscriptions": subs}).to_string(),
    ))
    .expect("subscribe");
    ws.get_mut()
        .set_read_timeout(Some(Duration::from_millis(50)))
        .expect("timeout");
    let mut q = JointVector::zeros();
    q[2] = 0.125;
    let until = Instant::now() + Duration::from_secs(20);
    let (channel, log_time, json) = loop {
        assert!(Instant::now() < until, "nothing streamed");
        rec.record_joints(T0, Stream::Commanded, &q)
            .expect("joints");
        if let Ok(Ws::Binary(b)) = ws.read() {
            assert_eq!(b[0], 1, "message data");
            let sub = u32::from_le_bytes(b[1..5].try_into().expect("id"));
            let t = u64::from_le_bytes(b[5..13].try_into().expect("time"));
            let v: serde_json::Value = serde_json::from_slice(&b[13..]).expect("json");
            break (sub as u64, t, v);
        }
    };
    let index = CHANNELS
        .iter()
        .position(|c| c.topic == topic::JOINTS_COMMANDED)
        .expect("channel");
    assert_eq!(advertised["channels"][index]["id"].as_u64(), Some(channel));
    assert_eq!(
        advertised["channels"][index]["topic"],
        topic::JOINTS_COMMANDED
    );
    assert_eq!(log_time, T0);
    assert_eq!(json["q"][2], 0.125);
    assert_eq!(json["timestamp"]["sec"], T0 / 1_000_000_000);
    assert!(rec.counts()[topic::JOINTS_COMMANDED] >= 1);
    assert_eq!(rec.finish().expect("finish"), None, "no file");
}
