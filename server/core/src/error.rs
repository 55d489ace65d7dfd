//! The one error type of the simulation core. A physics instability is not an error:
//! it ends the episode with `Termination::Unstable`.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    #[error("asset {path}: {reason}")]
    Asset { path: PathBuf, reason: String },
    #[error("invalid config: {field} = {value}: {reason}")]
    Config {
        field: &'static str,
        value: String,
        reason: String,
    },
    #[error("env {env}: action[{index}] is {value}, not a finite number")]
    NonFiniteAction {
        env: usize,
        index: usize,
        value: f32,
    },
    #[error("expected {expected} actions (one per env), got {got}")]
    ActionCount { expected: usize, got: usize },
    #[error("env {env}: the episode is over; reset it before stepping")]
    EpisodeOver { env: usize },
    #[error("env id {env} out of range for a pool of {size}")]
    UnknownEnv { env: usize, size: usize },
    #[error("env id {env} is listed twice")]
    DuplicateEnv { env: usize },
    #[error("MuJoCo could not compile the scene (seed {seed}): {message}")]
    Compile { seed: u64, message: String },
    #[error("no valid scene after {attempts} attempts (seed {seed}); last rejection: {last}")]
    SceneRejected {
        seed: u64,
        attempts: usize,
        last: String,
    },
    #[error("env {env} has no episode yet: reset it first")]
    NoEpisode { env: usize },
    /// A saved env state refused (`env_state`): malformed, or from an incompatible pool.
    #[error("env {env}: {source}")]
    State { env: usize, source: StateError },
    #[error("expected {expected} states (one per env), got {got}")]
    StateCount { expected: usize, got: usize },
    #[error("rendering: {0}")]
    Render(String),
    #[error("building the rayon pool: {0}")]
    ThreadPool(String),
}

/// Why a saved env state (`env_state`) was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StateError {
    #[error("not an env state: it does not start with the magic bytes HCGSTATE")]
    BadMagic,
    #[error("env state format version {found}, but this server reads version {reads} only")]
    Version { found: u32, reads: u32 },
    #[error("env state truncated: {got} bytes where its header promises {want}")]
    Truncated { got: usize, want: usize },
    #[error("env state corrupted: its checksum does not match its bytes")]
    Corrupted,
    #[error("env state malformed: {0}")]
    Malformed(String),
    /// The blob is sound but comes from a pool whose env options (or server build) differ.
    #[error(
        "env state from an incompatible pool: {0} (restore into a pool created with the same \
         options, on a server of the same version)"
    )]
    Incompatible(String),
}

impl StateError {
    /// A sound blob from a pool of other options (FAILED_PRECONDITION, not INVALID_ARGUMENT).
    pub fn is_incompatible(&self) -> bool {
        matches!(self, Self::Incompatible(_))
    }
}
