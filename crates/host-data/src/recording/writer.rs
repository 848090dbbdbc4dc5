//! Writing a session recording: the [`Recorder`] (MCAP with chunked, periodically flushed
//! output) and its options.

use super::RecordError;
use super::channels::{CHANNELS, input_event_json, topic};
use super::messages::{
    CollisionDistances, CtRegistration, Fault, FoxPose, FrameTransform, JointState, Log, LogLevel,
    LoopTiming, MotorCounts, PoseInFrame, SceneUpdate, SessionInfo, Stream, TeleopCycle, Time,
};
use crate::config::Compression;
use crate::input::{InputEvent, InputReading};
use kinematics::{CountVector, JointVector, Pose};
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Recorder options.
#[derive(Clone, Debug, PartialEq)]
pub struct RecorderOptions {
    /// Flush at least this often in log time (s).
    pub flush_period_s: f64,
    /// Chunk compression.
    pub compression: Compression,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            flush_period_s: 0.5,
            compression: Compression::Zstd,
        }
    }
}

/// Writes a session recording, to an MCAP file, to a live Foxglove view, or both. Not
/// for the real-time thread itself: the loop hands snapshots to the thread that owns the
/// recorder.
pub struct Recorder {
    file: Option<McapFile>,
    sequence: u32,
    flush_period_ns: u64,
    last_flush_ns: Option<u64>,
    counts: BTreeMap<&'static str, u64>,
    live: Option<Arc<live::LiveServer>>,
}

/// The MCAP file of a recorder.
struct McapFile {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    channels: BTreeMap<&'static str, u16>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("path", &self.path())
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

fn mcap_err(path: &Path, source: mcap::McapError) -> RecordError {
    RecordError::Mcap {
        path: path.display().to_string(),
        source,
    }
}

impl Recorder {
    /// Creates `path` and registers every channel of [`CHANNELS`]; the schemas and channels
    /// are flushed to disk at once.
    pub fn create(path: &Path, opts: &RecorderOptions) -> Result<Self, RecordError> {
        let p = path.display().to_string();
        let mcap_err = |source| RecordError::Mcap {
            path: p.clone(),
            source,
        };
        let file = File::create(path).map_err(|source| RecordError::Io {
            path: p.clone(),
            source,
        })?;
        let compression = match opts.compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        };
        let mut writer = mcap::WriteOptions::new()
            .profile("")
            .library("ctbot teleop-host")
            .compression(compression)
            // Buffer each chunk in memory and write it whole: a killed process leaves only
            // complete chunks on disk.
            .disable_seeking(true)
            .chunk_size(Some(1024 * 1024))
            .create(BufWriter::new(file))
            .map_err(mcap_err)?;
        let mut channels = BTreeMap::new();
        for spec in CHANNELS {
            let schema = (spec.schema)();
            let schema_id = writer
                .add_schema(
                    spec.schema_name,
                    "jsonschema",
                    schema.to_string().as_bytes(),
                )
                .map_err(mcap_err)?;
            let mut meta = BTreeMap::new();
            meta.insert("description".to_string(), spec.description.to_string());
            let id = writer
                .add_channel(schema_id, spec.topic, "json", &meta)
                .map_err(mcap_err)?;
            channels.insert(spec.topic, id);
        }
        writer.flush().map_err(mcap_err)?;
        let mut r = Self::live_only(None);
        r.file = Some(McapFile {
            writer,
            path: path.to_path_buf(),
            channels,
        });
        r.flush_period_ns = (opts.flush_period_s.clamp(1e-3, 1.0) * 1e9) as u64;
        Ok(r)
    }

    /// A recorder without a file: every message goes to the live Foxglove view `server`
    /// (channels [`CHANNELS`] in order, [`super::live_channels`]), as a recording's
    /// would; with `None`, only the counts are kept.
    pub fn live_only(server: Option<Arc<live::LiveServer>>) -> Self {
        Self {
            file: None,
            sequence: 0,
            flush_period_ns: (RecorderOptions::default().flush_period_s * 1e9) as u64,
            last_flush_ns: None,
            counts: BTreeMap::new(),
            live: server,
        }
    }

    /// Also streams every message written from now on to a live Foxglove view, whose
    /// channels are [`CHANNELS`] in order ([`super::live_channels`]).
    pub fn set_live(&mut self, server: Option<Arc<live::LiveServer>>) {
        self.live = server;
    }

    /// The file being written, if any.
    pub fn path(&self) -> Option<&Path> {
        self.file.as_ref().map(|f| f.path.as_path())
    }

    /// Messages written per topic so far.
    pub fn counts(&self) -> &BTreeMap<&'static str, u64> {
        &self.counts
    }

    /// Writes one JSON message on `topic`; flushes when the flush period has elapsed.
    pub fn write_json(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        value: &Value,
    ) -> Result<(), RecordError> {
        let (index, name) = CHANNELS
            .iter()
            .enumerate()
            .find(|(_, c)| c.topic == topic)
            .map(|(i, c)| (i, c.topic))
            .ok_or_else(|| RecordError::UnknownTopic(topic.to_string()))?;
        let data = serde_json::to_vec(value).map_err(|e| RecordError::Encode {
            topic: topic.into(),
            message: e.to_string(),
        })?;
        self.sequence = self.sequence.wrapping_add(1);
        if let Some(f) = &mut self.file {
            let header = mcap::records::MessageHeader {
                channel_id: f.channels[name],
                sequence: self.sequence,
                log_time: log_time_ns,
                publish_time: log_time_ns,
            };
            f.writer
                .write_to_known_channel(&header, &data)
                .map_err(|e| mcap_err(&f.path, e))?;
        }
        *self.counts.entry(name).or_insert(0) += 1;
        if let Some(live) = &self.live {
            live.publish(index, log_time_ns, &data);
        }
        self.maybe_flush(log_time_ns)
    }

    /// Serialises `msg` and writes it on `topic`.
    pub fn write<T: Serialize>(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<(), RecordError> {
        let v = serde_json::to_value(msg).map_err(|e| RecordError::Encode {
            topic: topic.into(),
            message: e.to_string(),
        })?;
        self.write_json(topic, log_time_ns, &v)
    }

    /// Flushes if at least the flush period of log time passed since the last flush.
    pub fn maybe_flush(&mut self, now_ns: u64) -> Result<(), RecordError> {
        match self.last_flush_ns {
            None => {
                self.last_flush_ns = Some(now_ns);
                Ok(())
            }
            Some(t) if now_ns.saturating_sub(t) >= self.flush_period_ns => {
                self.last_flush_ns = Some(now_ns);
                self.flush()
            }
            Some(_) => Ok(()),
        }
    }

    /// Finishes the current chunk and flushes it to the file (if any).
    pub fn flush(&mut self) -> Result<(), RecordError> {
        match &mut self.file {
            Some(f) => f.writer.flush().map_err(|e| mcap_err(&f.path, e)),
            None => Ok(()),
        }
    }

    /// Records a device reading.
    pub fn record_input(&mut self, log_time_ns: u64, r: &InputReading) -> Result<(), RecordError> {
        self.write(topic::INPUT_READING, log_time_ns, r)
    }

    /// Records an input event.
    pub fn record_input_event(
        &mut self,
        log_time_ns: u64,
        ev: &InputEvent,
    ) -> Result<(), RecordError> {
        self.write_json(topic::INPUT_EVENT, log_time_ns, &input_event_json(ev))
    }

    fn pose_and_tf(
        &mut self,
        topic: &str,
        child: &str,
        log_time_ns: u64,
        pose: &Pose,
    ) -> Result<(), RecordError> {
        let p = FoxPose::from_pose(pose);
        let ts = Time::from_ns(log_time_ns);
        self.write(
            topic,
            log_time_ns,
            &PoseInFrame {
                timestamp: ts,
                frame_id: "base".into(),
                pose: p,
            },
        )?;
        self.write(
            topic::TF,
            log_time_ns,
            &FrameTransform {
                timestamp: ts,
                parent_frame_id: "base".into(),
                child_frame_id: child.into(),
                translation: p.position,
                rotation: p.orientation,
            },
        )
    }

    /// Records the frame-6 target (PoseInFrame and a `base -> frame6_target` transform).
    pub fn record_target_pose(&mut self, log_time_ns: u64, pose: &Pose) -> Result<(), RecordError> {
        self.pose_and_tf(topic::TARGET_POSE, "frame6_target", log_time_ns, pose)
    }

    /// Records the needle tip pose (PoseInFrame and a `base -> needle_tip` transform).
    pub fn record_tip_pose(&mut self, log_time_ns: u64, pose: &Pose) -> Result<(), RecordError> {
        self.pose_and_tf(topic::TIP_POSE, "needle_tip", log_time_ns, pose)
    }

    /// Records joint positions.
    pub fn record_joints(
        &mut self,
        log_time_ns: u64,
        stream: Stream,
        q: &JointVector,
    ) -> Result<(), RecordError> {
        let t = match stream {
            Stream::Commanded => topic::JOINTS_COMMANDED,
            Stream::Measured => topic::JOINTS_MEASURED,
        };
        self.write(
            t,
            log_time_ns,
            &JointState {
                timestamp: Time::from_ns(log_time_ns),
                q: q.iter().copied().collect(),
            },
        )
    }

    /// Records motor counts.
    pub fn record_motor_counts(
        &mut self,
        log_time_ns: u64,
        stream: Stream,
        c: &CountVector,
    ) -> Result<(), RecordError> {
        let t = match stream {
            Stream::Commanded => topic::MOTORS_COMMANDED,
            Stream::Measured => topic::MOTORS_MEASURED,
        };
        self.write(
            t,
            log_time_ns,
            &MotorCounts {
                timestamp: Time::from_ns(log_time_ns),
                counts: c.to_vec(),
            },
        )
    }

    /// Records collision distances.
    pub fn record_collision(
        &mut self,
        log_time_ns: u64,
        d: &CollisionDistances,
    ) -> Result<(), RecordError> {
        self.write(topic::COLLISION, log_time_ns, d)
    }

    /// Records a fault (and the same as an error line on `/log`).
    pub fn record_fault(&mut self, log_time_ns: u64, f: &Fault) -> Result<(), RecordError> {
        self.write(topic::FAULTS, log_time_ns, f)?;
        self.record_log(
            log_time_ns,
            LogLevel::Error,
            &f.source,
            &format!("fault {}: {}", f.code, f.reason),
        )
    }

    /// Records a board status message (any JSON object).
    pub fn record_board_status<T: Serialize>(
        &mut self,
        log_time_ns: u64,
        status: &T,
    ) -> Result<(), RecordError> {
        self.write(topic::BOARD_STATUS, log_time_ns, status)
    }

    /// Records loop timing.
    pub fn record_loop_timing(
        &mut self,
        log_time_ns: u64,
        t: &LoopTiming,
    ) -> Result<(), RecordError> {
        self.write(topic::LOOP_TIMING, log_time_ns, t)
    }

    /// Records scene geometry.
    pub fn record_scene(&mut self, log_time_ns: u64, s: &SceneUpdate) -> Result<(), RecordError> {
        self.write(topic::SCENE, log_time_ns, s)
    }

    /// Records one loop cycle on `/teleop/cycle`.
    pub fn record_cycle(&mut self, log_time_ns: u64, c: &TeleopCycle) -> Result<(), RecordError> {
        self.write(topic::TELEOP_CYCLE, log_time_ns, c)
    }

    /// Records the session metadata on `/session/info`.
    pub fn record_session(&mut self, log_time_ns: u64, s: &SessionInfo) -> Result<(), RecordError> {
        self.write(topic::SESSION, log_time_ns, s)
    }

    /// Records the CT scan's placement on `/ct/registration`.
    pub fn record_ct_registration(
        &mut self,
        log_time_ns: u64,
        r: &CtRegistration,
    ) -> Result<(), RecordError> {
        self.write(topic::CT_REGISTRATION, log_time_ns, r)
    }

    /// Records a log line on `/log`.
    pub fn record_log(
        &mut self,
        log_time_ns: u64,
        level: LogLevel,
        name: &str,
        message: &str,
    ) -> Result<(), RecordError> {
        self.write(
            topic::LOG,
            log_time_ns,
            &Log {
                timestamp: Time::from_ns(log_time_ns),
                level: level as u8,
                message: message.into(),
                name: name.into(),
                file: String::new(),
                line: 0,
            },
        )
    }

    /// Writes the summary and closes the file; returns its path (`None` without a file).
    pub fn finish(self) -> Result<Option<PathBuf>, RecordError> {
        let Some(McapFile {
            mut writer, path, ..
        }) = self.file
        else {
            return Ok(None);
        };
        writer.finish().map_err(|e| mcap_err(&path, e))?;
        let buf = writer.into_inner();
        let file = buf.into_inner().map_err(|e| RecordError::Io {
            path: path.display().to_string(),
            source: e.into_error(),
        })?;
        file.sync_all().map_err(|source| RecordError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Ok(Some(path))
    }
}
