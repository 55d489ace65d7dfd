//! The service's errors and the one place they become gRPC statuses. Every message names the
//! field, pool or env it is about, so a person can act on it.

use hcg_core::CoreError;
use tonic::{Code, Status};

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("{field}: {reason}")]
    InvalidArgument { field: &'static str, reason: String },
    #[error("no pool {pool:?} (closed, timed out after being idle, or never created)")]
    UnknownPool { pool: String },
    #[error("{0}")]
    Exhausted(String),
    #[error("{0}")]
    Precondition(String),
    #[error("the simulation of pool {pool} panicked: {message}; the pool was closed")]
    Panicked { pool: String, message: String },
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error(transparent)]
    Core(#[from] CoreError),
}

impl ServiceError {
    pub fn invalid(field: &'static str, reason: String) -> Self {
        Self::InvalidArgument { field, reason }
    }
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        let code = match &e {
            ServiceError::InvalidArgument { .. } => Code::InvalidArgument,
            ServiceError::UnknownPool { .. } => Code::NotFound,
            ServiceError::Exhausted(_) => Code::ResourceExhausted,
            ServiceError::Precondition(_) => Code::FailedPrecondition,
            ServiceError::Panicked { .. } => Code::Internal,
            ServiceError::ShuttingDown => Code::Unavailable,
            ServiceError::Core(core) => match core {
                CoreError::Config { .. }
                | CoreError::NonFiniteAction { .. }
                | CoreError::ActionCount { .. }
                | CoreError::UnknownEnv { .. } => Code::InvalidArgument,
                CoreError::EpisodeOver { .. } => Code::FailedPrecondition,
                CoreError::SceneRejected { .. } => Code::Aborted,
                CoreError::Asset { .. }
                | CoreError::Compile { .. }
                | CoreError::Render(_)
                | CoreError::ThreadPool(_) => Code::Internal,
            },
        };
        Status::new(code, e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_follow_the_design() {
        let s: Status = ServiceError::Core(CoreError::NonFiniteAction {
            env: 2,
            index: 4,
            value: f32::NAN,
        })
        .into();
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(s.message().contains("env 2") && s.message().contains("action[4]"));
        let s: Status = ServiceError::UnknownPool { pool: "p9".into() }.into();
        assert_eq!(s.code(), Code::NotFound);
        let s: Status = ServiceError::Core(CoreError::EpisodeOver { env: 0 }).into();
        assert_eq!(s.code(), Code::FailedPrecondition);
    }
}
