//! The storage service class provider: accept, negotiate, store, hand on at release.

use crate::{
    CT_IMAGE_STORAGE, ENHANCED_CT_IMAGE_STORAGE, MAX_ASSOCIATIONS, NodeError, STORAGE_CLASSES,
    TRANSFER_SYNTAXES, VERIFICATION, check_ae_title, status, trim_value, valid_uid,
};
use dicom_core::{DataElement, VR, dicom_value};
use dicom_dictionary_std::tags;
use dicom_encoding::TransferSyntaxIndex;
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
use dicom_transfer_syntax_registry::TransferSyntaxRegistry;
use dicom_ul::association::server::AccessControl;
use dicom_ul::association::{ServerAssociation, ServerAssociationOptions};
use dicom_ul::pdu::{AssociationRJServiceUserReason, PDataValue, PDataValueType, UserIdentity};
use dicom_ul::{Pdu, association::Association};
use std::collections::BTreeMap;
use std::io::Write as _;
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The largest instance the node takes (bytes of the encoded data set); a larger one
/// gets [`status::OUT_OF_RESOURCES`].
pub const MAX_INSTANCE_BYTES: usize = 512 << 20;

/// How the node is set up.
#[derive(Clone, Debug)]
pub struct NodeConfig {
    /// The node's AE title; an association calling another title is rejected.
    pub ae_title: String,
    /// Calling AE titles allowed to associate; empty: any.
    pub allowed_calling: Vec<String>,
    /// Where series are written (`<out>/<SeriesInstanceUID>/<SOPInstanceUID>.dcm`).
    pub out_dir: PathBuf,
    /// The largest PDU the node receives (bytes).
    pub max_pdu_length: u32,
    /// How long a silent peer is waited for before its association is dropped.
    pub timeout: Duration,
}

impl NodeConfig {
    /// A node called `ae_title` writing under `out_dir`, open to any calling title.
    pub fn new(ae_title: &str, out_dir: &Path) -> Self {
        Self {
            ae_title: ae_title.to_string(),
            allowed_calling: Vec::new(),
            out_dir: out_dir.to_path_buf(),
            max_pdu_length: 65_536,
            timeout: Duration::from_secs(30),
        }
    }

    /// Checks the titles, and creates the output folder (owner-only).
    pub fn validate(&self) -> Result<(), NodeError> {
        check_ae_title(&self.ae_title)?;
        for t in &self.allowed_calling {
            check_ae_title(t)?;
        }
        if !(4096..=16 << 20).contains(&self.max_pdu_length) {
            return Err(NodeError::Config(format!(
                "max PDU length {} outside 4096..=16777216",
                self.max_pdu_length
            )));
        }
        private_dir(&self.out_dir)
    }
}

/// A series the node received, handed on when its association was released.
#[derive(Clone, Debug, PartialEq)]
pub struct StoredSeries {
    /// SeriesInstanceUID.
    pub series_uid: String,
    /// The folder holding its instances.
    pub dir: PathBuf,
    /// Instances stored in this association.
    pub instances: usize,
    /// The sender's AE title.
    pub calling_ae: String,
}

/// What the node reports.
#[derive(Clone, Debug, PartialEq)]
pub enum NodeEvent {
    /// A series is complete (its association was released).
    Series(StoredSeries),
    /// An association was refused or failed in negotiation.
    Rejected {
        /// The peer's address.
        peer: String,
        /// Why.
        reason: String,
    },
    /// An instance got a failure status; nothing was written for it.
    InstanceFailed {
        /// The peer's AE title.
        peer: String,
        /// The instance (as the command named it).
        sop_instance: String,
        /// The status sent.
        status: u16,
        /// Why.
        reason: String,
    },
    /// An association ended without a release (abort, broken connection, timeout); the
    /// instances it stored stay on disk but no series is handed on.
    Aborted {
        /// The peer's AE title.
        peer: String,
        /// Instances it had stored.
        stored: usize,
        /// What happened.
        reason: String,
    },
}

/// A bound, not yet running node.
pub struct StorageNode {
    listener: TcpListener,
    config: Arc<NodeConfig>,
}

/// A running node: its events, its address, and its stop.
pub struct NodeHandle {
    /// The node's events, in order.
    pub events: Receiver<NodeEvent>,
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Display for NodeEvent {
    /// One line for people: `series <UID> from <AE>: <n> instance(s) in <dir>`, or what
    /// was refused and why.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NodeEvent::Series(s) => write!(
                f,
                "series {} from {}: {} instance(s) in {}",
                s.series_uid,
                s.calling_ae,
                s.instances,
                s.dir.display()
            ),
            NodeEvent::Rejected { peer, reason } => write!(f, "refused {peer}: {reason}"),
            NodeEvent::InstanceFailed {
                peer,
                sop_instance,
                status,
                reason,
            } => write!(
                f,
                "{peer}: instance {sop_instance} refused (status {status:#06x}): {reason}"
            ),
            NodeEvent::Aborted {
                peer,
                stored,
                reason,
            } => write!(
                f,
                "{peer}: association ended without release after {stored} instance(s): {reason}"
            ),
        }
    }
}

impl StorageNode {
    /// Validates `config` and binds `addr` (port 0: any free port).
    pub fn bind(addr: impl ToSocketAddrs, config: NodeConfig) -> Result<Self, NodeError> {
        config.validate()?;
        let listener = TcpListener::bind(addr).map_err(|source| NodeError::Io {
            what: "binding the DICOM port".into(),
            source,
        })?;
        Ok(Self {
            listener,
            config: Arc::new(config),
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .unwrap_or_else(|_| SocketAddr::from(([127, 0, 0, 1], 0)))
    }

    /// Runs the node on its own thread.
    pub fn spawn(self) -> NodeHandle {
        let (tx, events) = channel();
        let stop = Arc::new(AtomicBool::new(false));
        let addr = self.local_addr();
        let s = stop.clone();
        let thread = std::thread::Builder::new()
            .name("dicom-node".into())
            .spawn(move || accept_loop(self.listener, self.config, tx, s))
            .ok();
        NodeHandle {
            events,
            addr,
            stop,
            thread,
        }
    }
}

impl NodeHandle {
    /// The node's address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The next completed series within `timeout`, passing over other events (which are
    /// returned in the second element, in order).
    pub fn next_series(&self, timeout: Duration) -> (Option<StoredSeries>, Vec<NodeEvent>) {
        let end = Instant::now() + timeout;
        let mut other = Vec::new();
        loop {
            let left = end.saturating_duration_since(Instant::now());
            match self.events.recv_timeout(left) {
                Ok(NodeEvent::Series(s)) => return (Some(s), other),
                Ok(e) => other.push(e),
                Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {
                    return (None, other);
                }
            }
        }
    }

    /// Stops accepting and waits for the accept thread (associations in progress finish
    /// on their own threads).
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        // Wake the blocking accept.
        let _ = TcpStream::connect_timeout(&self.addr, Duration::from_millis(200));
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for NodeHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn accept_loop(
    listener: TcpListener,
    config: Arc<NodeConfig>,
    tx: Sender<NodeEvent>,
    stop: Arc<AtomicBool>,
) {
    let active = Arc::new(AtomicUsize::new(0));
    for stream in listener.incoming() {
        if stop.load(Ordering::SeqCst) {
            break;
        }
        let Ok(stream) = stream else { continue };
        while active.load(Ordering::SeqCst) >= MAX_ASSOCIATIONS {
            std::thread::sleep(Duration::from_millis(5));
        }
        active.fetch_add(1, Ordering::SeqCst);
        let (cfg, tx, act) = (config.clone(), tx.clone(), active.clone());
        let spawned = std::thread::Builder::new()
            .name("dicom-assoc".into())
            .spawn(move || {
                serve_association(stream, &cfg, &tx);
                act.fetch_sub(1, Ordering::SeqCst);
            });
        if spawned.is_err() {
            active.fetch_sub(1, Ordering::SeqCst);
        }
    }
}

/// The node's access rule: the called title must be the node's, the calling title in the
/// allow-list when there is one.
struct Access {
    allowed: Vec<String>,
    /// The titles of a refused request, for the event.
    refused: Arc<std::sync::Mutex<Option<String>>>,
}

impl Access {
    fn refuse(&self, what: String) {
        if let Ok(mut r) = self.refused.lock() {
            *r = Some(what);
        }
    }
}

impl AccessControl for Access {
    fn check_access(
        &self,
        this_ae_title: &str,
        calling_ae_title: &str,
        called_ae_title: &str,
        _user: Option<&UserIdentity>,
    ) -> Result<(), AssociationRJServiceUserReason> {
        if called_ae_title.trim() != this_ae_title.trim() {
            self.refuse(format!("called AE title {:?}", called_ae_title.trim()));
            return Err(AssociationRJServiceUserReason::CalledAETitleNotRecognized);
        }
        if !self.allowed.is_empty()
            && !self
                .allowed
                .iter()
                .any(|a| a.trim() == calling_ae_title.trim())
        {
            self.refuse(format!(
                "calling AE title {:?} not allowed",
                calling_ae_title.trim()
            ));
            return Err(AssociationRJServiceUserReason::CallingAETitleNotRecognized);
        }
        Ok(())
    }
}

/// A C-STORE request waiting for its data set.
struct StoreRq {
    message_id: u16,
    sop_class: String,
    sop_instance: String,
}

/// One association's state.
struct Session<'a> {
    cfg: &'a NodeConfig,
    tx: &'a Sender<NodeEvent>,
    peer: String,
    command: Vec<u8>,
    data: Vec<u8>,
    overflow: bool,
    pending: Option<StoreRq>,
    stored: BTreeMap<String, usize>,
}

fn serve_association(stream: TcpStream, cfg: &NodeConfig, tx: &Sender<NodeEvent>) {
    let addr = stream
        .peer_addr()
        .map(|a| a.to_string())
        .unwrap_or_else(|_| "?".into());
    let refused = Arc::new(std::sync::Mutex::new(None));
    let mut opts = ServerAssociationOptions::new()
        .ae_access_control(Access {
            allowed: cfg.allowed_calling.clone(),
            refused: refused.clone(),
        })
        .ae_title(cfg.ae_title.as_str())
        .max_pdu_length(cfg.max_pdu_length)
        .read_timeout(cfg.timeout)
        .write_timeout(cfg.timeout);
    for ts in TRANSFER_SYNTAXES {
        opts = opts.with_transfer_syntax(ts);
    }
    for a in [VERIFICATION, CT_IMAGE_STORAGE, ENHANCED_CT_IMAGE_STORAGE] {
        opts = opts.with_abstract_syntax(a);
    }
    let mut assoc = match opts.establish(stream) {
        Ok(a) => a,
        Err(e) => {
            let who = refused.lock().ok().and_then(|r| r.clone());
            let _ = tx.send(NodeEvent::Rejected {
                peer: addr,
                reason: match who {
                    Some(w) => format!("{w}: {e}"),
                    None => e.to_string(),
                },
            });
            return;
        }
    };
    let mut s = Session {
        cfg,
        tx,
        peer: trim_value(assoc.peer_ae_title()).to_string(),
        command: Vec::new(),
        data: Vec::new(),
        overflow: false,
        pending: None,
        stored: BTreeMap::new(),
    };
    let end = loop {
        match assoc.receive() {
            Ok(Pdu::PData { data }) => {
                if let Err(e) = s.pdata(&mut assoc, data) {
                    break Err(e);
                }
            }
            Ok(Pdu::ReleaseRQ) => {
                let _ = assoc.send(&Pdu::ReleaseRP);
                break Ok(());
            }
            Ok(Pdu::AbortRQ { source }) => break Err(format!("aborted by {source:?}")),
            Ok(_) => {}
            Err(e) => break Err(e.to_string()),
        }
    };
    match end {
        Ok(()) => {
            for (uid, n) in std::mem::take(&mut s.stored) {
                let _ = tx.send(NodeEvent::Series(StoredSeries {
                    dir: cfg.out_dir.join(&uid),
                    series_uid: uid,
                    instances: n,
                    calling_ae: s.peer.clone(),
                }));
            }
        }
        Err(reason) => {
            let _ = tx.send(NodeEvent::Aborted {
                peer: s.peer.clone(),
                stored: s.stored.values().sum(),
                reason,
            });
        }
    }
}

type Assoc = ServerAssociation<TcpStream>;

impl Session<'_> {
    fn pdata(&mut self, assoc: &mut Assoc, values: Vec<PDataValue>) -> Result<(), String> {
        for v in values {
            match v.value_type {
                PDataValueType::Command => {
                    self.command.extend_from_slice(&v.data);
                    if v.is_last {
                        let bytes = std::mem::take(&mut self.command);
                        self.on_command(assoc, v.presentation_context_id, &bytes)?;
                    }
                }
                PDataValueType::Data => {
                    if self.data.len() + v.data.len() > MAX_INSTANCE_BYTES {
                        self.overflow = true;
                        self.data.clear();
                    } else if !self.overflow {
                        self.data.extend_from_slice(&v.data);
                    }
                    if v.is_last {
                        let bytes = std::mem::take(&mut self.data);
                        let overflow = std::mem::replace(&mut self.overflow, false);
                        self.on_data(assoc, v.presentation_context_id, &bytes, overflow)?;
                    }
                }
            }
        }
        Ok(())
    }

    fn on_command(&mut self, assoc: &mut Assoc, pc: u8, bytes: &[u8]) -> Result<(), String> {
        let ts = dicom_transfer_syntax_registry::entries::IMPLICIT_VR_LITTLE_ENDIAN.erased();
        let cmd = InMemDicomObject::read_dataset_with_ts(bytes, &ts)
            .map_err(|e| format!("unreadable command: {e}"))?;
        let field = cmd
            .element(tags::COMMAND_FIELD)
            .ok()
            .and_then(|e| e.uint16().ok())
            .ok_or("command without a command field")?;
        let message_id = cmd
            .element(tags::MESSAGE_ID)
            .ok()
            .and_then(|e| e.uint16().ok())
            .unwrap_or(0);
        let text = |tag| {
            cmd.element(tag)
                .ok()
                .and_then(|e| e.to_str().ok())
                .map(|s| trim_value(&s).to_string())
                .unwrap_or_default()
        };
        match field {
            0x0030 => send_command(
                assoc,
                pc,
                response(0x8030, message_id, VERIFICATION, None, 0),
            ),
            0x0001 => {
                self.pending = Some(StoreRq {
                    message_id,
                    sop_class: text(tags::AFFECTED_SOP_CLASS_UID),
                    sop_instance: text(tags::AFFECTED_SOP_INSTANCE_UID),
                });
                Ok(())
            }
            other => Err(format!("unsupported command 0x{other:04X}")),
        }
    }

    fn on_data(
        &mut self,
        assoc: &mut Assoc,
        pc: u8,
        bytes: &[u8],
        overflow: bool,
    ) -> Result<(), String> {
        let Some(rq) = self.pending.take() else {
            return Err("a data set without a C-STORE request".into());
        };
        let outcome = if overflow {
            Err((
                status::OUT_OF_RESOURCES,
                format!("larger than {MAX_INSTANCE_BYTES} bytes"),
            ))
        } else {
            let ctx = assoc
                .presentation_contexts()
                .iter()
                .find(|c| c.id == pc)
                .map(|c| {
                    (
                        trim_value(&c.abstract_syntax).to_string(),
                        trim_value(&c.transfer_syntax).to_string(),
                    )
                });
            match ctx {
                Some((abs, ts)) => self.store(&rq, &abs, &ts, bytes),
                None => Err((
                    status::CANNOT_UNDERSTAND,
                    format!("unknown presentation context {pc}"),
                )),
            }
        };
        let code = match outcome {
            Ok(series) => {
                *self.stored.entry(series).or_default() += 1;
                status::SUCCESS
            }
            Err((code, reason)) => {
                let _ = self.tx.send(NodeEvent::InstanceFailed {
                    peer: self.peer.clone(),
                    sop_instance: rq.sop_instance.clone(),
                    status: code,
                    reason,
                });
                code
            }
        };
        send_command(
            assoc,
            pc,
            response(
                0x8001,
                rq.message_id,
                &rq.sop_class,
                Some(&rq.sop_instance),
                code,
            ),
        )
    }

    /// Parses, checks and writes one instance; returns its series.
    fn store(
        &self,
        rq: &StoreRq,
        abs: &str,
        ts_uid: &str,
        bytes: &[u8],
    ) -> Result<String, (u16, String)> {
        if !STORAGE_CLASSES.contains(&abs) || rq.sop_class != abs {
            return Err((
                status::SOP_CLASS_NOT_SUPPORTED,
                format!("SOP class {} on a {abs} context", rq.sop_class),
            ));
        }
        let ts = TransferSyntaxRegistry.get(ts_uid).ok_or((
            status::CANNOT_UNDERSTAND,
            format!("transfer syntax {ts_uid}"),
        ))?;
        let obj = InMemDicomObject::read_dataset_with_ts(bytes, ts).map_err(|e| {
            (
                status::CANNOT_UNDERSTAND,
                format!("data set does not parse: {e}"),
            )
        })?;
        let uid = |tag, name: &str| -> Result<String, (u16, String)> {
            let v = obj
                .element(tag)
                .ok()
                .and_then(|e| e.to_str().ok())
                .map(|s| trim_value(&s).to_string())
                .ok_or((status::DATASET_MISMATCH, format!("no {name}")))?;
            if valid_uid(&v) {
                Ok(v)
            } else {
                Err((
                    status::DATASET_MISMATCH,
                    format!("{name} {v:?} is not a valid UID"),
                ))
            }
        };
        let class = uid(tags::SOP_CLASS_UID, "SOPClassUID")?;
        let instance = uid(tags::SOP_INSTANCE_UID, "SOPInstanceUID")?;
        let series = uid(tags::SERIES_INSTANCE_UID, "SeriesInstanceUID")?;
        if class != rq.sop_class || instance != rq.sop_instance {
            return Err((
                status::DATASET_MISMATCH,
                format!(
                    "data set {class}/{instance} does not match the request {}/{}",
                    rq.sop_class, rq.sop_instance
                ),
            ));
        }
        if obj.element(tags::PIXEL_DATA).is_err() {
            return Err((status::DATASET_MISMATCH, "no pixel data".into()));
        }
        let meta = FileMetaTableBuilder::new()
            .media_storage_sop_class_uid(class.as_str())
            .media_storage_sop_instance_uid(instance.as_str())
            .transfer_syntax(ts_uid)
            .build()
            .map_err(|e| (status::CANNOT_UNDERSTAND, format!("file meta: {e}")))?;
        let file = obj.with_exact_meta(meta);
        let dir = self.cfg.out_dir.join(&series);
        private_dir(&dir).map_err(|e| (status::OUT_OF_RESOURCES, e.to_string()))?;
        let path = dir.join(format!("{instance}.dcm"));
        let tmp = dir.join(format!(".{instance}.part"));
        let write = || -> Result<(), String> {
            let f = private_file(&tmp).map_err(|e| e.to_string())?;
            let mut w = std::io::BufWriter::new(f);
            file.write_all(&mut w).map_err(|e| e.to_string())?;
            w.flush().map_err(|e| e.to_string())?;
            std::fs::rename(&tmp, &path).map_err(|e| e.to_string())
        };
        write().map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            (
                status::OUT_OF_RESOURCES,
                format!("writing {}: {e}", path.display()),
            )
        })?;
        Ok(series)
    }
}

/// A C-ECHO-RSP (0x8030) or C-STORE-RSP (0x8001) command.
fn response(
    field: u16,
    message_id: u16,
    class: &str,
    instance: Option<&str>,
    code: u16,
) -> InMemDicomObject {
    let mut els = vec![
        DataElement::new(
            tags::AFFECTED_SOP_CLASS_UID,
            VR::UI,
            dicom_value!(Str, class),
        ),
        DataElement::new(tags::COMMAND_FIELD, VR::US, dicom_value!(U16, [field])),
        DataElement::new(
            tags::MESSAGE_ID_BEING_RESPONDED_TO,
            VR::US,
            dicom_value!(U16, [message_id]),
        ),
        DataElement::new(
            tags::COMMAND_DATA_SET_TYPE,
            VR::US,
            dicom_value!(U16, [0x0101]),
        ),
        DataElement::new(tags::STATUS, VR::US, dicom_value!(U16, [code])),
    ];
    if let Some(i) = instance {
        els.push(DataElement::new(
            tags::AFFECTED_SOP_INSTANCE_UID,
            VR::UI,
            dicom_value!(Str, i),
        ));
    }
    InMemDicomObject::command_from_element_iter(els)
}

fn send_command(assoc: &mut Assoc, pc: u8, cmd: InMemDicomObject) -> Result<(), String> {
    let ts = dicom_transfer_syntax_registry::entries::IMPLICIT_VR_LITTLE_ENDIAN.erased();
    let mut data = Vec::with_capacity(160);
    cmd.write_dataset_with_ts(&mut data, &ts)
        .map_err(|e| format!("encoding a response: {e}"))?;
    assoc
        .send(&Pdu::PData {
            data: vec![PDataValue {
                presentation_context_id: pc,
                value_type: PDataValueType::Command,
                is_last: true,
                data,
            }],
        })
        .map_err(|e| format!("sending a response: {e}"))
}

/// Creates `dir` (and parents) and makes it owner-only.
fn private_dir(dir: &Path) -> Result<(), NodeError> {
    let io = |source| NodeError::Io {
        what: format!("creating {}", dir.display()),
        source,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700)).map_err(io)?;
    }
    Ok(())
}

/// Creates `path` for writing, owner read/write only.
fn private_file(path: &Path) -> std::io::Result<std::fs::File> {
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(0o600);
    }
    o.open(path)
}
