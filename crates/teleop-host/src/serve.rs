//! The servers a session can run besides its input: 3D Slicer over OpenIGTLink
//! (`--igtl`, [`crate::slicer`]) and the live Foxglove view (`--live`, the `live` crate),
//! and the streaming of a recording to the live view (`ctbot replay --live`).

use crate::error::AppError;
use crate::input::InputGuard;
use crate::recording::read_recording;
use crate::session::{self, SessionOptions, SessionReport};
use crate::slicer::{Planner, SlicerDriver, SlicerOptions};
use std::path::Path;
use std::sync::Arc;

/// The servers a session runs besides its input.
#[derive(Clone, Debug, Default)]
pub struct Serve {
    /// 3D Slicer over OpenIGTLink at this address (`--igtl`).
    pub igtl: Option<String>,
    /// A live Foxglove view at this address (`--live`): every message a recording has,
    /// whether or not the session writes one.
    pub live: Option<String>,
}

/// The session's DICOM storage node (`[dicom] enabled = true`): it runs, and its events
/// are printed on standard error, until this is dropped.
pub struct DicomNode {
    stop: Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    addr: std::net::SocketAddr,
}

impl DicomNode {
    /// The node's address.
    pub fn addr(&self) -> std::net::SocketAddr {
        self.addr
    }
}

impl Drop for DicomNode {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts the DICOM storage node of `[dicom]` when it is enabled, and prints its address.
pub fn start_dicom(cfg: &host_data::config::Dicom) -> Result<Option<DicomNode>, AppError> {
    if !cfg.enabled {
        return Ok(None);
    }
    let mut nc = dicom_node::NodeConfig::new(&cfg.ae_title, &cfg.directory);
    nc.allowed_calling = cfg.allowed_calling.clone();
    let node = dicom_node::StorageNode::bind(cfg.address.as_str(), nc)
        .map_err(|e| AppError::Serve(format!("DICOM node at {}: {e}", cfg.address)))?;
    let addr = node.local_addr();
    let h = node.spawn();
    eprintln!(
        "DICOM storage node {} on {addr}, writing under {}",
        cfg.ae_title,
        cfg.directory.display()
    );
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s = stop.clone();
    let thread = std::thread::Builder::new()
        .name("dicom-events".into())
        .spawn(move || {
            while !s.load(std::sync::atomic::Ordering::SeqCst) {
                match h.events.recv_timeout(std::time::Duration::from_millis(200)) {
                    Ok(e) => eprintln!("DICOM: {e}"),
                    Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                    Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
                }
            }
            h.stop();
        })
        .map_err(|e| AppError::Serve(format!("DICOM event thread: {e}")))?;
    Ok(Some(DicomNode {
        stop,
        thread: Some(thread),
        addr,
    }))
}

/// The default address of the live Foxglove view (Foxglove's own default port).
pub const DEFAULT_LIVE_ADDRESS: &str = "127.0.0.1:8765";

/// Starts the live Foxglove view at `addr` with the recording's channels and prints the
/// address to open.
pub fn start_live(addr: &str) -> Result<Arc<live::LiveServer>, AppError> {
    use crate::recording::{CHANNELS, topic};
    // The static geometry and the session information are written once: a client that
    // subscribes later gets them at once.
    let latched = CHANNELS
        .iter()
        .enumerate()
        .filter(|(_, c)| c.topic == topic::SCENE || c.topic == topic::SESSION)
        .map(|(i, _)| i)
        .collect();
    let s = live::LiveServer::start(
        addr,
        crate::recording::live_channels(),
        live::LiveOptions {
            latched,
            ..live::LiveOptions::default()
        },
    )
    .map_err(|e| AppError::Serve(format!("live view at {addr}: {e}")))?;
    eprintln!(
        "Foxglove live view on ws://{} (Foxglove: Open connection -> Foxglove WebSocket)",
        s.local_addr()
    );
    Ok(Arc::new(s))
}

/// Runs a session with `driver`; with [`Serve::igtl`], the driver is wrapped by the
/// Slicer workflow ([`SlicerDriver`]), whose TARGETING plans with `planner` (with the
/// gate's margin), and the server's address is printed.
pub fn run_session(
    opts: SessionOptions,
    driver: &mut dyn session::Driver,
    guard: InputGuard,
    planner: Planner,
    serve: &Serve,
) -> Result<SessionReport, AppError> {
    let mut opts = opts;
    if let Some(addr) = &serve.live {
        opts.live = Some(start_live(addr)?);
    }
    let Some(addr) = &serve.igtl else {
        return Ok(session::run(opts, driver, guard)?);
    };
    let mut planner = planner;
    planner.set_margin(opts.gate.margin());
    let model = opts.model;
    let mut d = SlicerDriver::start(driver, planner, model, SlicerOptions::new(addr))
        .map_err(|e| AppError::Serve(format!("OpenIGTLink server at {addr}: {e}")))?;
    eprintln!(
        "OpenIGTLink server on {} (3D Slicer: OpenIGTLinkIF, a client connector to this address)",
        d.local_addr()
    );
    let r = session::run(opts, &mut d, guard)?;
    let st = d.stats();
    if st.server.stuck_clients > 0 {
        eprintln!(
            "OpenIGTLink: {} client(s) dropped because they did not read",
            st.server.stuck_clients
        );
    }
    Ok(r)
}

/// Streams a recording to a live Foxglove view at its recorded pace, once a client has
/// connected (waiting up to `wait`); returns the number of messages.
pub fn stream_recording(
    path: &Path,
    server: &live::LiveServer,
    wait: std::time::Duration,
) -> Result<usize, AppError> {
    use std::time::{Duration, Instant};
    let data = read_recording(path)?;
    let index: std::collections::BTreeMap<&str, usize> = crate::recording::CHANNELS
        .iter()
        .enumerate()
        .map(|(i, c)| (c.topic, i))
        .collect();
    let mut all: Vec<(u64, usize, &serde_json::Value)> = Vec::new();
    for (topic, series) in &data.channels {
        if let Some(&i) = index.get(topic.as_str()) {
            all.extend(series.messages.iter().map(|(t, v)| (*t, i, v)));
        }
    }
    all.sort_by_key(|m| m.0);
    let until = Instant::now() + wait;
    while server.stats().clients == 0 {
        if Instant::now() > until {
            return Err(AppError::Serve(format!(
                "no Foxglove client connected to ws://{} within {} s",
                server.local_addr(),
                wait.as_secs()
            )));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // Time for the client to subscribe after the advertisement.
    std::thread::sleep(Duration::from_millis(500));
    let (t0, start) = (all.first().map(|m| m.0).unwrap_or(0), Instant::now());
    for (t, i, v) in &all {
        let due = start + Duration::from_nanos(t - t0);
        if let Some(w) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
        let bytes = serde_json::to_vec(v).map_err(|e| AppError::Replay(e.to_string()))?;
        // A full queue: the server thread is behind, and a replay may wait for it (1 s).
        for _ in 0..1000 {
            if server.publish(*i, *t, &bytes) {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    Ok(all.len())
}
