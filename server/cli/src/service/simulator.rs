//! The gRPC handlers. Each one finds the caller's pool, checks the request (its reply's size and
//! its memory included) before any work, runs the work on the shared rayon pool (never on
//! tokio's threads), and converts the result; the rules live in the core.

use std::collections::HashSet;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use hcg_core::{EnvConfig, EnvPool};
use tokio::sync::mpsc;
use tokio_stream::{Stream, StreamExt, wrappers::ReceiverStream};
use tonic::{Request, Response, Status, Streaming};

use super::budget::{self, mb};
use super::connection::{ConnectionId, ConnectionInfo, connection_of};
use super::error::{ServiceError, echo};
use super::expert;
use super::jobs::{JobError, on_rayon, panic_message};
use super::options::{image_kinds, pool_config, pool_options, step_images};
// The generated trait is named after the proto service, as this struct is.
use super::proto::{self, simulator_service_server::SimulatorService as SimulatorRpc};
use super::registry::{PoolEntry, Registry, log_prefix};
use super::reply::{batch_response, env_ids, render_images, require_scenes};
use super::teardown::{LivePool, LivePools};
use super::tensor;

pub struct SimulatorService {
    pub registry: Arc<Registry>,
    /// The one rayon pool every env of every client is stepped on.
    pub threads: Arc<rayon::ThreadPool>,
    pub defaults: EnvConfig,
    pub deps_dir: PathBuf,
    /// Every pool in memory, open or being freed: shutdown waits for them.
    pub live: Arc<LivePools>,
}

fn caller<T>(req: &Request<T>) -> Option<ConnectionId> {
    connection_of(req).map(|c| c.id)
}

/// "a pool of 8 envs at image_size = 224 with options.images [DEPTH]", for messages.
fn describe_pool(num_envs: usize, env: &EnvConfig, images: &[proto::ImageKind]) -> String {
    format!(
        "a pool of {num_envs} envs at image_size = {} and num_points = {} with options.images {}",
        env.image_size,
        env.num_points,
        budget::kind_names(images)
    )
}

impl SimulatorService {
    /// Runs `work` on the pool with exclusive access to it; a panic closes that pool only.
    /// `work` also gets the images the pool's replies carry.
    async fn with_pool<R: Send + 'static>(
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
        let result = on_rayon(&self.threads, move || {
            let _held = (entry, in_use);
            work(&mut pool, &images)
        })
        .await;
        match result {
            Ok(r) => Ok(r),
            Err(JobError::Refused(e)) => Err(e),
            Err(JobError::Panicked(message)) => {
                tracing::error!(pool = log_prefix(&id), %message, "simulation panicked; closing the pool");
                self.registry.discard(&id);
                Err(ServiceError::Panicked { pool: id, message })
            }
        }
    }

    async fn step(
        &self,
        req: proto::StepRequest,
        caller: Option<ConnectionId>,
    ) -> Result<proto::StepResponse, ServiceError> {
        let started = Instant::now();
        let entry = self.registry.get(&req.pool_id, caller)?;
        self.with_pool(entry, move |pool, images| {
            let actions = tensor::decode_actions(req.actions.as_ref(), pool.len())?;
            let grasp = tensor::decode_grasp(req.grasp.as_ref(), pool.len())?;
            pool.step(&actions, grasp.as_deref())?;
            batch_response(pool, images, started)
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

type StepStream = Pin<Box<dyn Stream<Item = Result<proto::StepResponse, Status>> + Send>>;

#[tonic::async_trait]
impl SimulatorRpc for Arc<SimulatorService> {
    async fn get_server_info(
        &self,
        _req: Request<proto::GetServerInfoRequest>,
    ) -> Result<Response<proto::GetServerInfoResponse>, Status> {
        let usage = self.registry.usage();
        let limits = &self.registry.limits;
        let defaults = hcg_core::PoolConfig {
            env: self.defaults.clone(),
            ..Default::default()
        };
        Ok(Response::new(proto::GetServerInfoResponse {
            server_version: env!("CARGO_PKG_VERSION").into(),
            api_version: "hcg.v1".into(),
            mujoco_version: super::mujoco_version(),
            threads: self.threads.current_num_threads() as u32,
            max_envs_per_pool: limits.max_envs_per_pool as u32,
            max_envs_total: limits.max_envs_total as u32,
            envs_in_use: usage.envs as u32,
            pools_open: usage.pools as u32,
            idle_timeout_s: limits.idle_timeout.as_secs_f64(),
            default_options: Some(pool_options(&defaults, &[])),
            max_translation_m: self.defaults.max_translation_m,
            max_rotation_rad: self.defaults.max_rotation_rad,
            image_kinds: ["rgb", "depth", "labels", "overview"]
                .map(String::from)
                .to_vec(),
            max_reply_mb: mb(limits.bytes.max_reply_bytes),
            max_memory_mb: mb(limits.bytes.max_memory_bytes),
            memory_in_use_mb: mb(usage.bytes),
        }))
    }

    async fn create_pool(
        &self,
        req: Request<proto::CreatePoolRequest>,
    ) -> Result<Response<proto::CreatePoolResponse>, Status> {
        let owner = connection_of(&req).cloned();
        // Building a pool is activity: the connection must not idle out meanwhile.
        let _building = owner.as_ref().map(|c| c.activity.hold());
        let req = req.into_inner();
        let limits = &self.registry.limits;
        let cfg = pool_config(&req, &self.defaults, limits)?;
        let images = step_images(req.options.as_ref())?;
        let what = describe_pool(cfg.num_envs, &cfg.env, &images);
        budget::check_reply(
            budget::step_reply_bytes(cfg.num_envs, &cfg.env, &images),
            &limits.bytes,
            &format!("each Reset and Step reply of {what}"),
        )?;
        let reservation =
            self.registry
                .reserve(cfg.num_envs, budget::pool_bytes(&cfg, &images), &what)?;
        let (threads, deps, live) = (
            self.threads.clone(),
            self.deps_dir.clone(),
            self.live.clone(),
        );
        let built = on_rayon(&self.threads, move || {
            Ok(live.track(EnvPool::with_thread_pool(cfg, &deps, threads)?))
        })
        .await;
        let pool = match built {
            Ok(pool) => pool,
            Err(JobError::Refused(e)) => return Err(e.into()),
            Err(JobError::Panicked(message)) => {
                return Err(ServiceError::Internal(format!(
                    "building the pool panicked: {message}"
                ))
                .into());
            }
        };
        let intrinsics = *pool.env(0).expect("pools have envs").intrinsics();
        let options = pool_options(pool.config(), &images);
        let entry = self
            .registry
            .insert(reservation, pool, owner.as_ref(), images)?;
        tracing::info!(
            pool = entry.log_id(),
            envs = entry.num_envs,
            seed = req.seed,
            memory_mb = mb(entry.bytes),
            connection = owner.map(|c| c.id.0),
            "pool created"
        );
        Ok(Response::new(proto::CreatePoolResponse {
            pool_id: entry.id.clone(),
            num_envs: entry.num_envs as u32,
            options: Some(options),
            fx: intrinsics.fx,
            fy: intrinsics.fy,
            cx: intrinsics.cx,
            cy: intrinsics.cy,
        }))
    }

    async fn close_pool(
        &self,
        req: Request<proto::ClosePoolRequest>,
    ) -> Result<Response<proto::ClosePoolResponse>, Status> {
        let caller = caller(&req);
        let entry = self.registry.remove(&req.into_inner().pool_id, caller)?;
        self.close(entry, "closed by client");
        Ok(Response::new(proto::ClosePoolResponse {}))
    }

    async fn reset(
        &self,
        req: Request<proto::ResetRequest>,
    ) -> Result<Response<proto::StepResponse>, Status> {
        let caller = caller(&req);
        let req = req.into_inner();
        let started = Instant::now();
        let entry = self.registry.get(&req.pool_id, caller)?;
        let reply = self
            .with_pool(entry, move |pool, images| {
                let ids = if req.env_ids.is_empty() {
                    Vec::new()
                } else {
                    env_ids(&req.env_ids, pool.len())?
                };
                let expected = if ids.is_empty() {
                    pool.len()
                } else {
                    ids.len()
                };
                if !req.seeds.is_empty() && req.seeds.len() != expected {
                    return Err(ServiceError::invalid(
                        "seeds",
                        format!(
                            "{} seeds for {expected} envs: give one per env reset, or none",
                            req.seeds.len()
                        ),
                    ));
                }
                let seeds = (!req.seeds.is_empty()).then_some(req.seeds.as_slice());
                pool.reset(&ids, seeds)?;
                batch_response(pool, images, started)
            })
            .await?;
        Ok(Response::new(reply))
    }

    async fn step(
        &self,
        req: Request<proto::StepRequest>,
    ) -> Result<Response<proto::StepResponse>, Status> {
        let caller = caller(&req);
        Ok(Response::new(
            SimulatorService::step(self, req.into_inner(), caller).await?,
        ))
    }

    type StepStreamStream = StepStream;

    async fn step_stream(
        &self,
        req: Request<Streaming<proto::StepRequest>>,
    ) -> Result<Response<StepStream>, Status> {
        let caller = caller(&req);
        let mut inbound = req.into_inner();
        // Two replies in flight let the client keep a request queued while one is stepped.
        let (tx, rx) = mpsc::channel(2);
        let service = self.clone();
        tokio::spawn(async move {
            loop {
                let req = match inbound.next().await {
                    Some(Ok(req)) => req,
                    // A request tonic could not read (too large, say): the client hears why.
                    Some(Err(status)) => {
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                    // The client finished the stream, or went away.
                    None => break,
                };
                // Errors quote the id as `echo` writes it; logs show only its start.
                let quoted = echo(&req.pool_id);
                let pool = log_prefix(&quoted).to_string();
                let reply = SimulatorService::step(&service, req, caller)
                    .await
                    .map_err(|e| {
                        let error = e.to_string().replace(&quoted, &pool);
                        tracing::warn!(%pool, %error, "stream step refused");
                        Status::from(e)
                    });
                let failed = reply.is_err();
                if tx.send(reply).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn plan(
        &self,
        req: Request<proto::PlanRequest>,
    ) -> Result<Response<proto::PlanResponse>, Status> {
        let caller = caller(&req);
        let req = req.into_inner();
        let params = expert::planner_params(req.time_budget_s)?;
        let entry = self.registry.get(&req.pool_id, caller)?;
        let plans = self
            .with_pool(entry, move |pool, _| {
                let ids = env_ids(&req.env_ids, pool.len())?;
                require_scenes(pool, &ids)?;
                let plans = pool.plan_expert(&ids, &params)?;
                Ok(ids
                    .iter()
                    .zip(plans)
                    .map(|(&i, p)| expert::env_plan(i, p))
                    .collect())
            })
            .await?;
        Ok(Response::new(proto::PlanResponse { plans }))
    }

    type RolloutStream = Pin<Box<dyn Stream<Item = Result<proto::RolloutResponse, Status>> + Send>>;

    async fn rollout(
        &self,
        req: Request<proto::RolloutRequest>,
    ) -> Result<Response<Self::RolloutStream>, Status> {
        // A running rollout is activity: its connection must not idle out meanwhile.
        let hold = connection_of(&req).map(|c| c.activity.hold());
        let req = req.into_inner();
        if req.scene_seeds.is_empty() || req.scene_seeds.len() > 1_000_000 {
            return Err(ServiceError::invalid(
                "scene_seeds",
                format!("{} seeds: give 1 to 1000000", req.scene_seeds.len()),
            )
            .into());
        }
        let mut seen = HashSet::with_capacity(req.scene_seeds.len());
        if let Some(seed) = req.scene_seeds.iter().find(|&&s| !seen.insert(s)) {
            return Err(ServiceError::invalid(
                "scene_seeds",
                format!("seed {seed} is listed twice: each scene is rolled out once"),
            )
            .into());
        }
        let create = proto::CreatePoolRequest {
            num_envs: if req.num_envs == 0 { 4 } else { req.num_envs },
            seed: 0,
            options: req.options.clone(),
        };
        let limits = &self.registry.limits;
        let mut cfg = pool_config(&create, &self.defaults, limits)?;
        cfg.auto_reset = false;
        let params =
            expert::rollout_params(&req, cfg.env.max_translation_m, cfg.env.max_rotation_rad)?;
        budget::check_reply(
            budget::rollout_episode_bytes(&cfg.env),
            &limits.bytes,
            &format!(
                "a Rollout episode (horizon = {}, num_points = {})",
                cfg.env.horizon, cfg.env.num_points
            ),
        )?;
        let what = format!(
            "this Rollout's {}",
            describe_pool(cfg.num_envs, &cfg.env, &[])
        );
        let reservation =
            self.registry
                .reserve(cfg.num_envs, budget::rollout_bytes(&cfg), &what)?;
        let options = pool_options(&cfg, &[]);
        let (tx, rx) = mpsc::channel(4);
        let (threads, deps, live) = (
            self.threads.clone(),
            self.deps_dir.clone(),
            self.live.clone(),
        );
        let seeds = req.scene_seeds;
        tracing::info!(
            envs = cfg.num_envs,
            scenes = seeds.len(),
            perturb = params.perturb_probability,
            "rollout started"
        );
        // A thread of its own coordinates the rollout; the envs step on the shared rayon pool.
        std::thread::Builder::new()
            .name("hcg-rollout".into())
            .spawn(move || {
                let _held = (reservation, hold);
                let num_points = cfg.env.num_points;
                let outcome = catch_unwind(AssertUnwindSafe(|| {
                    let mut pool = live.track(EnvPool::with_thread_pool(cfg, &deps, threads)?);
                    hcg_core::expert::rollout::run_rollouts(&mut pool, &seeds, &params, |episode| {
                        tx.blocking_send(Ok(expert::rollout_episode(episode, num_points, &options)))
                            .is_ok()
                    })
                }));
                let error = match outcome {
                    Ok(Ok(())) => None,
                    Ok(Err(e)) => Some(Status::from(ServiceError::Core(e))),
                    Err(panic) => Some(Status::from(ServiceError::Internal(format!(
                        "the rollout panicked: {}",
                        panic_message(&panic)
                    )))),
                };
                if let Some(status) = error {
                    tracing::warn!(error = %status.message(), "rollout failed");
                    let _ = tx.blocking_send(Err(status));
                }
                tracing::info!("rollout finished");
            })
            .map_err(|e| ServiceError::Internal(format!("starting the rollout thread: {e}")))?;
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn render(
        &self,
        req: Request<proto::RenderRequest>,
    ) -> Result<Response<proto::RenderResponse>, Status> {
        let caller = caller(&req);
        let req = req.into_inner();
        let mut kinds = image_kinds("kinds", &req.kinds)?;
        if kinds.is_empty() {
            kinds.push(proto::ImageKind::Rgb);
        }
        let entry = self.registry.get(&req.pool_id, caller)?;
        // Ids past the pool's size are refused by `env_ids`; here they only bound the count.
        let envs = if req.env_ids.is_empty() {
            entry.num_envs
        } else {
            req.env_ids.len().min(entry.num_envs)
        };
        let bytes = budget::render_reply_bytes(envs, entry.image_size, &kinds);
        let what = format!(
            "a Render reply of {envs} envs with kinds {} at {} px",
            budget::kind_names(&kinds),
            entry.image_size
        );
        budget::check_reply(bytes, &self.registry.limits.bytes, &what)?;
        let _in_flight = self
            .registry
            .reserve(0, budget::render_bytes(bytes), &what)?;
        let images = self
            .with_pool(entry, move |pool, _| {
                let ids = env_ids(&req.env_ids, pool.len())?;
                kinds
                    .into_iter()
                    .map(|kind| {
                        Ok(proto::RenderedImages {
                            kind: kind as i32,
                            pixels: Some(render_images(pool, &ids, kind)?),
                        })
                    })
                    .collect::<Result<Vec<_>, ServiceError>>()
            })
            .await?;
        Ok(Response::new(proto::RenderResponse { images }))
    }
}
