//! One client of the host's servers (OpenIGTLink, the live Foxglove view): a non-blocking
//! TCP stream with its read buffer and a bounded write buffer. A server thread queues
//! bytes ([`Conn::queue`]), writes what the socket takes ([`Conn::flush`]) and reads what
//! arrived ([`Conn::fill`]); nothing here waits. A client that does not read (its unsent
//! bytes would exceed the bound, or it took nothing for the stall time) is marked gone,
//! with the reason, and the server drops it.
//!
//! A [`Conn`] is also a [`Read`] and [`Write`] stream for a protocol library that frames
//! the bytes itself (the live view's WebSocket): writing queues into the bounded buffer
//! and never blocks, flushing writes what the socket takes (`WouldBlock` while bytes are
//! left), reading takes [`Conn::rbuf`] first, then the socket (`WouldBlock` when nothing
//! arrived).

use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Binds a non-blocking listener at `addr`; returns it with the bound address.
pub fn listen(addr: impl ToSocketAddrs) -> io::Result<(TcpListener, SocketAddr)> {
    let l = TcpListener::bind(addr)?;
    l.set_nonblocking(true)?;
    let a = l.local_addr()?;
    Ok((l, a))
}

/// A server thread: dropping it sets its stop flag and joins it.
pub struct Thread {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Thread {
    /// Spawns `f` named `name`; `f` gets the stop flag (for [`serve`]).
    pub fn spawn(name: &str, f: impl FnOnce(&AtomicBool) + Send + 'static) -> io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let handle = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || f(&s))?;
        Ok(Self {
            stop,
            handle: Some(handle),
        })
    }
}

impl Drop for Thread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// What a server thread does in each round of [`serve`].
pub trait Rounds {
    /// An item of the owner's queue.
    type Item;
    /// Accepts new clients.
    fn accept(&mut self);
    /// Handles one queued item.
    fn item(&mut self, item: Self::Item);
    /// Writes, reads and drops the clients that are gone.
    fn io(&mut self);
}

/// Runs rounds until `stop` is set or the owner's queue is closed: accept, wait up to
/// `poll` for the first queued item and take every queued one, then the I/O.
pub fn serve<R: Rounds>(r: &mut R, rx: &Receiver<R::Item>, poll: Duration, stop: &AtomicBool) {
    while !stop.load(Ordering::Relaxed) {
        r.accept();
        match rx.recv_timeout(poll) {
            Ok(first) => {
                r.item(first);
                while let Ok(m) = rx.try_recv() {
                    r.item(m);
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        r.io();
    }
}

/// What [`Conn::queue`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Queued {
    /// The bytes are queued.
    Yes,
    /// The connection is already gone; nothing queued.
    Gone,
    /// The bound was exceeded: the connection is now gone as not reading.
    Stuck,
}

/// A client connection.
pub struct Conn {
    stream: TcpStream,
    /// Bytes received and not yet consumed by the server.
    pub rbuf: Vec<u8>,
    wbuf: Vec<u8>,
    gone: Option<String>,
    not_reading: bool,
    waiting_since: Option<Instant>,
    max_pending: usize,
}

impl Conn {
    /// Makes `stream` non-blocking (and without Nagle's delay).
    pub fn new(stream: TcpStream) -> io::Result<Self> {
        Self::bounded(stream, usize::MAX)
    }

    /// Like [`Conn::new`], with the bound of the unsent bytes that writing through
    /// [`Write`] keeps (beyond it the connection is gone as not reading).
    pub fn bounded(stream: TcpStream, max_pending: usize) -> io::Result<Self> {
        stream.set_nonblocking(true)?;
        let _ = stream.set_nodelay(true);
        Ok(Self {
            stream,
            rbuf: Vec::new(),
            wbuf: Vec::new(),
            gone: None,
            not_reading: false,
            waiting_since: None,
            max_pending,
        })
    }

    /// Why the connection is gone, once it is.
    pub fn gone(&self) -> Option<&str> {
        self.gone.as_deref()
    }

    /// Whether the connection is gone because the peer did not read (the bound or the
    /// stall time was exceeded).
    pub fn not_reading(&self) -> bool {
        self.not_reading
    }

    /// Marks the connection gone (the first reason stays).
    pub fn close(&mut self, why: impl Into<String>) {
        if self.gone.is_none() {
            self.gone = Some(why.into());
        }
    }

    /// Takes the reason of a gone connection (then it reads as not gone).
    pub fn take_gone(&mut self) -> Option<String> {
        self.gone.take()
    }

    /// Unsent bytes.
    pub fn pending(&self) -> usize {
        self.wbuf.len()
    }

    /// Queues `bytes`, unless the unsent bytes would exceed `max_pending`.
    pub fn queue(&mut self, bytes: &[u8], max_pending: usize) -> Queued {
        if self.gone.is_some() {
            return Queued::Gone;
        }
        if self.wbuf.len() + bytes.len() > max_pending {
            self.gone = Some(format!(
                "dropped: not reading ({} bytes unsent)",
                self.wbuf.len() + bytes.len()
            ));
            self.not_reading = true;
            return Queued::Stuck;
        }
        self.wbuf.extend_from_slice(bytes);
        Queued::Yes
    }

    /// Writes what the socket takes. With `stall`, a connection that has had unsent bytes
    /// for longer than it without taking any is marked gone; returns whether that
    /// happened now.
    pub fn flush(&mut self, now: Instant, stall: Option<Duration>) -> bool {
        if self.send() > 0 || self.wbuf.is_empty() {
            return false;
        }
        match (self.waiting_since, stall) {
            (None, _) => self.waiting_since = Some(now),
            (Some(since), Some(stall)) if now - since > stall && self.gone.is_none() => {
                self.close(format!(
                    "dropped: not reading ({} bytes unsent for {:.1} s)",
                    self.wbuf.len(),
                    stall.as_secs_f64()
                ));
                self.not_reading = true;
                return true;
            }
            _ => {}
        }
        false
    }

    /// Writes what the socket takes; returns how many bytes it took.
    fn send(&mut self) -> usize {
        let mut done = 0;
        while done < self.wbuf.len() && self.gone.is_none() {
            match self.stream.write(&self.wbuf[done..]) {
                Ok(0) => self.close("closed"),
                Ok(n) => done += n,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => self.close(format!("write: {e}")),
            }
        }
        self.wbuf.drain(..done);
        if done > 0 || self.wbuf.is_empty() {
            self.waiting_since = None;
        }
        done
    }

    fn gone_error(&self) -> io::Error {
        io::Error::new(
            io::ErrorKind::BrokenPipe,
            self.gone.clone().unwrap_or_default(),
        )
    }

    /// Reads what arrived into [`Conn::rbuf`], through `tmp`.
    pub fn fill(&mut self, tmp: &mut [u8]) {
        while self.gone.is_none() {
            match self.stream.read(tmp) {
                Ok(0) => self.close("closed by the client"),
                Ok(n) => self.rbuf.extend_from_slice(&tmp[..n]),
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => self.close(format!("read: {e}")),
            }
        }
    }

    /// Writes the queued bytes and `last` once, as far as the socket takes them, then
    /// shuts the connection down (a final answer before closing).
    pub fn finish(&mut self, last: &[u8]) {
        self.wbuf.extend_from_slice(last);
        let _ = self.stream.write(&self.wbuf);
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
    }

    /// Shuts the connection down.
    pub fn shutdown(&self) {
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
    }
}

impl Read for Conn {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if !self.rbuf.is_empty() {
            let n = buf.len().min(self.rbuf.len());
            buf[..n].copy_from_slice(&self.rbuf[..n]);
            self.rbuf.drain(..n);
            return Ok(n);
        }
        if self.gone.is_some() {
            return Err(self.gone_error());
        }
        self.stream.read(buf)
    }
}

impl Write for Conn {
    /// Queues all of `buf` within the bound of [`Conn::bounded`]; an error once the
    /// connection is gone (or now is, as not reading).
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match self.queue(buf, self.max_pending) {
            Queued::Yes => Ok(buf.len()),
            Queued::Gone | Queued::Stuck => Err(self.gone_error()),
        }
    }

    /// Writes what the socket takes: `WouldBlock` while queued bytes are left.
    fn flush(&mut self) -> io::Result<()> {
        self.send();
        if self.gone.is_some() {
            Err(self.gone_error())
        } else if self.wbuf.is_empty() {
            Ok(())
        } else {
            Err(io::ErrorKind::WouldBlock.into())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    fn pair() -> (Conn, TcpStream) {
        let l = TcpListener::bind("127.0.0.1:0").expect("bind");
        let c = TcpStream::connect(l.local_addr().expect("addr")).expect("connect");
        let (s, _) = l.accept().expect("accept");
        (Conn::new(s).expect("nonblocking"), c)
    }

    #[test]
    fn bytes_go_both_ways_without_waiting() {
        let (mut conn, mut peer) = pair();
        assert_eq!(conn.queue(b"hello", 16), Queued::Yes);
        assert!(!conn.flush(Instant::now(), None));
        let mut b = [0u8; 5];
        peer.read_exact(&mut b).expect("read");
        assert_eq!(&b, b"hello");
        peer.write_all(b"abc").expect("write");
        let mut tmp = [0u8; 64];
        let until = Instant::now() + Duration::from_secs(10);
        while conn.rbuf.len() < 3 && Instant::now() < until {
            conn.fill(&mut tmp);
        }
        assert_eq!(conn.rbuf, b"abc");
        assert_eq!(conn.queue(&[0; 17], 16), Queued::Stuck);
        assert!(conn.gone().is_some_and(|g| g.contains("not reading")));
        assert_eq!(conn.queue(b"x", 16), Queued::Gone);
        drop(peer);
    }

    #[test]
    fn a_peer_that_never_reads_stalls_and_is_marked_gone() {
        let (mut conn, _peer) = pair();
        let block = vec![7u8; 1 << 16];
        let stall = Duration::from_millis(200);
        let until = Instant::now() + Duration::from_secs(60);
        loop {
            assert!(Instant::now() < until, "never stalled");
            if conn.pending() < 1 << 20 {
                assert_eq!(conn.queue(&block, usize::MAX), Queued::Yes);
            }
            if conn.flush(Instant::now(), Some(stall)) {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(conn.gone().is_some_and(|g| g.contains("not reading")));
        assert!(conn.not_reading());
    }

    #[test]
    fn as_a_stream_it_queues_within_the_bound_and_never_waits() {
        let l = TcpListener::bind("127.0.0.1:0").expect("bind");
        let mut peer = TcpStream::connect(l.local_addr().expect("addr")).expect("connect");
        let (s, _) = l.accept().expect("accept");
        let mut conn = Conn::bounded(s, 8).expect("nonblocking");
        let mut b = [0u8; 16];
        let e = conn.read(&mut b).expect_err("nothing arrived");
        assert_eq!(e.kind(), io::ErrorKind::WouldBlock);
        conn.write_all(b"hello").expect("within the bound");
        assert_eq!(conn.pending(), 5);
        let until = Instant::now() + Duration::from_secs(10);
        while Write::flush(&mut conn).is_err() {
            assert!(Instant::now() < until, "never written");
        }
        peer.read_exact(&mut b[..5]).expect("read");
        assert_eq!(&b[..5], b"hello");
        peer.write_all(b"abc").expect("write");
        let n = loop {
            assert!(Instant::now() < until, "nothing read");
            match conn.read(&mut b) {
                Ok(n) => break n,
                Err(e) => assert_eq!(e.kind(), io::ErrorKind::WouldBlock),
            }
        };
        assert_eq!(&b[..n], &b"abc"[..n]);
        assert!(conn.write(&[0; 9]).is_err(), "beyond the bound");
        assert!(conn.not_reading());
        assert!(conn.write(b"x").is_err(), "gone");
    }
}
