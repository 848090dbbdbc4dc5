//! Reading a recording back (a linear scan that survives a missing summary) and decoding
//! a channel's messages as their type.

use super::RecordError;
use crate::schema::Message;
use serde::de::DeserializeOwned;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

/// One channel's messages.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Schema name.
    pub schema_name: String,
    /// Schema encoding (`jsonschema`).
    pub schema_encoding: String,
    /// Message encoding (`json`).
    pub message_encoding: String,
    /// `(log_time_ns, message)` in file order.
    pub messages: Vec<(u64, Value)>,
}

/// A recording read back.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct RecordingData {
    /// Per topic.
    pub channels: BTreeMap<String, Series>,
    /// `Some(reason)` when the file ended early (killed writer, no summary): everything up
    /// to the last complete chunk was read.
    pub truncated: Option<String>,
}

impl RecordingData {
    /// The messages of `topic` decoded as `T` (e.g. `decode::<SessionInfo>(topic::SESSION)`);
    /// a channel whose schema is not `T`'s is refused. An absent topic gives no messages.
    pub fn decode<T: Message + DeserializeOwned>(
        &self,
        topic: &str,
    ) -> Result<Vec<(u64, T)>, RecordError> {
        let Some(series) = self.channels.get(topic) else {
            return Ok(Vec::new());
        };
        if series.schema_name != T::SCHEMA_NAME {
            return Err(RecordError::Decode {
                topic: topic.into(),
                index: 0,
                message: format!(
                    "the channel's schema is {}, not {}",
                    series.schema_name,
                    T::SCHEMA_NAME
                ),
            });
        }
        series
            .messages
            .iter()
            .enumerate()
            .map(|(index, (t, v))| {
                T::deserialize(v)
                    .map(|m| (*t, m))
                    .map_err(|e| RecordError::Decode {
                        topic: topic.into(),
                        index,
                        message: e.to_string(),
                    })
            })
            .collect()
    }

    /// Messages of a topic (empty if absent).
    pub fn messages(&self, topic: &str) -> &[(u64, Value)] {
        self.channels
            .get(topic)
            .map(|s| s.messages.as_slice())
            .unwrap_or(&[])
    }
}

/// Reads a recording from bytes by a linear scan (no summary needed).
pub fn read_recording_bytes(bytes: &[u8], origin: &str) -> Result<RecordingData, RecordError> {
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(RecordError::NotMcap {
            path: origin.into(),
            message: "the file does not start with the MCAP magic".into(),
        });
    }
    let stream = mcap::MessageStream::new(bytes).map_err(|e| RecordError::NotMcap {
        path: origin.into(),
        message: e.to_string(),
    })?;
    let mut data = RecordingData::default();
    let mut any = false;
    for m in stream {
        match m {
            Ok(msg) => {
                any = true;
                let value: Value =
                    serde_json::from_slice(&msg.data).map_err(|e| RecordError::NotMcap {
                        path: origin.into(),
                        message: format!("message on {} is not JSON: {e}", msg.channel.topic),
                    })?;
                let series = data
                    .channels
                    .entry(msg.channel.topic.clone())
                    .or_insert_with(|| Series {
                        schema_name: msg
                            .channel
                            .schema
                            .as_ref()
                            .map(|s| s.name.clone())
                            .unwrap_or_default(),
                        schema_encoding: msg
                            .channel
                            .schema
                            .as_ref()
                            .map(|s| s.encoding.clone())
                            .unwrap_or_default(),
                        message_encoding: msg.channel.message_encoding.clone(),
                        messages: Vec::new(),
                    });
                series.messages.push((msg.log_time, value));
            }
            Err(e) => {
                data.truncated = Some(if any {
                    e.to_string()
                } else {
                    format!("{e} (before the first message)")
                });
                break;
            }
        }
    }
    Ok(data)
}

/// Reads a recording file (finished or not).
pub fn read_recording(path: &Path) -> Result<RecordingData, RecordError> {
    let bytes = std::fs::read(path).map_err(|source| RecordError::Io {
        path: path.display().to_string(),
        source,
    })?;
    read_recording_bytes(&bytes, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::messages::{Fault, JointState, SessionInfo, Time};
    use crate::recording::topic;

    #[test]
    fn typed_decode_checks_the_schema() {
        let mut data = RecordingData::default();
        let msg = JointState {
            timestamp: Time::from_ns(5),
            q: vec![0.1; 7],
        };
        data.channels.insert(
            topic::JOINTS_COMMANDED.into(),
            Series {
                schema_name: "ctbot.JointState".into(),
                schema_encoding: "jsonschema".into(),
                message_encoding: "json".into(),
                messages: vec![(5, serde_json::to_value(&msg).expect("json"))],
            },
        );
        let got = data
            .decode::<JointState>(topic::JOINTS_COMMANDED)
            .expect("decodes");
        assert_eq!(got, vec![(5, msg)]);
        let e = data
            .decode::<SessionInfo>(topic::JOINTS_COMMANDED)
            .expect_err("wrong type");
        assert!(e.to_string().contains("not ctbot.SessionInfo"), "{e}");
        assert!(
            data.decode::<Fault>(topic::FAULTS)
                .expect("absent")
                .is_empty()
        );
    }
}
