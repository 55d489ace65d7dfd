//! The pool runner the service owns: a job on a client's pool (exclusive, on the shared rayon
//! pool, a panic closing that pool only), building a pool off the async threads, and freeing
//! pools (closed, idle, disconnected, their session ended, shutdown). The handlers call it; it knows no request
//! types and no handler.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use hcg_core::{AsyncPool, EnvPool, PoolConfig};

use super::connection::ConnectionInfo;
use super::error::{PanicSite, ServiceError, log_prefix};
use super::jobs::on_rayon;
use super::proto;
use super::registry::{PoolEntry, Registry};
use super::session::SessionId;
use super::teardown::{LivePool, LivePools};

/// Runs the service's pools on the one shared rayon pool. Cheap to clone (a rollout's thread
/// holds one).
#[derive(Clone)]
pub struct PoolRunner {
    registry: Arc<Registry>,
    /// The one rayon pool every env of every client is stepped on.
    threads: Arc<rayon::ThreadPool>,
    deps_dir: PathBuf,
    /// Every pool in memory, open or being freed: shutdown waits for them.
    live: Arc<LivePools>,
}

impl PoolRunner {
    pub fn new(
        registry: Arc<Registry>,
        threads: rayon::ThreadPool,
        deps_dir: PathBuf,
        live: Arc<LivePools>,
    ) -> Self {
        Self {
            registry,
            threads: Arc::new(threads),
            deps_dir,
            live,
        }
    }

    /// Threads of the shared rayon pool.
    pub fn num_threads(&self) -> usize {
        self.threads.current_num_threads()
    }

    /// Runs `work` on the pool with exclusive access to it; a panic closes that pool only.
    /// `work` also gets the images the pool's replies carry. Refused while envs of the pool
    /// are in flight (sent asynchronously and not received).
    pub async fn with_pool<R: Send + 'static>(
        &self,
        entry: Arc<PoolEntry>,
        work: impl FnOnce(&mut EnvPool, &[proto::ImageKind]) -> Result<R, ServiceError> + Send + 'static,
    ) -> Result<R, ServiceError> {
        let in_use = entry.begin_use();
        let mut pool = entry.pool.clone().lock_owned().await;
        let images = entry.step_images.clone();
        let id = entry.id.clone();
        // The job holds the entry, so that when the pool was closed meanwhile, the pool is
        // freed on the rayon thread, not on an async one.
        let result = on_rayon(&self.threads, PanicSite::Pool(id.clone()), move || {
            let _held = (entry, in_use);
            work(pool.pool_mut()?, &images)
        })
        .await;
        self.discard_if_panicked(&id, &result);
        result
    }

    /// Runs `work` on the pool's async side right here, on the calling (async) thread: it only
    /// starts envs or takes finished ones back, never steps one, so it does not wait for a
    /// rayon thread behind the envs it would start. A panic of an env closes the pool.
    pub async fn with_async<R>(
        &self,
        entry: &Arc<PoolEntry>,
        work: impl FnOnce(&mut AsyncPool, &[proto::ImageKind]) -> Result<R, ServiceError>,
    ) -> Result<R, ServiceError> {
        let _in_use = entry.begin_use();
        let mut pool = entry.pool.lock().await;
        let result = work(&mut pool, &entry.step_images);
        drop(pool);
        self.discard_if_panicked(&entry.id, &result);
        result
    }

    /// Lets go of a handler's hold on a pool off the async threads: when that hold is the last
    /// (the pool was closed meanwhile), freeing it waits for its envs in flight.
    pub fn release(&self, entry: Arc<PoolEntry>) {
        self.threads.spawn(move || drop(entry));
    }

    fn discard_if_panicked<R>(&self, id: &str, result: &Result<R, ServiceError>) {
        if let Err(ServiceError::Panicked { message, .. }) = result {
            tracing::error!(pool = log_prefix(id), %message, "simulation panicked; closing the pool");
            self.registry.discard(id);
        }
    }

    /// Builds a pool on the rayon threads (MuJoCo models and GL contexts take a while),
    /// counted by `live` until it is freed; `batch_size` envs per asynchronous receive.
    pub async fn build_pool(
        &self,
        cfg: PoolConfig,
        batch_size: usize,
    ) -> Result<LivePool, ServiceError> {
        let runner = self.clone();
        on_rayon(&self.threads, PanicSite::BuildPool, move || {
            runner.build_pool_here(cfg, batch_size)
        })
        .await
    }

    /// Builds a pool on the calling thread (a rollout's own), counted by `live` until it is
    /// freed; its envs step on the shared threads.
    pub fn build_pool_here(
        &self,
        cfg: PoolConfig,
        batch_size: usize,
    ) -> Result<LivePool, ServiceError> {
        let pool = EnvPool::with_thread_pool(cfg, &self.deps_dir, self.threads.clone())?;
        Ok(self.live.track(AsyncPool::new(pool, batch_size)?))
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
    pub fn close_by_client(&self, entry: Arc<PoolEntry>) {
        self.close(entry, "closed by client");
    }

    /// Frees the pools a closed connection created.
    pub fn connection_closed(&self, conn: &ConnectionInfo) {
        tracing::debug!(connection = conn.id.0, peer = ?conn.peer, "connection closed");
        for entry in self.registry.remove_owned_by(conn.id) {
            self.close(entry, "client disconnected");
        }
    }

    /// Frees the pools of a session that expired or was closed (`why`); returns how many.
    pub fn session_ended(&self, session: SessionId, why: &str) -> usize {
        let pools = self.registry.remove_session(session);
        let n = pools.len();
        for entry in pools {
            self.close(entry, why);
        }
        n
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
