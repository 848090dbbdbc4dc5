//! Rate-limited logging of session events, for key holders as for outsiders: the first of
//! each kind per peer and second in full (nothing security-relevant is lost: every kind's
//! first occurrence is kept), the rest counted and summarised once a second ("127.0.0.1:
//! authenticated as Observer: 979 more in the last second").

use super::{ServerShared, log};
use std::net::IpAddr;
use std::sync::atomic::Ordering;

impl ServerShared {
    /// Logs an event of `kind` for `ip`: the first of each kind per second in full, the
    /// rest counted and summarised by [`ServerShared::flush_logs`].
    pub(super) fn event(&self, ip: IpAddr, kind: &'static str, detail: std::fmt::Arguments<'_>) {
        let first = self.peer(ip, |p| {
            match p.logged.iter_mut().find(|(k, _)| *k == kind) {
                Some((_, n)) => {
                    *n += 1;
                    false
                }
                None => {
                    p.logged.push((kind, 0));
                    true
                }
            }
        });
        if first {
            self.counters.events_logged.fetch_add(1, Ordering::Relaxed);
            log(format_args!("{ip}: {kind}: {detail}"));
        } else {
            self.counters
                .events_summarised
                .fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Prints one summary line per peer and kind with suppressed events, then opens a
    /// new one-second window.
    pub(super) fn flush_logs(&self) {
        let mut lines = Vec::new();
        {
            let mut peers = self.peers.lock().unwrap_or_else(|p| p.into_inner());
            for (ip, p) in peers.iter_mut() {
                for (kind, n) in p.logged.drain(..) {
                    if n > 0 {
                        lines.push(format!("{ip}: {kind}: {n} more in the last second"));
                    }
                }
            }
        }
        for l in lines {
            log(format_args!("{l}"));
        }
    }
}
