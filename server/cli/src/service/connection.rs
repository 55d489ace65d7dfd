//! Accepted TCP connections that say when they close. Each connection gets an id, which tonic
//! hands to every request on it (as its connect info); when the connection drops, its id is
//! sent on a channel so that the pools it created can be freed.

use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc::UnboundedSender;
use tokio_stream::{Stream, StreamExt, wrappers::TcpListenerStream};
use tonic::transport::server::Connected;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ConnectionId(pub u64);

/// What a request knows about the connection it came on.
#[derive(Clone, Debug)]
pub struct ConnectionInfo {
    pub id: ConnectionId,
    pub peer: Option<SocketAddr>,
}

pub struct TrackedStream {
    inner: TcpStream,
    info: ConnectionInfo,
    closed: UnboundedSender<ConnectionInfo>,
}

impl Drop for TrackedStream {
    fn drop(&mut self) {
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
        Pin::new(&mut self.inner).poll_read(cx, buf)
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

/// The listener's connections, each tracked; `closed` receives a connection's info when it ends.
pub fn tracked_incoming(
    listener: TcpListener,
    closed: UnboundedSender<ConnectionInfo>,
) -> impl Stream<Item = io::Result<TrackedStream>> {
    static NEXT: AtomicU64 = AtomicU64::new(1);
    TcpListenerStream::new(listener).map(move |accepted| {
        let stream = accepted?;
        // Small replies (infos, errors) must not wait for Nagle's algorithm.
        stream.set_nodelay(true)?;
        let info = ConnectionInfo {
            id: ConnectionId(NEXT.fetch_add(1, Ordering::Relaxed)),
            peer: stream.peer_addr().ok(),
        };
        tracing::debug!(connection = info.id.0, peer = ?info.peer, "connection opened");
        Ok(TrackedStream {
            inner: stream,
            info,
            closed: closed.clone(),
        })
    })
}
