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
    State {
        env: usize,
        source: crate::env_state::StateError,
    },
    #[error("expected {expected} states (one per env), got {got}")]
    StateCount { expected: usize, got: usize },
    #[error("rendering: {0}")]
    Render(String),
    #[error("building the rayon pool: {0}")]
    ThreadPool(String),
}
