//! Accepted TCP connections. Each connection gets an id, which tonic hands to every request on
//! it (as its connect info); when the connection drops, its info is sent on a channel so that
//! the pools it created can be freed. A connection that never sends the first bytes of a
//! handshake, or that sits idle holding nothing, is closed from its own read side.

use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::OwnedSemaphorePermit;
use tokio::sync::mpsc::UnboundedSender;
use tokio::time::Sleep;
use tonic::transport::server::{Connected, TlsConnectInfo};

/// Bytes a client must send before the handshake deadline: the HTTP/2 client preface is 24
/// bytes, and any TLS ClientHello is longer.
const HANDSHAKE_BYTES: usize = 24;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ConnectionId(pub u64);

/// What a request knows about the connection it came on.
#[derive(Clone, Debug)]
pub struct ConnectionInfo {
    pub id: ConnectionId,
    pub peer: Option<SocketAddr>,
    pub activity: Arc<Activity>,
}

/// The connection of a request, with or without TLS around it.
pub fn connection_of<T>(req: &tonic::Request<T>) -> Option<&ConnectionInfo> {
    let ext = req.extensions();
    ext.get::<ConnectionInfo>().or_else(|| {
        ext.get::<TlsConnectInfo<ConnectionInfo>>()
            .map(|t| t.get_ref())
    })
}

/// What keeps a connection from being idle: the things it holds (pools it created, rollouts it
/// runs, pools being built) and the time of its last request.
#[derive(Debug)]
pub struct Activity {
    started: Instant,
    last_request_ms: AtomicU64,
    holds: AtomicUsize,
    /// Set before the connection's close is announced, so a pool finished building after it
    /// is refused instead of left without an owner.
    closed: AtomicBool,
}

impl Activity {
    pub fn new() -> Arc<Self> {
        Arc::new(Self {
            started: Instant::now(),
            last_request_ms: AtomicU64::new(0),
            holds: AtomicUsize::new(0),
            closed: AtomicBool::new(false),
        })
    }

    /// A request arrived.
    pub fn touch(&self) {
        let ms = self.started.elapsed().as_millis() as u64;
        self.last_request_ms.fetch_max(ms, Ordering::Relaxed);
    }

    /// Keeps the connection from idling out until the guard drops.
    pub fn hold(self: &Arc<Self>) -> Hold {
        self.holds.fetch_add(1, Ordering::SeqCst);
        Hold(self.clone())
    }

    pub fn is_closed(&self) -> bool {
        self.closed.load(Ordering::SeqCst)
    }

    pub fn mark_closed(&self) {
        self.closed.store(true, Ordering::SeqCst);
    }

    #[cfg(test)]
    pub fn hold_count(&self) -> usize {
        self.holds.load(Ordering::SeqCst)
    }

    /// How long the connection (or session) has held nothing and made no request; None while
    /// it holds.
    pub fn idle_for(&self) -> Option<Duration> {
        if self.holds.load(Ordering::SeqCst) > 0 {
            return None;
        }
        let last = Duration::from_millis(self.last_request_ms.load(Ordering::Relaxed));
        Some(self.started.elapsed().saturating_sub(last))
    }
}

#[derive(Debug)]
pub struct Hold(Arc<Activity>);

impl Drop for Hold {
    fn drop(&mut self) {
        self.0.holds.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A connection that has not sent its handshake yet, as the accept loop sees it: at the
/// connection cap, the oldest of these is closed to make room, so silent sockets cannot lock
/// out a real client.
#[derive(Debug, Default)]
pub struct Pending {
    evicted: AtomicBool,
    done: AtomicBool,
    waker: Mutex<Option<Waker>>,
}

impl Pending {
    /// Closes the connection if it still has not sent its handshake; false if it has.
    pub fn evict(&self) -> bool {
        if self.done.load(Ordering::SeqCst) {
            return false;
        }
        self.evicted.store(true, Ordering::SeqCst);
        if let Some(w) = self.waker.lock().unwrap().take() {
            w.wake();
        }
        true
    }
}

/// How long a connection may take to start talking, and may idle holding nothing.
#[derive(Clone, Copy, Debug)]
pub struct Deadlines {
    pub handshake: Duration,
    pub idle: Duration,
}

pub struct TrackedStream {
    inner: TcpStream,
    info: ConnectionInfo,
    closed: UnboundedSender<ConnectionInfo>,
    /// The connection's place under the server's connection cap.
    _slot: OwnedSemaphorePermit,
    deadlines: Deadlines,
    /// Armed until the first `HANDSHAKE_BYTES` bytes arrive.
    handshake: Option<(Pin<Box<Sleep>>, Arc<Pending>)>,
    received: usize,
    idle_check: Pin<Box<Sleep>>,
}

impl TrackedStream {
    pub fn new(
        inner: TcpStream,
        info: ConnectionInfo,
        closed: UnboundedSender<ConnectionInfo>,
        slot: OwnedSemaphorePermit,
        deadlines: Deadlines,
        pending: Arc<Pending>,
    ) -> Self {
        Self {
            inner,
            info,
            closed,
            _slot: slot,
            deadlines,
            handshake: Some((Box::pin(tokio::time::sleep(deadlines.handshake)), pending)),
            received: 0,
            idle_check: Box::pin(tokio::time::sleep(deadlines.idle)),
        }
    }

    /// Called while a read is pending: fails the read once a deadline has passed. Registers
    /// the timers with `cx`, so the connection is polled again when one fires.
    fn check_deadlines(&mut self, cx: &mut Context<'_>) -> Option<io::Error> {
        if let Some((deadline, pending)) = &mut self.handshake {
            *pending.waker.lock().unwrap() = Some(cx.waker().clone());
            let why = if pending.evicted.load(Ordering::SeqCst) {
                "evicted at the connection cap before its handshake"
            } else if deadline.as_mut().poll(cx).is_ready() {
                "no handshake before the deadline (--handshake-timeout-s)"
            } else {
                ""
            };
            if !why.is_empty() {
                tracing::debug!(connection = self.info.id.0, peer = ?self.info.peer, why,
                    "closing a connection");
                return Some(io::Error::new(io::ErrorKind::TimedOut, why));
            }
        }
        while self.idle_check.as_mut().poll(cx).is_ready() {
            let idle = self.info.activity.idle_for();
            if idle.is_some_and(|t| t >= self.deadlines.idle) {
                tracing::info!(connection = self.info.id.0, peer = ?self.info.peer,
                    idle_s = self.deadlines.idle.as_secs_f64(), "closing an idle connection");
                return Some(io::Error::new(io::ErrorKind::TimedOut, "idle connection"));
            }
            // Not idle long enough (or holding something): look again when it could be.
            let wait = self.deadlines.idle - idle.unwrap_or_default();
            self.idle_check
                .as_mut()
                .reset(tokio::time::Instant::now() + wait);
        }
        None
    }
}

impl Drop for TrackedStream {
    fn drop(&mut self) {
        self.info.activity.mark_closed();
        let _ = self.closed.send(self.info.clone());
    }
}

impl Connected for TrackedStream {
    type ConnectInfo = ConnectionInfo;
    fn connect_info(&self) -> ConnectionInfo {
        self.info.clone()
    }
}

impl AsyncRead for TrackedStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                self.received += buf.filled().len() - before;
                if self.received >= HANDSHAKE_BYTES
                    && let Some((_, pending)) = self.handshake.take()
                {
                    pending.done.store(true, Ordering::SeqCst);
                }
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => match self.check_deadlines(cx) {
                Some(e) => Poll::Ready(Err(e)),
                None => Poll::Pending,
            },
        }
    }
}

impl AsyncWrite for TrackedStream {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }
    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_keep_a_connection_from_idling() {
        let a = Activity::new();
        assert!(a.idle_for().is_some());
        let h = a.hold();
        assert_eq!(a.idle_for(), None);
        drop(h);
        // Idle since the touch at most (its clock counts whole milliseconds), whatever the
        // machine's load: no wall-clock budget here.
        let since = Instant::now();
        a.touch();
        let idle = a.idle_for().unwrap();
        assert!(
            idle <= since.elapsed() + Duration::from_millis(1),
            "{idle:?}"
        );
    }
}
