//! The service's errors and the one place they become gRPC statuses. Every message names the
//! field, pool or env it is about, so a person can act on it.

use hcg_core::CoreError;
use tonic::{Code, Status};

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("{field}: {reason}")]
    InvalidArgument { field: &'static str, reason: String },
    /// Also for pools of other connections: ids must not tell which exist.
    #[error(
        "no pool {pool:?} on this connection (closed, timed out after being idle, never \
         created, or created on another connection)"
    )]
    UnknownPool { pool: String },
    #[error("{0}")]
    Exhausted(String),
    #[error("{0}")]
    Precondition(String),
    #[error("the simulation of pool {pool} panicked: {message}; the pool was closed")]
    Panicked { pool: String, message: String },
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error(
        "this server needs a token: send `authorization: Bearer <token>` (the Python client \
         takes token= or HCG_TOKEN)"
    )]
    Unauthenticated,
    #[error("{0}")]
    Internal(String),
    #[error(transparent)]
    Core(#[from] CoreError),
}

impl ServiceError {
    pub fn invalid(field: &'static str, reason: String) -> Self {
        Self::InvalidArgument { field, reason }
    }

    pub fn unknown_pool(id: &str) -> Self {
        Self::UnknownPool { pool: echo(id) }
    }
}

/// A client's value as an error message may quote it: at most `ECHO_CHARS` characters, so a
/// huge value cannot overflow the client's header limit (statuses travel in headers).
pub fn echo(value: &str) -> String {
    const ECHO_CHARS: usize = 64;
    match value.char_indices().nth(ECHO_CHARS) {
        None => value.to_string(),
        Some((cut, _)) => format!("{}... ({} bytes)", &value[..cut], value.len()),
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
            ServiceError::Unauthenticated => Code::Unauthenticated,
            ServiceError::Internal(_) => Code::Internal,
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

    #[test]
    fn echoed_values_are_capped() {
        assert_eq!(echo("pool-12"), "pool-12");
        let huge = "x".repeat(1 << 20);
        let s: Status = ServiceError::unknown_pool(&huge).into();
        assert!(s.message().len() < 300, "{}", s.message().len());
        assert!(s.message().contains("(1048576 bytes)"));
        // Cuts fall between characters.
        assert!(echo(&"é".repeat(100)).starts_with(&"é".repeat(64)));
    }
}
