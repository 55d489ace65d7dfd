//! The service's pools at work and at their end: a job on a client's pool (exclusive, on the
//! shared rayon pool, a panic closing that pool only), building a pool off the async threads,
//! and freeing pools (closed, idle, disconnected, shutdown). No request types here.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use hcg_core::{EnvPool, PoolConfig};

use super::connection::ConnectionInfo;
use super::error::{PanicSite, ServiceError};
use super::jobs::on_rayon;
use super::proto;
use super::registry::{PoolEntry, log_prefix};
use super::simulator::SimulatorService;
use super::teardown::{LivePool, LivePools};

impl SimulatorService {
    /// Runs `work` on the pool with exclusive access to it; a panic closes that pool only.
    /// `work` also gets the images the pool's replies carry.
    pub(super) async fn with_pool<R: Send + 'static>(
        &self,
        entry: Arc<PoolEntry>,
        work: impl FnOnce(&mut LivePool, &[proto::ImageKind]) -> Result<R, ServiceError>
        + Send
        + 'static,
    ) -> Result<R, ServiceError> {
        let in_use = entry.begin_use();
        let mut pool = entry.pool.clone().lock_owned().await;
        let images = entry.step_images.clone();
        let id = entry.id.clone();
        // The job holds the entry, so that when the pool was closed meanwhile, the pool is
        // freed on the rayon thread, not on an async one.
        let result = on_rayon(&self.threads, PanicSite::Pool(id.clone()), move || {
            let _held = (entry, in_use);
            work(&mut pool, &images)
        })
        .await;
        if let Err(ServiceError::Panicked { message, .. }) = &result {
            tracing::error!(pool = log_prefix(&id), %message, "simulation panicked; closing the pool");
            self.registry.discard(&id);
        }
        result
    }

    /// Builds a pool on the rayon threads (MuJoCo models and GL contexts take a while),
    /// counted by `live` until it is freed.
    pub(super) async fn build_pool(&self, cfg: PoolConfig) -> Result<LivePool, ServiceError> {
        let (threads, deps, live) = (
            self.threads.clone(),
            self.deps_dir.clone(),
            self.live.clone(),
        );
        on_rayon(&self.threads, PanicSite::BuildPool, move || {
            build_live_pool(cfg, &deps, threads, &live)
        })
        .await
    }

    fn close(&self, entry: Arc<PoolEntry>, why: &str) {
        tracing::info!(
            pool = entry.log_id(),
            envs = entry.num_envs,
            reason = why,
            "pool closed"
        );
        // Freeing MuJoCo models and GL contexts takes a while; keep it off the async threads.
        // `live` counts the pool until it is freed, wherever that happens.
        self.threads.spawn(move || drop(entry));
    }

    /// Closes a pool its owner asked to close.
    pub(super) fn close_by_client(&self, entry: Arc<PoolEntry>) {
        self.close(entry, "closed by client");
    }

    /// Frees the pools a closed connection created.
    pub fn connection_closed(&self, conn: &ConnectionInfo) {
        tracing::debug!(connection = conn.id.0, peer = ?conn.peer, "connection closed");
        for entry in self.registry.remove_owned_by(conn.id) {
            self.close(entry, "client disconnected");
        }
    }

    /// Frees pools left idle past the timeout.
    pub fn reap_idle(&self) {
        for entry in self.registry.remove_idle(Instant::now()) {
            self.close(entry, "idle timeout");
        }
    }

    /// Frees every pool (shutdown); `live` then says when they are gone.
    pub fn close_all(&self) -> usize {
        let pools = self.registry.remove_all();
        let n = pools.len();
        for entry in pools {
            self.close(entry, "server stopping");
        }
        n
    }
}

/// A pool on the shared threads, counted by `live` until it is freed.
pub(super) fn build_live_pool(
    cfg: PoolConfig,
    deps_dir: &Path,
    threads: Arc<rayon::ThreadPool>,
    live: &Arc<LivePools>,
) -> Result<LivePool, ServiceError> {
    Ok(live.track(EnvPool::with_thread_pool(cfg, deps_dir, threads)?))
}
