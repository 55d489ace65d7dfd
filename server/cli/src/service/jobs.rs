//! Work on the shared rayon pool, awaited without blocking the async runtime; a panic in it
//! becomes an error value instead of taking down the server.

use std::panic::{AssertUnwindSafe, catch_unwind};

use tokio::sync::oneshot;

use super::error::ServiceError;

/// How a job on the rayon pool failed.
pub enum JobError {
    /// The work refused the request (bad input, or a core error).
    Refused(ServiceError),
    /// The work panicked; the message says where.
    Panicked(String),
}

/// Runs `work` on the rayon pool and waits for it without blocking the async runtime. A panic
/// becomes an error instead of taking down the server.
pub async fn on_rayon<R: Send + 'static>(
    threads: &rayon::ThreadPool,
    work: impl FnOnce() -> Result<R, ServiceError> + Send + 'static,
) -> Result<R, JobError> {
    let (tx, rx) = oneshot::channel();
    threads.spawn(move || {
        let _ = tx.send(catch_unwind(AssertUnwindSafe(work)));
    });
    match rx.await {
        Ok(Ok(result)) => result.map_err(JobError::Refused),
        Ok(Err(panic)) => Err(JobError::Panicked(panic_message(&panic))),
        Err(_) => Err(JobError::Panicked("the worker dropped the job".into())),
    }
}

pub fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}
