//! The accept loop in front of tonic: a cap on open connections, a back-off while the process
//! is out of file descriptors (instead of spinning on EMFILE), and the open-file limit raised
//! at start. Accepted connections are tracked (`connection`) and handed to tonic in order.

use std::collections::VecDeque;
use std::io;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Weak};
use std::time::{Duration, Instant};

use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tokio::sync::mpsc::{self, UnboundedSender};
use tokio_stream::wrappers::ReceiverStream;

use super::connection::{
    Activity, ConnectionId, ConnectionInfo, Deadlines, Pending, TrackedStream,
};

/// What one server allows of its connections.
#[derive(Clone, Debug)]
pub struct ConnectionLimits {
    pub max_connections: usize,
    pub deadlines: Deadlines,
    /// Interval of the server's HTTP/2 pings; a peer that does not answer one within
    /// `KEEPALIVE_ANSWER` is dropped (with the pools it created).
    pub keepalive: Duration,
}

/// How long a peer may take to answer a keepalive ping.
pub const KEEPALIVE_ANSWER: Duration = Duration::from_secs(20);

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self {
            max_connections: 512,
            deadlines: Deadlines {
                handshake: Duration::from_secs(10),
                idle: Duration::from_secs(600),
            },
            keepalive: Duration::from_secs(30),
        }
    }
}

/// Raises this process's soft limit on open files to its hard limit; returns (old, new).
pub fn raise_open_file_limit() -> io::Result<(u64, u64)> {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit/setrlimit only read and write the struct passed.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } != 0 {
        return Err(io::Error::last_os_error());
    }
    let old = lim.rlim_cur;
    if lim.rlim_cur < lim.rlim_max {
        lim.rlim_cur = lim.rlim_max;
        if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &lim) } != 0 {
            return Err(io::Error::last_os_error());
        }
    }
    Ok((old, lim.rlim_cur))
}

/// Descriptors kept for everything but connections (files, the listener, the runtime's own).
const SPARE_DESCRIPTORS: u64 = 64;

/// The connection cap: `asked` if given (0: not given), else the default, lowered so that
/// connections alone cannot exhaust `open_files` descriptors.
pub fn connection_cap(asked: usize, open_files: Option<u64>) -> usize {
    let fit = open_files.map_or(usize::MAX, |n| n.saturating_sub(SPARE_DESCRIPTORS) as usize);
    match asked {
        0 => ConnectionLimits::default().max_connections.min(fit).max(1),
        n => {
            if n > fit {
                tracing::warn!(max_connections = n, open_files = ?open_files,
                    "--max-connections is above what the open-file limit allows; \
                     accepting will pause whenever descriptors run out");
            }
            n
        }
    }
}

/// Errors that mean "no descriptor or memory for a new socket now": waiting helps, retrying at
/// once only spins.
fn is_resource_shortage(e: &io::Error) -> bool {
    matches!(
        e.raw_os_error(),
        Some(libc::EMFILE | libc::ENFILE | libc::ENOBUFS | libc::ENOMEM)
    )
}

/// Logs at most one warning per `every`, counting the events in between.
struct Throttled {
    every: Duration,
    last: Option<Instant>,
    suppressed: u64,
}

impl Throttled {
    fn new(every: Duration) -> Self {
        Self {
            every,
            last: None,
            suppressed: 0,
        }
    }

    /// Some(events since the last warning) when a warning is due now.
    fn due(&mut self) -> Option<u64> {
        let now = Instant::now();
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < self.every)
        {
            self.suppressed += 1;
            return None;
        }
        self.last = Some(now);
        Some(std::mem::take(&mut self.suppressed) + 1)
    }
}

/// Evicts the oldest connection that still has not sent its handshake; false if none.
fn evict_oldest(silent: &mut VecDeque<Weak<Pending>>) -> bool {
    while let Some(p) = silent.pop_front() {
        if p.upgrade().is_some_and(|p| p.evict()) {
            return true;
        }
    }
    false
}

/// The listener's connections, each tracked; `closed` receives a connection's info when it
/// ends. The loop runs until tonic drops the stream (shutdown), which closes the listener.
pub fn incoming(
    listener: TcpListener,
    closed: UnboundedSender<ConnectionInfo>,
    limits: ConnectionLimits,
) -> ReceiverStream<io::Result<TrackedStream>> {
    let (tx, rx) = mpsc::channel(16);
    tokio::spawn(async move {
        static NEXT: AtomicU64 = AtomicU64::new(1);
        let slots = Arc::new(Semaphore::new(limits.max_connections));
        let mut over_cap = Throttled::new(Duration::from_secs(5));
        let mut short = Throttled::new(Duration::from_secs(5));
        let mut backoff = Duration::from_millis(10);
        // Connections that had not sent their handshake when accepted, oldest first.
        let mut silent: VecDeque<Weak<Pending>> = VecDeque::new();
        loop {
            let accepted = tokio::select! {
                accepted = listener.accept() => accepted,
                _ = tx.closed() => break,
            };
            let (stream, peer) = match accepted {
                Ok(conn) => {
                    backoff = Duration::from_millis(10);
                    conn
                }
                Err(e) if is_resource_shortage(&e) => {
                    if let Some(n) = short.due() {
                        tracing::warn!(error = %e, times = n, backoff_ms = backoff.as_millis() as u64,
                            "cannot accept connections (out of file descriptors or memory); waiting");
                    }
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(1));
                    continue;
                }
                // The peer gave up before we accepted it, or similar: nothing to wait for.
                Err(e) => {
                    tracing::debug!(error = %e, "accept failed");
                    continue;
                }
            };
            let slot = match slots.clone().try_acquire_owned() {
                Ok(slot) => slot,
                // At the cap: make room by closing the oldest connection still silent.
                Err(_) => {
                    let evicted = evict_oldest(&mut silent);
                    if let Some(n) = over_cap.due() {
                        tracing::warn!(%peer, times = n, max_connections = limits.max_connections,
                            evicted_a_silent_one = evicted,
                            "connection limit reached (--max-connections)");
                    }
                    let wait = Duration::from_secs(1);
                    match evicted {
                        true => {
                            match tokio::time::timeout(wait, slots.clone().acquire_owned()).await {
                                Ok(Ok(slot)) => slot,
                                _ => continue,
                            }
                        }
                        false => continue,
                    }
                }
            };
            // Small replies (infos, errors) must not wait for Nagle's algorithm.
            if let Err(e) = stream.set_nodelay(true) {
                tracing::debug!(error = %e, "set_nodelay failed");
            }
            let info = ConnectionInfo {
                id: ConnectionId(NEXT.fetch_add(1, Ordering::Relaxed)),
                peer: Some(peer),
                activity: Activity::new(),
            };
            tracing::debug!(connection = info.id.0, %peer, "connection opened");
            let pending = Arc::new(Pending::default());
            silent.retain(|p| p.strong_count() > 0);
            silent.push_back(Arc::downgrade(&pending));
            let tracked = TrackedStream::new(
                stream,
                info,
                closed.clone(),
                slot,
                limits.deadlines,
                pending,
            );
            if tx.send(Ok(tracked)).await.is_err() {
                break;
            }
        }
    });
    ReceiverStream::new(rx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptor_shortage_is_told_from_other_accept_errors() {
        assert!(is_resource_shortage(&io::Error::from_raw_os_error(
            libc::EMFILE
        )));
        assert!(!is_resource_shortage(&io::Error::from_raw_os_error(
            libc::ECONNABORTED
        )));
    }

    #[test]
    fn the_default_cap_fits_the_open_file_limit() {
        assert_eq!(connection_cap(0, Some(1 << 20)), 512);
        assert_eq!(connection_cap(0, Some(256)), 192);
        assert_eq!(connection_cap(1000, Some(256)), 1000);
        assert_eq!(connection_cap(0, None), 512);
    }

    #[test]
    fn throttled_warnings_count_what_they_skip() {
        let mut t = Throttled::new(Duration::from_secs(3600));
        assert_eq!(t.due(), Some(1));
        assert_eq!(t.due(), None);
        assert_eq!(t.due(), None);
        t.last = Some(Instant::now() - Duration::from_secs(7200));
        assert_eq!(t.due(), Some(3));
    }

    #[test]
    fn the_soft_open_file_limit_reaches_the_hard_limit() {
        let (_, new) = raise_open_file_limit().unwrap();
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) };
        assert_eq!((new, lim.rlim_cur), (lim.rlim_max, lim.rlim_max));
    }
}
