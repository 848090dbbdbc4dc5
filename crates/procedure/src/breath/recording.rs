//! A run's breath as an MCAP file for Foxglove.

use super::{BreathEvent, BreathingRecord};

/// The recording's channels: topic, schema name, JSON schema, description.
const RECORDING: [(&str, &str, &str, &str); 4] = [
    (
        "/breathing/surrogate",
        "ctbot.BreathSurrogate",
        r#"{"type":"object","properties":{"t":{"type":"number"},"surrogate":{"type":"number"},"filtered":{"type":"number"},"internal":{"type":"number"}}}"#,
        "the surrogate as read, the estimator's filtered value, the lung's (truth)",
    ),
    (
        "/breathing/gate",
        "ctbot.BreathGate",
        r#"{"type":"object","properties":{"t":{"type":"number"},"open":{"type":"integer"}}}"#,
        "the gate: 1 open (end-expiration of a regular breath), 0 closed",
    ),
    (
        "/breathing/target",
        "ctbot.BreathTarget",
        r#"{"type":"object","properties":{"t":{"type":"number"},"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"force_n":{"type":"number"}}}"#,
        "the target's world position (LPS mm, truth) and the lung's lateral force on the needle (N)",
    ),
    (
        "/breathing/events",
        "ctbot.BreathEvent",
        r#"{"type":"object","properties":{"t":{"type":"number"},"kind":{"type":"string"},"detail":{"type":"string"}}}"#,
        "the operator's events: insert held and resumed, breath-holds, the compliant hold",
    ),
];

/// Writes a run's breath as an MCAP file for Foxglove (JSON messages on
/// the channels `/breathing/surrogate`, `/breathing/gate`, `/breathing/target` and
/// `/breathing/events`, log time = the modelled time).
pub fn write_recording(r: &BreathingRecord, path: &std::path::Path) -> Result<(), String> {
    let err = |e: mcap::McapError| format!("{}: {e}", path.display());
    let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut w = mcap::WriteOptions::new()
        .profile("")
        .library("ctbot procedure")
        .create(std::io::BufWriter::new(file))
        .map_err(err)?;
    let mut ids = Vec::new();
    for (topic, name, schema, description) in RECORDING {
        let sid = w
            .add_schema(name, "jsonschema", schema.as_bytes())
            .map_err(err)?;
        let meta = std::collections::BTreeMap::from([(
            "description".to_string(),
            description.to_string(),
        )]);
        ids.push(w.add_channel(sid, topic, "json", &meta).map_err(err)?);
    }
    let mut seq = 0u32;
    let mut put = |w: &mut mcap::Writer<_>, ch: u16, t: f64, v: serde_json::Value| {
        seq += 1;
        let ns = (t.max(0.0) * 1e9) as u64;
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: seq,
            log_time: ns,
            publish_time: ns,
        };
        w.write_to_known_channel(&header, v.to_string().as_bytes())
            .map_err(err)
    };
    let event = |e: &BreathEvent| serde_json::json!({"t": e.t, "kind": e.kind, "detail": e.detail});
    // Messages in time order: the samples, with each event at its time.
    let mut events = r.events.iter().peekable();
    for s in &r.samples {
        while let Some(e) = events.next_if(|e| e.t <= s.t) {
            put(&mut w, ids[3], e.t, event(e))?;
        }
        put(
            &mut w,
            ids[0],
            s.t,
            serde_json::json!({"t": s.t, "surrogate": s.surrogate, "filtered": s.filtered, "internal": s.internal}),
        )?;
        put(
            &mut w,
            ids[1],
            s.t,
            serde_json::json!({"t": s.t, "open": u8::from(s.open)}),
        )?;
        let [x, y, z] = s.target_lps_mm;
        put(
            &mut w,
            ids[2],
            s.t,
            serde_json::json!({"t": s.t, "x": x, "y": y, "z": z, "force_n": s.force_n}),
        )?;
    }
    for e in events {
        put(&mut w, ids[3], e.t, event(e))?;
    }
    w.finish().map_err(err)?;
    Ok(())
}
