//! One client of the host's servers (OpenIGTLink, the live Foxglove view): a non-blocking
//! TCP stream with its read buffer and a bounded write buffer. A server thread queues
//! bytes ([`Conn::queue`]), writes what the socket takes ([`Conn::flush`]) and reads what
//! arrived ([`Conn::fill`]); nothing here waits. A client that does not read (its unsent
//! bytes would exceed the bound, or it took nothing for the stall time) is marked gone,
//! with the reason, and the server drops it.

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
    waiting_since: Option<Instant>,
}

impl Conn {
    /// Makes `stream` non-blocking (and without Nagle's delay).
    pub fn new(stream: TcpStream) -> io::Result<Self> {
        stream.set_nonblocking(true)?;
        let _ = stream.set_nodelay(true);
        Ok(Self {
            stream,
            rbuf: Vec::new(),
            wbuf: Vec::new(),
            gone: None,
            waiting_since: None,
        })
    }

    /// Why the connection is gone, once it is.
    pub fn gone(&self) -> Option<&str> {
        self.gone.as_deref()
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
            return Queued::Stuck;
        }
        self.wbuf.extend_from_slice(bytes);
        Queued::Yes
    }

    /// Writes what the socket takes. With `stall`, a connection that has had unsent bytes
    /// for longer than it without taking any is marked gone; returns whether that
    /// happened now.
    pub fn flush(&mut self, now: Instant, stall: Option<Duration>) -> bool {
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
                return true;
            }
            _ => {}
        }
        false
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
    }
}
