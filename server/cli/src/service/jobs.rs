//! Work off the async runtime, with panics caught: on the shared rayon pool and awaited
//! (`on_rayon`), or on the calling thread (`caught`, for the rollout's own thread). This is the
//! one place a panic becomes an error value, `ServiceError::Panicked`, which `error` maps to a
//! status like any other; a panic never takes down the server.

use std::panic::{AssertUnwindSafe, catch_unwind};

use tokio::sync::oneshot;

use super::error::{PanicSite, ServiceError};

/// Runs `work` here; a panic becomes `ServiceError::Panicked` at `site`.
pub fn caught<R>(
    site: PanicSite,
    work: impl FnOnce() -> Result<R, ServiceError>,
) -> Result<R, ServiceError> {
    catch_unwind(AssertUnwindSafe(work)).unwrap_or_else(|panic| {
        Err(ServiceError::Panicked {
            site,
            message: panic_message(&panic),
        })
    })
}

/// Runs `work` on the rayon pool and waits for it without blocking the async runtime; a panic
/// becomes `ServiceError::Panicked` at `site`.
pub async fn on_rayon<R: Send + 'static>(
    threads: &rayon::ThreadPool,
    site: PanicSite,
    work: impl FnOnce() -> Result<R, ServiceError> + Send + 'static,
) -> Result<R, ServiceError> {
    let (tx, rx) = oneshot::channel();
    let job_site = site.clone();
    threads.spawn(move || {
        let _ = tx.send(caught(job_site, work));
    });
    rx.await.unwrap_or_else(|_| {
        Err(ServiceError::Panicked {
            site,
            message: "the worker dropped the job".into(),
        })
    })
}

fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_becomes_an_internal_error_naming_its_site() {
        let e = caught::<()>(PanicSite::Rollout, || panic!("boom")).unwrap_err();
        assert_eq!(e.to_string(), "the rollout panicked: boom");
        let e = caught::<()>(PanicSite::Pool("p1".into()), || panic!("at {}", 3)).unwrap_err();
        assert_eq!(
            e.to_string(),
            "the simulation of pool p1 panicked: at 3; the pool was closed"
        );
        let s: tonic::Status = e.into();
        assert_eq!(s.code(), tonic::Code::Internal);
        assert!(matches!(caught(PanicSite::BuildPool, || Ok(7)), Ok(7)));
    }
}
