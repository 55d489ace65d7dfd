//! The service's errors and the one place they become gRPC statuses. Every message names the
//! field, pool or env it is about, so a person can act on it; INVALID_ARGUMENT statuses also
//! carry a `google.rpc.BadRequest` detail whose field violation names the request field
//! (`actions`, `env_ids`, `options.max_obstacles`, ...), for programs.

use std::borrow::Cow;

use hcg_core::{AsyncError, CoreError};
use tonic::{Code, Status};
use tonic_types::{ErrorDetails, StatusExt};

/// Characters of an id that logs show ("pool-" and 8 hex digits, or a session's "sess-" and
/// 8): enough to follow a pool or a session through the log, far too few to use it.
const LOG_ID_CHARS: usize = 13;

/// The start of a pool id or session secret (or of what a client sent as one), for logs.
pub fn log_prefix(id: &str) -> &str {
    match id.char_indices().nth(LOG_ID_CHARS) {
        Some((cut, _)) => &id[..cut],
        None => id,
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("{field}: {reason}")]
    InvalidArgument { field: &'static str, reason: String },
    /// A pool option out of range (the core's `EnvConfig::validate`); `field` is the option's
    /// name in `PoolOptions`.
    #[error("options.{field} = {value}: {reason}")]
    InvalidOption {
        field: &'static str,
        value: String,
        reason: String,
    },
    /// Also for pools of other connections and sessions: ids must not tell which exist.
    #[error(
        "no pool {pool:?} on this connection or session (closed, timed out after being idle, \
         never created, or created on another connection or session)"
    )]
    UnknownPool { pool: String },
    #[error("{0}")]
    Exhausted(String),
    #[error("{0}")]
    Precondition(String),
    /// Work panicked (caught in `jobs`, the one place that catches panics).
    #[error("{site} panicked: {message}{}", .site.consequence())]
    Panicked { site: PanicSite, message: String },
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error(
        "this server needs a token: send `authorization: Bearer <token>` (the Python client \
         takes token= or HCG_TOKEN)"
    )]
    Unauthenticated,
    /// A call's `x-hcg-session` names no open session; `prefix` is the start of what it sent.
    #[error(
        "no open session {prefix:?} (the call's x-hcg-session): it expired after its ttl_s \
         without a call (and its pools were closed), was closed, was opened on a server that \
         has since restarted, or never existed; open a new one with OpenSession"
    )]
    UnknownSession { prefix: String },
    #[error("{0}")]
    Internal(String),
    #[error(transparent)]
    Core(#[from] CoreError),
    /// Asynchronous stepping's own refusals (the core's errors inside it become `Core`).
    #[error(transparent)]
    Async(AsyncError),
}

impl From<AsyncError> for ServiceError {
    fn from(e: AsyncError) -> Self {
        match e {
            AsyncError::Core(core) => Self::Core(core),
            AsyncError::Panicked { env, message } => Self::Panicked {
                site: PanicSite::Env(env),
                message,
            },
            other => Self::Async(other),
        }
    }
}

/// Where a panic was caught, for its message.
#[derive(Clone, Debug)]
pub enum PanicSite {
    /// A job on a client's pool (the pool is then closed).
    Pool(String),
    /// An env of a client's pool stepped asynchronously (the pool is then closed).
    Env(usize),
    BuildPool,
    Rollout,
}

impl std::fmt::Display for PanicSite {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Pool(id) => write!(f, "the simulation of pool {id}"),
            Self::Env(env) => write!(f, "the simulation of env {env}"),
            Self::BuildPool => f.write_str("building the pool"),
            Self::Rollout => f.write_str("the rollout"),
        }
    }
}

impl PanicSite {
    /// What the server did about it, as the message's tail.
    fn consequence(&self) -> &'static str {
        match self {
            Self::Pool(_) | Self::Env(_) => "; the pool was closed",
            Self::BuildPool | Self::Rollout => "",
        }
    }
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

impl ServiceError {
    /// The request field an INVALID_ARGUMENT error is about, as a BadRequest field violation
    /// names it (a path into the request message); None for other errors.
    pub fn bad_field(&self) -> Option<Cow<'static, str>> {
        match self {
            Self::InvalidArgument { field, .. } => Some(Cow::Borrowed(*field)),
            Self::InvalidOption { field, .. } | Self::Core(CoreError::Config { field, .. }) => {
                Some(Cow::Owned(format!("options.{field}")))
            }
            Self::Core(CoreError::NonFiniteAction { .. } | CoreError::ActionCount { .. }) => {
                Some(Cow::Borrowed("actions"))
            }
            Self::Core(CoreError::UnknownEnv { .. } | CoreError::DuplicateEnv { .. }) => {
                Some(Cow::Borrowed("env_ids"))
            }
            Self::Core(CoreError::State { source, .. }) if !source.is_incompatible() => {
                Some(Cow::Borrowed("states"))
            }
            Self::Core(CoreError::StateCount { .. }) => Some(Cow::Borrowed("states")),
            Self::Async(AsyncError::BatchSize { .. }) => Some(Cow::Borrowed("batch_size")),
            _ => None,
        }
    }
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        let code = match &e {
            ServiceError::InvalidArgument { .. } | ServiceError::InvalidOption { .. } => {
                Code::InvalidArgument
            }
            ServiceError::UnknownPool { .. } => Code::NotFound,
            ServiceError::Exhausted(_) => Code::ResourceExhausted,
            ServiceError::Precondition(_) => Code::FailedPrecondition,
            ServiceError::Panicked { .. } => Code::Internal,
            ServiceError::ShuttingDown => Code::Unavailable,
            ServiceError::Unauthenticated | ServiceError::UnknownSession { .. } => {
                Code::Unauthenticated
            }
            ServiceError::Internal(_) => Code::Internal,
            ServiceError::Async(e) => match e {
                AsyncError::BatchSize { .. } => Code::InvalidArgument,
                AsyncError::EnvInFlight { .. }
                | AsyncError::NotEnoughInFlight { .. }
                | AsyncError::Busy { .. } => Code::FailedPrecondition,
                AsyncError::Core(_) | AsyncError::Panicked { .. } => Code::Internal,
            },
            ServiceError::Core(core) => match core {
                CoreError::Config { .. }
                | CoreError::NonFiniteAction { .. }
                | CoreError::ActionCount { .. }
                | CoreError::UnknownEnv { .. }
                | CoreError::DuplicateEnv { .. } => Code::InvalidArgument,
                CoreError::State { source, .. } if source.is_incompatible() => {
                    Code::FailedPrecondition
                }
                CoreError::State { .. } | CoreError::StateCount { .. } => Code::InvalidArgument,
                CoreError::EpisodeOver { .. } | CoreError::NoEpisode { .. } => {
                    Code::FailedPrecondition
                }
                CoreError::SceneRejected { .. } => Code::Aborted,
                CoreError::Asset { .. }
                | CoreError::Compile { .. }
                | CoreError::Render(_)
                | CoreError::ThreadPool(_) => Code::Internal,
            },
        };
        let message = e.to_string();
        match e.bad_field() {
            Some(field) => {
                let details = ErrorDetails::with_bad_request_violation(field, message.clone());
                Status::with_error_details(code, message, details)
            }
            None => Status::new(code, message),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hcg_core::env_state::StateError;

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
        // A damaged state is the request's fault, one of another pool's options a mismatch.
        let state = |source| ServiceError::Core(CoreError::State { env: 1, source });
        let s: Status = state(StateError::Corrupted).into();
        assert_eq!(s.code(), Code::InvalidArgument);
        assert_eq!(violated_field(&s).as_deref(), Some("states"));
        let s: Status = state(StateError::Incompatible("num_points".into())).into();
        assert_eq!(s.code(), Code::FailedPrecondition);
        assert!(s.message().contains("env 1") && s.message().contains("incompatible"));
    }

    /// The field a BadRequest violation names, or None without one.
    fn violated_field(s: &Status) -> Option<String> {
        let details = s.get_error_details();
        let bad = details.bad_request()?;
        assert_eq!(bad.field_violations.len(), 1);
        assert_eq!(bad.field_violations[0].description, s.message());
        Some(bad.field_violations[0].field.clone())
    }

    #[test]
    fn invalid_arguments_name_their_field_in_a_bad_request_detail() {
        let s: Status = ServiceError::invalid("actions", "missing".into()).into();
        assert_eq!(violated_field(&s).as_deref(), Some("actions"));
        let s: Status = ServiceError::InvalidOption {
            field: "max_obstacles",
            value: "12".into(),
            reason: "at most 10".into(),
        }
        .into();
        assert_eq!(s.code(), Code::InvalidArgument);
        assert_eq!(s.message(), "options.max_obstacles = 12: at most 10");
        assert_eq!(violated_field(&s).as_deref(), Some("options.max_obstacles"));
        let s: Status = ServiceError::Core(CoreError::UnknownEnv { env: 9, size: 2 }).into();
        assert_eq!(violated_field(&s).as_deref(), Some("env_ids"));
        let s: Status = ServiceError::Core(CoreError::NonFiniteAction {
            env: 0,
            index: 1,
            value: f32::INFINITY,
        })
        .into();
        assert_eq!(violated_field(&s).as_deref(), Some("actions"));
        // Other codes carry no BadRequest.
        let s: Status = ServiceError::unknown_pool("p").into();
        assert_eq!(violated_field(&s), None);
        let s: Status = ServiceError::Exhausted("too many".into()).into();
        assert_eq!(violated_field(&s), None);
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
