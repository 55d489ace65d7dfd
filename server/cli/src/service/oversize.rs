//! tonic answers a message past its size limits (a request past `--max-request-mb`, or a reply
//! past the backstop above `--max-reply-mb`) with OUT_OF_RANGE; to a client that is a limit of
//! the server, so this wrapper around the service says RESOURCE_EXHAUSTED instead, in the
//! response headers (trailers-only replies) and in the trailers.

use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll, ready};

use http::HeaderMap;
use http_body::Frame;
use tonic::body::Body;
use tonic::server::NamedService;
use tower_service::Service;

/// The service `S` with over-size statuses turned into RESOURCE_EXHAUSTED.
#[derive(Clone)]
pub struct OversizeAsExhausted<S>(pub S);

impl<S: NamedService> NamedService for OversizeAsExhausted<S> {
    const NAME: &'static str = S::NAME;
}

impl<S, B> Service<http::Request<Body>> for OversizeAsExhausted<S>
where
    S: Service<http::Request<Body>, Response = http::Response<B>, Error = Infallible>,
    S::Future: Send + 'static,
    B: http_body::Body<Data = bytes::Bytes> + Unpin + Send + 'static,
    B::Error: Into<Box<dyn std::error::Error + Send + Sync>>,
{
    type Response = http::Response<Body>;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Infallible>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.0.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<Body>) -> Self::Future {
        let reply = self.0.call(req);
        Box::pin(async move {
            let mut reply = reply.await?;
            remap(reply.headers_mut());
            Ok(reply.map(|body| Body::new(Remapped(body))))
        })
    }
}

/// A reply body whose trailers are remapped.
struct Remapped<B>(B);

impl<B: http_body::Body + Unpin> http_body::Body for Remapped<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let mut frame = ready!(Pin::new(&mut self.0).poll_frame(cx));
        if let Some(Ok(f)) = &mut frame
            && let Some(trailers) = f.trailers_mut()
        {
            remap(trailers);
        }
        Poll::Ready(frame)
    }

    fn is_end_stream(&self) -> bool {
        self.0.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.0.size_hint()
    }
}

/// OUT_OF_RANGE for a message past tonic's limits becomes RESOURCE_EXHAUSTED.
fn remap(headers: &mut HeaderMap) {
    let over_size = headers.get("grpc-status").is_some_and(|s| s == "11")
        && headers.get("grpc-message").is_some_and(|m| {
            let m = m.as_bytes();
            // tonic's wording, percent-encoded as grpc-message is, or not.
            [&b"too%20large"[..], b"too large"]
                .iter()
                .any(|needle| m.windows(needle.len()).any(|w| w == *needle))
        });
    if over_size {
        headers.insert("grpc-status", http::HeaderValue::from_static("8"));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(code: &str, message: &'static str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert("grpc-status", code.parse().unwrap());
        h.insert("grpc-message", http::HeaderValue::from_static(message));
        h
    }

    #[test]
    fn only_over_size_out_of_range_becomes_resource_exhausted() {
        let mut h = status(
            "11",
            "Error,%20decoded%20message%20length%20too%20large:%20found%209%20bytes",
        );
        remap(&mut h);
        assert_eq!(h["grpc-status"], "8");
        let mut other = status("11", "step%20out%20of%20range");
        remap(&mut other);
        assert_eq!(other["grpc-status"], "11");
        let mut fine = status("0", "");
        remap(&mut fine);
        assert_eq!(fine["grpc-status"], "0");
    }
}
