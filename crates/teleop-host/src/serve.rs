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
