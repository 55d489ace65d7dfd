//! A Rollout's own thread: it builds the rollout's pool, drives the core's expert rollouts on
//! the shared rayon threads, and streams each finished episode as a reply. Requests are checked
//! before it starts (`expert::rollout_params`, the budgets); its errors go through `error`
//! like any handler's.

use hcg_core::PoolConfig;
use hcg_core::expert::rollout::{RolloutParams, run_rollouts};
use tokio::sync::mpsc;
use tonic::Status;

use super::error::{PanicSite, ServiceError};
use super::expert::rollout_episode;
use super::jobs::caught;
use super::proto;
use super::runner::PoolRunner;

/// What a rollout's thread needs, all owned.
pub struct RolloutJob {
    pub cfg: PoolConfig,
    pub seeds: Vec<u64>,
    pub params: RolloutParams,
    /// The options the replies report.
    pub options: proto::PoolOptions,
    /// Builds the rollout's pool, whose envs step on the shared threads.
    pub runner: PoolRunner,
}

/// Starts the rollout on a thread of its own; episodes (then an error, if one ends it) arrive
/// on `tx`. `held` (a memory reservation, the connection's activity) lives until it ends.
pub fn spawn_rollout<H: Send + 'static>(
    job: RolloutJob,
    tx: mpsc::Sender<Result<proto::RolloutResponse, Status>>,
    held: H,
) -> Result<(), ServiceError> {
    std::thread::Builder::new()
        .name("hcg-rollout".into())
        .spawn(move || {
            let _held = held;
            if let Err(e) = caught(PanicSite::Rollout, || run(job, &tx)) {
                let status = Status::from(e);
                tracing::warn!(error = %status.message(), "rollout failed");
                let _ = tx.blocking_send(Err(status));
            }
            tracing::info!("rollout finished");
        })
        .map(|_| ())
        .map_err(|e| ServiceError::Internal(format!("starting the rollout thread: {e}")))
}

fn run(
    job: RolloutJob,
    tx: &mpsc::Sender<Result<proto::RolloutResponse, Status>>,
) -> Result<(), ServiceError> {
    let num_points = job.cfg.env.num_points;
    let batch_size = job.cfg.num_envs;
    let mut pool = job.runner.build_pool_here(job.cfg, batch_size)?;
    run_rollouts(pool.pool_mut()?, &job.seeds, &job.params, |episode| {
        let reply = rollout_episode(episode, num_points, &job.options);
        // A client that went away stops the rollout.
        tx.blocking_send(Ok(reply)).is_ok()
    })?;
    Ok(())
}
