//! The StepStream loop: each request on the stream is stepped like a Step call, in order, with
//! two replies in flight so the client can keep a request queued while one is stepped. The
//! first error ends the stream (after the client hears it).

use std::future::Future;

use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Status, Streaming};

use super::error::{ServiceError, echo, log_prefix};
use super::proto;

/// Answers each request of `inbound` with `step` (the Step handler's own work), in order.
pub fn step_stream<F, Fut>(
    mut inbound: Streaming<proto::StepRequest>,
    step: F,
) -> ReceiverStream<Result<proto::StepResponse, Status>>
where
    F: Fn(proto::StepRequest) -> Fut + Send + 'static,
    Fut: Future<Output = Result<proto::StepResponse, ServiceError>> + Send,
{
    let (tx, rx) = mpsc::channel(2);
    tokio::spawn(async move {
        loop {
            let req = match inbound.next().await {
                Some(Ok(req)) => req,
                // A request tonic could not read (too large, say): the client hears why. A
                // message that is not a StepRequest (tonic's decoder says INTERNAL) is the
                // client's: INVALID_ARGUMENT, as for any bad request.
                Some(Err(status)) => {
                    let status = if status.code() == tonic::Code::Internal {
                        Status::invalid_argument(format!(
                            "a message on this stream is not a StepRequest: {}",
                            status.message()
                        ))
                    } else {
                        status
                    };
                    let _ = tx.send(Err(status)).await;
                    break;
                }
                // The client finished the stream, or went away.
                None => break,
            };
            // Errors quote the id as `echo` writes it; logs show only its start.
            let quoted = echo(&req.pool_id);
            let pool = log_prefix(&quoted).to_string();
            let reply = step(req).await.map_err(|e| {
                let error = e.to_string().replace(&quoted, &pool);
                tracing::warn!(%pool, %error, "stream step refused");
                Status::from(e)
            });
            let failed = reply.is_err();
            if tx.send(reply).await.is_err() || failed {
                break;
            }
        }
    });
    ReceiverStream::new(rx)
}
