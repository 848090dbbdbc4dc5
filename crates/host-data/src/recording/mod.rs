//! Session recording to MCAP, and reading recordings back.
//!
//! Every message is JSON (`message_encoding = "json"`) with a JSON Schema
//! (`schema_encoding = "jsonschema"`). Where a Foxglove well-known schema fits, the schema
//! is named after it (`foxglove.FrameTransform`, `foxglove.PoseInFrame`,
//! `foxglove.SceneUpdate`, `foxglove.Log`) and the JSON has its field names, so the file
//! opens meaningfully in Foxglove; the host's own channels use `ctbot.*` schemas. See
//! [`CHANNELS`] for the list.
//!
//! Crash safety: the writer buffers each chunk in memory and writes it whole (the mcap
//! writer's non-seeking mode), and the recorder finishes the current chunk and flushes the
//! file at least every `flush_period_s` of log time (and on [`Recorder::flush`]). A process
//! that is killed therefore leaves a file of complete chunks without a summary, which
//! [`read_recording_bytes`] (a linear scan) reads up to the last flushed chunk: at most
//! the last flush period is lost.
//!
//! Timestamps: `log_time_ns` is chosen by the caller (the loop uses nanoseconds since the
//! UNIX epoch so that Foxglove shows wall time); Foxglove `timestamp` fields are derived
//! from it.
//!
//! One file per concern: `channels` (topics, the channel list and the message types of
//! the host's own channels), `messages` (the Foxglove and `ctbot.*` message types),
//! `writer` (the [`Recorder`]) and `reader` (reading a recording back and typed
//! decoding); everything is re-exported here.

pub use crate::schema::{JsonSchema, Message};

mod channels;
mod messages;
mod reader;
mod writer;

pub use channels::*;
pub use messages::*;
pub use reader::*;
pub use writer::*;

/// Errors of the recorder and the reader.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// File could not be created, written or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// OS error.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP library refused.
    #[error("{path}: MCAP error: {source}")]
    Mcap {
        /// The file.
        path: String,
        /// MCAP error.
        #[source]
        source: mcap::McapError,
    },
    /// A topic that the recorder does not have.
    #[error("unknown topic {0:?}")]
    UnknownTopic(String),
    /// A message that does not serialise to JSON.
    #[error("cannot encode message for {topic}: {message}")]
    Encode {
        /// Topic.
        topic: String,
        /// serde_json error.
        message: String,
    },
    /// A message that does not decode as its channel's type.
    #[error("{topic}: message {index}: {message}")]
    Decode {
        /// Topic.
        topic: String,
        /// Index of the message in the channel.
        index: usize,
        /// What is wrong.
        message: String,
    },
    /// A file that is not MCAP at all.
    #[error("{path}: not a readable MCAP file: {message}")]
    NotMcap {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
}
