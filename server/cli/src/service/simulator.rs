//! The gRPC handlers. Each one validates the request, runs the work on the shared rayon pool
//! (never on tokio's threads), and converts the result; the rules live in the core.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use hcg_core::episode::Termination;
use hcg_core::{EnvConfig, EnvPool};
use tokio::sync::{mpsc, oneshot};
use tokio_stream::{Stream, StreamExt, wrappers::ReceiverStream};
use tonic::{Request, Response, Status, Streaming};

use super::connection::ConnectionInfo;
use super::error::ServiceError;
use super::expert;
use super::options::{pool_config, pool_options, step_images};
use super::proto::{self, simulator_server::Simulator};
use super::registry::{PoolEntry, Registry};
use super::tensor;

pub struct SimulatorService {
    pub registry: Arc<Registry>,
    /// The one rayon pool every env of every client is stepped on.
    pub threads: Arc<rayon::ThreadPool>,
    pub defaults: EnvConfig,
    pub deps_dir: PathBuf,
}

/// How a job on the rayon pool failed.
enum JobError {
    /// The work refused the request (bad input, or a core error).
    Refused(ServiceError),
    /// The work panicked; the message says where.
    Panicked(String),
}

/// Runs `work` on the rayon pool and waits for it without blocking the async runtime. A panic
/// becomes an error instead of taking down the server.
async fn on_rayon<R: Send + 'static>(
    threads: &rayon::ThreadPool,
    work: impl FnOnce() -> Result<R, ServiceError> + Send + 'static,
) -> Result<R, JobError> {
    let (tx, rx) = oneshot::channel();
    threads.spawn(move || {
        let _ = tx.send(catch_unwind(AssertUnwindSafe(work)));
    });
    match rx.await {
        Ok(Ok(result)) => result.map_err(JobError::Refused),
        Ok(Err(panic)) => Err(JobError::Panicked(panic_message(&panic))),
        Err(_) => Err(JobError::Panicked("the worker dropped the job".into())),
    }
}

fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

impl SimulatorService {
    /// Runs `work` on pool `id` with exclusive access to it; a panic closes that pool only.
    /// `work` also gets the images the pool's replies carry.
    async fn with_pool<R: Send + 'static>(
        &self,
        id: &str,
        work: impl FnOnce(&mut EnvPool, &[proto::ImageKind]) -> Result<R, ServiceError> + Send + 'static,
    ) -> Result<R, ServiceError> {
        let entry = self.registry.get(id)?;
        let _in_use = entry.begin_use();
        let mut pool = entry.pool.clone().lock_owned().await;
        let images = entry.step_images.clone();
        match on_rayon(&self.threads, move || work(&mut pool, &images)).await {
            Ok(r) => Ok(r),
            Err(JobError::Refused(e)) => Err(e),
            Err(JobError::Panicked(message)) => {
                tracing::error!(pool = %entry.id, %message, "simulation panicked; closing the pool");
                self.registry.remove(&entry.id);
                Err(ServiceError::Panicked {
                    pool: entry.id.clone(),
                    message,
                })
            }
        }
    }

    async fn step(&self, req: proto::StepRequest) -> Result<proto::StepResponse, ServiceError> {
        let started = Instant::now();
        self.with_pool(&req.pool_id.clone(), move |pool, images| {
            let actions = tensor::decode_actions(req.actions.as_ref(), pool.len())?;
            let grasp = tensor::decode_grasp(req.grasp.as_ref(), pool.len())?;
            pool.step(&actions, grasp.as_deref())?;
            batch_response(pool, images, started)
        })
        .await
    }

    fn close(&self, entry: Arc<PoolEntry>, why: &str) {
        tracing::info!(pool = %entry.id, envs = entry.num_envs, reason = why, "pool closed");
        // Freeing MuJoCo models and GL contexts takes a while; keep it off the async threads.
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
}

/// Packs the whole pool's batch into one reply, one buffer per field, with the images the
/// pool asked for.
fn batch_response(
    pool: &mut EnvPool,
    images: &[proto::ImageKind],
    started: Instant,
) -> Result<proto::StepResponse, ServiceError> {
    let all: Vec<usize> = (0..pool.len()).collect();
    let images = images
        .iter()
        .map(|&kind| {
            Ok(proto::RenderedImages {
                kind: kind as i32,
                pixels: Some(render_images(pool, &all, kind)?),
            })
        })
        .collect::<Result<Vec<_>, ServiceError>>()?;
    let b = pool.len();
    let p = pool.config().env.num_points;
    let world_from_ee: Vec<f64> = (0..b)
        .flat_map(|i| {
            let pose = pool
                .env(i)
                .and_then(|e| e.world_from_ee())
                .unwrap_or_else(nalgebra::Isometry3::identity);
            expert::matrix(&pose)
        })
        .collect();
    let batch = &pool.batch;
    let infos = &batch.infos;
    let f32_of = |f: fn(&hcg_core::StepInfo) -> f32| {
        tensor::f32s(&infos.iter().map(f).collect::<Vec<_>>(), &[b])
    };
    let u32_of = |f: fn(&hcg_core::StepInfo) -> u32| {
        tensor::u32s(&infos.iter().map(f).collect::<Vec<_>>(), &[b])
    };
    let u64_of = |f: fn(&hcg_core::StepInfo) -> u64| {
        tensor::u64s(&infos.iter().map(f).collect::<Vec<_>>(), &[b])
    };
    let bool_of = |f: fn(&hcg_core::StepInfo) -> bool| tensor::bools(infos.iter().map(f), &[b]);
    Ok(proto::StepResponse {
        observation: Some(proto::Observation {
            points: Some(tensor::f32s(&batch.points, &[b, p, 4])),
            joints: Some(tensor::f32s(&batch.joints, &[b, hcg_core::env::JOINT_DIMS])),
            remaining: Some(tensor::u32s(&batch.remaining, &[b])),
        }),
        info: Some(proto::EpisodeInfo {
            reward: Some(f32_of(|i| i.reward)),
            done: Some(bool_of(|i| i.done)),
            success: Some(bool_of(|i| i.success)),
            collision: Some(bool_of(|i| i.collision)),
            lifted_m: Some(f32_of(|i| i.lifted_m)),
            termination: Some(tensor::u8s(
                infos
                    .iter()
                    .map(|i| termination_code(i.termination) as u8)
                    .collect(),
                &[b],
            )),
            episode: Some(u64_of(|i| i.episode)),
            scene_seed: Some(u64_of(|i| i.scene_seed)),
            num_obstacles: Some(u32_of(|i| i.num_obstacles)),
            step: Some(u32_of(|i| i.step)),
            target_pixels: Some(u32_of(|i| i.target_pixels)),
            fresh_target_points: Some(u32_of(|i| i.fresh_target_points)),
            grasp_attempted: Some(bool_of(|i| i.grasp_attempted)),
            was_reset: Some(tensor::bools(batch.was_reset.iter().copied(), &[b])),
            world_from_ee: Some(tensor::f64s(&world_from_ee, &[b, 4, 4])),
        }),
        server_time_s: started.elapsed().as_secs_f64(),
        images,
    })
}

pub fn termination_code(t: Option<Termination>) -> proto::Termination {
    match t {
        None => proto::Termination::None,
        Some(Termination::Success) => proto::Termination::Success,
        Some(Termination::Collision) => proto::Termination::Collision,
        Some(Termination::Dropped) => proto::Termination::Dropped,
        Some(Termination::Timeout) => proto::Termination::Timeout,
        Some(Termination::FailedGrasp) => proto::Termination::FailedGrasp,
        Some(Termination::Unstable) => proto::Termination::Unstable,
    }
}

/// Checks env ids against the pool size; empty means every env.
fn env_ids(ids: &[u32], num_envs: usize) -> Result<Vec<usize>, ServiceError> {
    if ids.is_empty() {
        return Ok((0..num_envs).collect());
    }
    let mut seen = vec![false; num_envs];
    ids.iter()
        .map(|&i| {
            let i = i as usize;
            if i >= num_envs {
                return Err(ServiceError::invalid(
                    "env_ids",
                    format!("env id {i} out of range for a pool of {num_envs}"),
                ));
            }
            if std::mem::replace(&mut seen[i], true) {
                return Err(ServiceError::invalid(
                    "env_ids",
                    format!("env id {i} is listed twice"),
                ));
            }
            Ok(i)
        })
        .collect()
}

/// Refuses envs that were never reset (they have nothing to draw or plan from).
fn require_scenes(pool: &EnvPool, ids: &[usize]) -> Result<(), ServiceError> {
    match ids
        .iter()
        .find(|&&i| pool.env(i).and_then(|e| e.world_from_ee()).is_none())
    {
        Some(i) => Err(ServiceError::Precondition(format!(
            "env {i} has no scene yet: call Reset first"
        ))),
        None => Ok(()),
    }
}

fn render_images(
    pool: &mut EnvPool,
    ids: &[usize],
    kind: proto::ImageKind,
) -> Result<proto::Tensor, ServiceError> {
    let size = pool.config().env.image_size as usize;
    let n = ids.len();
    require_scenes(pool, ids)?;
    Ok(match kind {
        proto::ImageKind::Rgb | proto::ImageKind::Overview => {
            let out = pool.render_rgb(ids, kind == proto::ImageKind::Overview)?;
            tensor::u8s(out, &[n, size, size, 3])
        }
        proto::ImageKind::Depth => {
            let mut out = Vec::with_capacity(n * size * size);
            for &i in ids {
                out.extend_from_slice(&pool.env(i).expect("checked").frame().depth_m);
            }
            tensor::f32s(&out, &[n, size, size])
        }
        proto::ImageKind::Labels => {
            let mut out = Vec::with_capacity(n * size * size);
            for &i in ids {
                out.extend_from_slice(&pool.env(i).expect("checked").frame().labels);
            }
            tensor::u8s(out, &[n, size, size])
        }
        proto::ImageKind::Unspecified => {
            return Err(ServiceError::invalid(
                "kinds",
                "IMAGE_KIND_UNSPECIFIED is not an image".into(),
            ));
        }
    })
}

type StepStream = Pin<Box<dyn Stream<Item = Result<proto::StepResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Simulator for Arc<SimulatorService> {
    async fn get_server_info(
        &self,
        _req: Request<proto::GetServerInfoRequest>,
    ) -> Result<Response<proto::ServerInfo>, Status> {
        let (pools, envs) = self.registry.usage();
        let limits = &self.registry.limits;
        let defaults = hcg_core::PoolConfig {
            env: self.defaults.clone(),
            ..Default::default()
        };
        Ok(Response::new(proto::ServerInfo {
            server_version: env!("CARGO_PKG_VERSION").into(),
            api_version: "hcg.v1".into(),
            mujoco_version: super::mujoco_version(),
            threads: self.threads.current_num_threads() as u32,
            max_envs_per_pool: limits.max_envs_per_pool as u32,
            max_envs_total: limits.max_envs_total as u32,
            envs_in_use: envs as u32,
            pools_open: pools as u32,
            idle_timeout_s: limits.idle_timeout.as_secs_f64(),
            default_options: Some(pool_options(&defaults, &[])),
            max_translation_m: self.defaults.max_translation_m,
            max_rotation_rad: self.defaults.max_rotation_rad,
            image_kinds: ["rgb", "depth", "labels", "overview"]
                .map(String::from)
                .to_vec(),
        }))
    }

    async fn create_pool(
        &self,
        req: Request<proto::CreatePoolRequest>,
    ) -> Result<Response<proto::CreatePoolResponse>, Status> {
        let owner = req.extensions().get::<ConnectionInfo>().map(|c| c.id);
        let req = req.into_inner();
        let cfg = pool_config(&req, &self.defaults, &self.registry.limits)?;
        let images = step_images(req.options.as_ref())?;
        let reservation = self.registry.reserve(cfg.num_envs)?;
        let (threads, deps) = (self.threads.clone(), self.deps_dir.clone());
        let built = on_rayon(&self.threads, move || {
            Ok(EnvPool::with_thread_pool(cfg, &deps, threads)?)
        })
        .await;
        let pool = match built {
            Ok(pool) => pool,
            Err(JobError::Refused(e)) => return Err(e.into()),
            Err(JobError::Panicked(message)) => {
                return Err(Status::internal(format!(
                    "building the pool panicked: {message}"
                )));
            }
        };
        let intrinsics = *pool.env(0).expect("pools have envs").intrinsics();
        let options = pool_options(pool.config(), &images);
        let entry = self.registry.insert(reservation, pool, owner, images);
        tracing::info!(pool = %entry.id, envs = entry.num_envs, seed = req.seed, connection = owner.map(|c| c.0), "pool created");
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
        let id = req.into_inner().pool_id;
        let entry = self
            .registry
            .remove(&id)
            .ok_or(ServiceError::UnknownPool { pool: id })?;
        self.close(entry, "closed by client");
        Ok(Response::new(proto::ClosePoolResponse {}))
    }

    async fn reset(
        &self,
        req: Request<proto::ResetRequest>,
    ) -> Result<Response<proto::StepResponse>, Status> {
        let req = req.into_inner();
        let started = Instant::now();
        let reply = self
            .with_pool(&req.pool_id.clone(), move |pool, images| {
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
        Ok(Response::new(
            SimulatorService::step(self, req.into_inner()).await?,
        ))
    }

    type StepStreamStream = StepStream;

    async fn step_stream(
        &self,
        req: Request<Streaming<proto::StepRequest>>,
    ) -> Result<Response<StepStream>, Status> {
        let mut inbound = req.into_inner();
        // Two replies in flight let the client keep a request queued while one is stepped.
        let (tx, rx) = mpsc::channel(2);
        let service = self.clone();
        tokio::spawn(async move {
            loop {
                let req = match inbound.next().await {
                    Some(Ok(req)) => req,
                    // The client finished the stream, or went away.
                    Some(Err(_)) | None => break,
                };
                let pool = req.pool_id.clone();
                let reply = SimulatorService::step(&service, req).await.map_err(|e| {
                    tracing::warn!(%pool, error = %e, "stream step refused");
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
        let req = req.into_inner();
        let params = expert::planner_params(req.time_budget_s)?;
        let plans = self
            .with_pool(&req.pool_id.clone(), move |pool, _| {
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

    type RolloutStream = Pin<Box<dyn Stream<Item = Result<proto::RolloutEpisode, Status>> + Send>>;

    async fn rollout(
        &self,
        req: Request<proto::RolloutRequest>,
    ) -> Result<Response<Self::RolloutStream>, Status> {
        let req = req.into_inner();
        if req.scene_seeds.is_empty() || req.scene_seeds.len() > 1_000_000 {
            return Err(ServiceError::invalid(
                "scene_seeds",
                format!("{} seeds: give 1 to 1000000", req.scene_seeds.len()),
            )
            .into());
        }
        let create = proto::CreatePoolRequest {
            num_envs: if req.num_envs == 0 { 4 } else { req.num_envs },
            seed: 0,
            options: req.options.clone(),
        };
        let mut cfg = pool_config(&create, &self.defaults, &self.registry.limits)?;
        cfg.auto_reset = false;
        let params =
            expert::rollout_params(&req, cfg.env.max_translation_m, cfg.env.max_rotation_rad)?;
        let reservation = self.registry.reserve(cfg.num_envs)?;
        let options = pool_options(&cfg, &[]);
        let (tx, rx) = mpsc::channel(4);
        let (threads, deps) = (self.threads.clone(), self.deps_dir.clone());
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
                let _reservation = reservation;
                let num_points = cfg.env.num_points;
                let outcome = catch_unwind(AssertUnwindSafe(|| {
                    let mut pool = EnvPool::with_thread_pool(cfg, &deps, threads)?;
                    hcg_core::expert::rollout::run_rollouts(&mut pool, &seeds, &params, |episode| {
                        tx.blocking_send(Ok(expert::rollout_episode(episode, num_points, &options)))
                            .is_ok()
                    })
                }));
                let error = match outcome {
                    Ok(Ok(())) => None,
                    Ok(Err(e)) => Some(Status::from(ServiceError::Core(e))),
                    Err(panic) => Some(Status::internal(format!(
                        "the rollout panicked: {}",
                        panic_message(&panic)
                    ))),
                };
                if let Some(status) = error {
                    tracing::warn!(error = %status.message(), "rollout failed");
                    let _ = tx.blocking_send(Err(status));
                }
                tracing::info!("rollout finished");
            })
            .map_err(|e| Status::internal(format!("starting the rollout thread: {e}")))?;
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn render(
        &self,
        req: Request<proto::RenderRequest>,
    ) -> Result<Response<proto::RenderResponse>, Status> {
        let req = req.into_inner();
        let mut kinds = Vec::with_capacity(req.kinds.len());
        for &k in &req.kinds {
            kinds.push(
                proto::ImageKind::try_from(k).map_err(|_| {
                    ServiceError::invalid("kinds", format!("unknown image kind {k}"))
                })?,
            );
        }
        if kinds.is_empty() {
            kinds.push(proto::ImageKind::Rgb);
        }
        let images = self
            .with_pool(&req.pool_id.clone(), move |pool, _| {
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
