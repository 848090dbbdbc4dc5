//! Respiratory surrogates from the real world, for the online estimator and the gate:
//!
//! - a tracked marker over OpenIGTLink: TRANSFORM (its translation) or POSITION messages
//!   from a tracking server (PLUS, 3D Slicer's OpenIGTLinkIF), read as a client, the
//!   marker's position projected on an axis (default anterior, `-y` in LPS: the chest
//!   wall rises);
//! - a UDP stream: datagrams of text lines `t_s,value` or `value` (the receive time);
//! - a CSV file of `t_s,value` lines (a recorded session), replayed as fast as read.
//!
//! Each source yields `(t_s, value)` samples; [`monitor`] runs them through the estimator
//! and the gate (`ctbot surrogate`).

use breathing::{Estimator, EstimatorOptions, Gate, GateOptions, RecordedTrace, Trace};
use igtl::codec::{Body, decode};
use std::io::Read;
use std::net::{TcpStream, UdpSocket};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Why a surrogate source failed.
#[derive(Debug, thiserror::Error)]
pub enum SurrogateError {
    /// The source's description is not one this module reads.
    #[error("surrogate source {0:?}: expected igtl:HOST:PORT, udp:ADDR:PORT or csv:PATH")]
    Spec(String),
    /// The axis a marker's position is projected on has no direction.
    #[error("the marker's axis {0:?} has no direction")]
    Axis([f64; 3]),
    /// The network.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The error.
        source: std::io::Error,
    },
    /// A recorded trace.
    #[error(transparent)]
    Trace(#[from] breathing::TraceError),
    /// The peer sent something that is not OpenIGTLink.
    #[error("OpenIGTLink from {peer}: {detail}")]
    Protocol {
        /// The peer.
        peer: String,
        /// What was wrong.
        detail: String,
    },
}

/// Where the surrogate comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum Source {
    /// An OpenIGTLink server to connect to (`host:port`), the device to follow (`None`:
    /// the first TRANSFORM or POSITION), the axis the position is projected on.
    Igtl {
        /// `host:port`.
        addr: String,
        /// Device name.
        device: Option<String>,
        /// Unit axis (LPS).
        axis: [f64; 3],
    },
    /// A UDP port to listen on (`addr:port`).
    Udp(String),
    /// A CSV file of `t_s,value`.
    Csv(PathBuf),
}

impl Source {
    /// Parses `igtl:HOST:PORT`, `udp:ADDR:PORT` or `csv:PATH`; `device` and `axis` apply
    /// to OpenIGTLink.
    pub fn parse(
        spec: &str,
        device: Option<String>,
        axis: [f64; 3],
    ) -> Result<Self, SurrogateError> {
        let bad = || SurrogateError::Spec(spec.to_string());
        let (kind, rest) = spec.split_once(':').ok_or_else(bad)?;
        if rest.is_empty() {
            return Err(bad());
        }
        match kind {
            "igtl" => {
                let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
                if !(n.is_finite() && n > 1e-9) {
                    return Err(SurrogateError::Axis(axis));
                }
                Ok(Source::Igtl {
                    addr: rest.to_string(),
                    device,
                    axis: axis.map(|a| a / n),
                })
            }
            "udp" => Ok(Source::Udp(rest.to_string())),
            "csv" => Ok(Source::Csv(PathBuf::from(rest))),
            _ => Err(bad()),
        }
    }
}

/// A live source of surrogate samples.
pub trait Surrogate {
    /// Appends the samples that arrived (waiting at most `wait`); `Ok(false)` when the
    /// source has ended (a file read to its end, a server that closed).
    fn poll(&mut self, wait: Duration, out: &mut Vec<(f64, f64)>) -> Result<bool, SurrogateError>;
}

/// Opens a source.
pub fn open(s: &Source) -> Result<Box<dyn Surrogate>, SurrogateError> {
    Ok(match s {
        Source::Igtl { addr, device, axis } => {
            Box::new(IgtlMarker::connect(addr, device.clone(), *axis)?)
        }
        Source::Udp(addr) => Box::new(UdpStream::bind(addr)?),
        Source::Csv(p) => Box::new(CsvReplay::open(p)?),
    })
}

/// A tracked marker read from an OpenIGTLink server.
pub struct IgtlMarker {
    stream: TcpStream,
    peer: String,
    device: Option<String>,
    axis: [f64; 3],
    buf: Vec<u8>,
    t0: Option<u64>,
}

impl IgtlMarker {
    /// Connects to `addr`.
    pub fn connect(
        addr: &str,
        device: Option<String>,
        axis: [f64; 3],
    ) -> Result<Self, SurrogateError> {
        let stream = TcpStream::connect(addr).map_err(|source| SurrogateError::Io {
            what: format!("connecting to the OpenIGTLink server {addr}"),
            source,
        })?;
        let _ = stream.set_nodelay(true);
        Ok(Self {
            stream,
            peer: addr.to_string(),
            device,
            axis,
            buf: Vec::new(),
            t0: None,
        })
    }
}

impl Surrogate for IgtlMarker {
    fn poll(&mut self, wait: Duration, out: &mut Vec<(f64, f64)>) -> Result<bool, SurrogateError> {
        let _ = self
            .stream
            .set_read_timeout(Some(wait.max(Duration::from_millis(1))));
        let mut chunk = [0u8; 65536];
        let open = match self.stream.read(&mut chunk) {
            Ok(0) => false,
            Ok(n) => {
                self.buf.extend_from_slice(&chunk[..n]);
                true
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                true
            }
            Err(source) => {
                return Err(SurrogateError::Io {
                    what: format!("reading from {}", self.peer),
                    source,
                });
            }
        };
        let mut at = 0;
        loop {
            match decode(&self.buf[at..]) {
                Ok(Some((m, used))) => {
                    at += used;
                    let p = match m.body {
                        Body::Transform(t) => [t[0][3], t[1][3], t[2][3]],
                        Body::Position { p, .. } => p,
                        _ => continue,
                    };
                    let name = m.device.as_str();
                    if self.device.as_deref().is_some_and(|d| d != name) {
                        continue;
                    }
                    let ns = m.timestamp.nanos();
                    let t0 = *self.t0.get_or_insert(ns);
                    let v = (0..3).map(|i| p[i] as f64 * self.axis[i]).sum();
                    out.push((ns.saturating_sub(t0) as f64 * 1e-9, v));
                }
                Ok(None) => break,
                Err((e, used)) if e.recoverable() => {
                    // A message type this reader skips (IMAGE, STRING...), or a bad body.
                    at += used;
                }
                Err((e, _)) => {
                    return Err(SurrogateError::Protocol {
                        peer: self.peer.clone(),
                        detail: format!("{e:?}"),
                    });
                }
            }
        }
        self.buf.drain(..at);
        Ok(open)
    }
}

/// A UDP stream of `t_s,value` or `value` lines.
pub struct UdpStream {
    socket: UdpSocket,
    start: Instant,
    /// Lines that were not a sample (counted, not fatal: a stray datagram).
    pub rejected: usize,
}

impl UdpStream {
    /// Listens on `addr`.
    pub fn bind(addr: &str) -> Result<Self, SurrogateError> {
        let socket = UdpSocket::bind(addr).map_err(|source| SurrogateError::Io {
            what: format!("listening for UDP on {addr}"),
            source,
        })?;
        Ok(Self {
            socket,
            start: Instant::now(),
            rejected: 0,
        })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> Option<std::net::SocketAddr> {
        self.socket.local_addr().ok()
    }
}

impl Surrogate for UdpStream {
    fn poll(&mut self, wait: Duration, out: &mut Vec<(f64, f64)>) -> Result<bool, SurrogateError> {
        let _ = self
            .socket
            .set_read_timeout(Some(wait.max(Duration::from_millis(1))));
        let mut buf = [0u8; 65536];
        loop {
            match self.socket.recv(&mut buf) {
                Ok(n) => {
                    let now = self.start.elapsed().as_secs_f64();
                    for line in String::from_utf8_lossy(&buf[..n]).lines() {
                        match parse_sample(line, now) {
                            Some(s) => out.push(s),
                            None if line.trim().is_empty() => {}
                            None => self.rejected += 1,
                        }
                    }
                    let _ = self.socket.set_nonblocking(true);
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    let _ = self.socket.set_nonblocking(false);
                    return Ok(true);
                }
                Err(source) => {
                    return Err(SurrogateError::Io {
                        what: "reading UDP".into(),
                        source,
                    });
                }
            }
        }
    }
}

/// `t_s,value` or `value` (at `now`).
fn parse_sample(line: &str, now: f64) -> Option<(f64, f64)> {
    let mut f = line.trim().split(',').map(str::trim);
    let (a, b) = (f.next()?, f.next());
    if f.next().is_some() {
        return None;
    }
    let (t, v) = match b {
        Some(b) => (a.parse::<f64>().ok()?, b.parse::<f64>().ok()?),
        None => (now, a.parse::<f64>().ok()?),
    };
    (t.is_finite() && v.is_finite()).then_some((t, v))
}

/// A recorded CSV session, replayed at its own sample times as fast as it is read.
pub struct CsvReplay {
    samples: Vec<(f64, f64)>,
    next: usize,
}

impl CsvReplay {
    /// Reads `path` (checked as [`RecordedTrace::from_csv`] does).
    pub fn open(path: &std::path::Path) -> Result<Self, SurrogateError> {
        let trace = RecordedTrace::from_csv(path)?;
        Ok(Self {
            samples: trace.samples(),
            next: 0,
        })
    }
}

impl Surrogate for CsvReplay {
    fn poll(&mut self, _wait: Duration, out: &mut Vec<(f64, f64)>) -> Result<bool, SurrogateError> {
        let end = (self.next + 1000).min(self.samples.len());
        out.extend_from_slice(&self.samples[self.next..end]);
        self.next = end;
        Ok(self.next < self.samples.len())
    }
}

/// What the monitor saw.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct MonitorReport {
    /// Samples read.
    pub samples: usize,
    /// Breaths seen.
    pub cycles: usize,
    /// The estimated period (s).
    pub period_s: f64,
    /// The estimated amplitude (signal units).
    pub amplitude: f64,
    /// Times (s, the source's clock) the gate opened.
    pub openings: Vec<f64>,
    /// The share of the time the gate was open.
    pub duty_cycle: f64,
}

/// Runs `source` through the estimator and the gate for `duration` seconds of wall time
/// (or to its end), calling `on_change(t, open, estimate)` at every change of the gate.
pub fn monitor(
    source: &mut dyn Surrogate,
    estimator: EstimatorOptions,
    gate: GateOptions,
    duration: Duration,
    on_change: &mut dyn FnMut(f64, bool, &breathing::Estimate),
) -> Result<MonitorReport, SurrogateError> {
    let mut est = Estimator::new(estimator).map_err(|e| SurrogateError::Spec(e.to_string()))?;
    let g = Gate::new(gate);
    let start = Instant::now();
    let mut report = MonitorReport::default();
    let mut buf = Vec::new();
    let mut open = false;
    let (mut open_t, mut last_t, mut first_t) = (0.0, None::<f64>, None::<f64>);
    while start.elapsed() < duration {
        buf.clear();
        let more = source.poll(Duration::from_millis(20), &mut buf)?;
        for &(t, v) in &buf {
            let e = est.update(t, v);
            report.samples += 1;
            first_t.get_or_insert(t);
            if let Some(lt) = last_t
                && open
                && t > lt
            {
                open_t += t - lt;
            }
            last_t = Some(t);
            let now_open = g.state(&e) == breathing::gate::GateState::Open;
            if now_open != open {
                open = now_open;
                if open {
                    report.openings.push(t);
                }
                on_change(t, open, &e);
            }
        }
        if !more {
            break;
        }
    }
    let e = est.estimate();
    report.cycles = e.cycles;
    report.period_s = e.period_s;
    report.amplitude = e.amplitude;
    if let (Some(a), Some(b)) = (first_t, last_t)
        && b > a
    {
        report.duty_cycle = open_t / (b - a);
    }
    Ok(report)
}

/// A trace sampled as a surrogate would send it: `(t, value)` at `hz` for `duration` s.
pub fn sampled(trace: &dyn Trace, hz: f64, duration: f64) -> Vec<(f64, f64)> {
    let n = (duration * hz) as usize;
    (0..n)
        .map(|i| {
            let t = i as f64 / hz;
            (t, trace.value(t))
        })
        .collect()
}
