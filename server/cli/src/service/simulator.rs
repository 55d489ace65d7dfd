//! The gRPC handlers. Each one validates the request, finds the caller's pool, admits what it
//! asks for (`admission`: its reply's size and its memory, before any work), calls the core
//! through the pool runner on the shared rayon pool (never on tokio's threads; `runner`), and
//! converts the result (`reply`, `expert`). Errors of every kind, panics included (`jobs`),
//! become statuses in one place (`error`). The rules live in the core; the StepStream loop in
//! `stream`, the rollout's thread in `rollout`. Asynchronous steps (SendStep, RecvStep) run
//! on the async threads through `PoolRunner::with_async`: they start envs and take finished
//! ones back, and RecvStep waits for envs to finish without holding the pool.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use hcg_core::env::JOINT_DIMS;
use hcg_core::expert::plan_pool;
use hcg_core::{Env, EnvConfig};
use tokio::sync::mpsc;
use tokio_stream::{Stream, wrappers::ReceiverStream};
use tonic::{Request, Response, Status, Streaming};

use super::admission::{Demand, admit};
use super::budget::mb;
use super::capabilities::CAPABILITIES;
use super::connection::connection_of;
use super::error::ServiceError;
use super::expert;
use super::options::{image_kinds, pool_config, pool_options, step_images};
// The generated trait is named after the proto service, as this struct is.
use super::proto::{self, simulator_service_server::SimulatorService as SimulatorRpc};
use super::registry::{PoolEntry, Registry};
use super::reply::{
    batch_response, env_ids, hand_geometry, render_images, require_scenes, rows_response,
    step_images_of,
};
use super::rollout::{RolloutJob, spawn_rollout};
use super::runner::PoolRunner;
use super::session::{Caller, Owner, SESSION_HEADER, Sessions};
use super::tensor;

pub struct SimulatorService {
    pub registry: Arc<Registry>,
    /// Runs, builds and frees the pools of `registry`.
    pub runner: PoolRunner,
    /// The sessions that own pools across connections.
    pub sessions: Sessions,
    pub defaults: EnvConfig,
    /// `[lower, upper]` of each observed joint in the model the envs are built from
    /// (`hcg_core::robot::robot_joint_ranges`, compiled once at start-up).
    pub joint_ranges: [[f64; 2]; JOINT_DIMS],
}

impl SimulatorService {
    /// Who `req` acts for: the session its `x-hcg-session` names (renewed, and held open while
    /// the caller lives; an unknown one refused), else its connection.
    fn caller<T>(&self, req: &Request<T>) -> Result<Caller, ServiceError> {
        let secret = req.metadata().get(SESSION_HEADER).map(|v| v.to_str().ok());
        Caller::of(&self.sessions, connection_of(req).cloned(), secret)
    }

    /// The session a session call (RenewSession, CloseSession) names: it must carry one.
    fn session_of<T>(&self, req: &Request<T>) -> Result<Caller, ServiceError> {
        let caller = self.caller(req)?;
        if caller.session().is_none() {
            return Err(ServiceError::invalid(
                SESSION_HEADER,
                "this call needs the metadata x-hcg-session: <secret> (from OpenSession)".into(),
            ));
        }
        Ok(caller)
    }

    /// Ends the sessions past their ttl and closes their pools (the housekeeping's tick).
    pub fn reap_sessions(&self) {
        for s in self.sessions.remove_expired() {
            let pools = self.runner.session_ended(s.id, "session expired");
            tracing::info!(
                session = s.log_id(),
                pools,
                ttl_s = s.ttl.as_secs_f64(),
                "session expired"
            );
        }
    }

    /// One Step of a pool, for Step and StepStream.
    async fn step_pool(
        &self,
        req: proto::StepRequest,
        caller: Option<Owner>,
    ) -> Result<proto::StepResponse, ServiceError> {
        let started = Instant::now();
        let entry = self.registry.get(&req.pool_id, caller)?;
        self.runner
            .with_pool(entry, move |pool, images| {
                if req.env_ids.is_empty() {
                    let actions = tensor::decode_actions(req.actions.as_ref(), pool.len())?;
                    let grasp = tensor::decode_grasp(req.grasp.as_ref(), pool.len())?;
                    pool.step(&actions, grasp.as_deref())?;
                    return batch_response(pool, images, started);
                }
                let ids = env_ids(&req.env_ids, pool.len())?;
                let actions = tensor::decode_actions(req.actions.as_ref(), ids.len())?;
                let grasp = tensor::decode_grasp(req.grasp.as_ref(), ids.len())?;
                pool.step_envs(&ids, &actions, grasp.as_deref())?;
                let images = step_images_of(pool, &ids, images)?;
                let pose_of = |i| pool.env(i).and_then(Env::world_from_ee);
                Ok(rows_response(&pool.batch, &ids, pose_of, images, started))
            })
            .await
    }

    /// Starts the envs a SendStep lists, returning at once.
    async fn send_pool(
        &self,
        entry: &Arc<PoolEntry>,
        req: proto::StepRequest,
    ) -> Result<proto::SendStepResponse, ServiceError> {
        self.runner
            .with_async(entry, |pool, images| {
                if !images.is_empty() {
                    return Err(ServiceError::Precondition(
                        "this pool's replies carry images (options.images), which asynchronous \
                         steps do not draw: step it with Step, or create one without images"
                            .into(),
                    ));
                }
                let ids = env_ids(&req.env_ids, pool.len())?;
                let actions = tensor::decode_actions(req.actions.as_ref(), ids.len())?;
                let grasp = tensor::decode_grasp(req.grasp.as_ref(), ids.len())?;
                pool.send(&ids, &actions, grasp.as_deref())?;
                Ok(proto::SendStepResponse {
                    in_flight: pool.in_flight() as u32,
                })
            })
            .await
    }

    /// Waits until the pool's batch of envs has finished, without holding the pool (a send
    /// from another call may come meanwhile), and packs it. Cancelled (deadline, client gone)
    /// while waiting, it takes nothing: the envs stay for the next RecvStep.
    async fn recv_pool(
        &self,
        entry: &Arc<PoolEntry>,
        started: Instant,
    ) -> Result<proto::StepResponse, ServiceError> {
        // Waiting is use: the idle reaper leaves the pool alone meanwhile.
        let _in_use = entry.begin_use();
        loop {
            let finished = entry.finished.notified();
            tokio::pin!(finished);
            // Registered before looking, so a finish between the look and the wait still wakes.
            finished.as_mut().enable();
            let reply = self
                .runner
                .with_async(entry, |pool, _| {
                    let ids = match pool.try_recv()? {
                        Some(ids) => ids.to_vec(),
                        None => return Ok(None),
                    };
                    let pose_of = |i| pool.env(i).and_then(Env::world_from_ee);
                    Ok(Some(rows_response(
                        pool.batch(),
                        &ids,
                        pose_of,
                        Vec::new(),
                        started,
                    )))
                })
                .await?;
            if let Some(reply) = reply {
                return Ok(reply);
            }
            finished.await;
        }
    }
}

type StepStream = Pin<Box<dyn Stream<Item = Result<proto::StepResponse, Status>> + Send>>;

#[tonic::async_trait]
impl SimulatorRpc for Arc<SimulatorService> {
    async fn get_server_info(
        &self,
        req: Request<proto::GetServerInfoRequest>,
    ) -> Result<Response<proto::GetServerInfoResponse>, Status> {
        // A session's call renews it, as every call does.
        let _caller = self.caller(&req)?;
        let usage = self.registry.usage();
        let limits = &self.registry.limits;
        let defaults = hcg_core::PoolConfig {
            // Groups are a pool's own request, never a default.
            env: EnvConfig {
                grouping: None,
                ..self.defaults.clone()
            },
            ..Default::default()
        };
        Ok(Response::new(proto::GetServerInfoResponse {
            server_version: env!("CARGO_PKG_VERSION").into(),
            api_version: "hcg.v1".into(),
            mujoco_version: super::mujoco_version(),
            threads: self.runner.num_threads() as u32,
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
            hand: Some(hand_geometry()),
            capabilities: CAPABILITIES.iter().map(|&c| c.into()).collect(),
            joint_lower: self.joint_ranges.iter().map(|r| r[0]).collect(),
            joint_upper: self.joint_ranges.iter().map(|r| r[1]).collect(),
            // Every pool steps at the defaults' period (no pool option changes it).
            control_period_s: self.defaults.control_dt_s,
            planning_iterations: hcg_core::expert::params::DEFAULT_PLANNING_ITERATIONS as u32,
            sessions_open: self.sessions.count() as u32,
            max_sessions: self.sessions.limits.max_sessions as u32,
        }))
    }

    async fn create_pool(
        &self,
        req: Request<proto::CreatePoolRequest>,
    ) -> Result<Response<proto::CreatePoolResponse>, Status> {
        let owner = self.caller(&req)?;
        // Building a pool is activity: the connection must not idle out meanwhile (a session
        // is held by `owner` itself).
        let _building = owner.hold_connection();
        let req = req.into_inner();
        let limits = &self.registry.limits;
        let cfg = pool_config(&req, &self.defaults, limits)?;
        let images = step_images(req.options.as_ref())?;
        let batch_size = match req.batch_size {
            None => cfg.num_envs,
            Some(b) if b == 0 || b as usize > cfg.num_envs => {
                return Err(ServiceError::invalid(
                    "batch_size",
                    format!("{b}: must be between 1 and num_envs ({})", cfg.num_envs),
                )
                .into());
            }
            Some(b) => b as usize,
        };
        let demand = Demand::Pool {
            cfg: &cfg,
            images: &images,
        };
        let reservation = admit(&self.registry, demand)?;
        let pool = self.runner.build_pool(cfg, batch_size).await?;
        let intrinsics = *pool.env(0).expect("pools have envs").intrinsics();
        let options = pool_options(pool.config(), &images);
        let entry = self.registry.insert(reservation, pool, &owner, images)?;
        tracing::info!(
            pool = entry.log_id(),
            envs = entry.num_envs,
            seed = req.seed,
            memory_mb = mb(entry.bytes),
            connection = owner.connection().map(|c| c.id.0),
            session = owner.session().map(|s| s.log_id()),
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
            batch_size: batch_size as u32,
        }))
    }

    async fn close_pool(
        &self,
        req: Request<proto::ClosePoolRequest>,
    ) -> Result<Response<proto::ClosePoolResponse>, Status> {
        let caller = self.caller(&req)?;
        let entry = self
            .registry
            .remove(&req.into_inner().pool_id, caller.owner())?;
        self.runner.close_by_client(entry);
        Ok(Response::new(proto::ClosePoolResponse {}))
    }

    async fn reset(
        &self,
        req: Request<proto::ResetRequest>,
    ) -> Result<Response<proto::StepResponse>, Status> {
        let caller = self.caller(&req)?;
        let req = req.into_inner();
        let started = Instant::now();
        let entry = self.registry.get(&req.pool_id, caller.owner())?;
        let reply = self
            .runner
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
        let caller = self.caller(&req)?;
        Ok(Response::new(
            self.step_pool(req.into_inner(), caller.owner()).await?,
        ))
    }

    type StepStreamStream = StepStream;

    async fn step_stream(
        &self,
        req: Request<Streaming<proto::StepRequest>>,
    ) -> Result<Response<StepStream>, Status> {
        let caller = self.caller(&req)?;
        let service = self.clone();
        // The closure keeps `caller` (and so its session) for as long as the stream is open.
        let step = move |req| {
            let service = service.clone();
            let owner = caller.owner();
            async move { service.step_pool(req, owner).await }
        };
        let stream = super::stream::step_stream(req.into_inner(), step);
        Ok(Response::new(Box::pin(stream)))
    }

    async fn send_step(
        &self,
        req: Request<proto::StepRequest>,
    ) -> Result<Response<proto::SendStepResponse>, Status> {
        let caller = self.caller(&req)?;
        let req = req.into_inner();
        let entry = self.registry.get(&req.pool_id, caller.owner())?;
        let reply = self.send_pool(&entry, req).await;
        self.runner.release(entry);
        Ok(Response::new(reply?))
    }

    async fn recv_step(
        &self,
        req: Request<proto::RecvStepRequest>,
    ) -> Result<Response<proto::StepResponse>, Status> {
        let caller = self.caller(&req)?;
        let started = Instant::now();
        let entry = self
            .registry
            .get(&req.into_inner().pool_id, caller.owner())?;
        let reply = self.recv_pool(&entry, started).await;
        self.runner.release(entry);
        Ok(Response::new(reply?))
    }

    async fn plan(
        &self,
        req: Request<proto::PlanRequest>,
    ) -> Result<Response<proto::PlanResponse>, Status> {
        let caller = self.caller(&req)?;
        let req = req.into_inner();
        let params = expert::plan_params(&req)?;
        let entry = self.registry.get(&req.pool_id, caller.owner())?;
        let cache = entry.expert.clone();
        let plans = self
            .runner
            .with_pool(entry, move |pool, _| {
                let ids = env_ids(&req.env_ids, pool.len())?;
                require_scenes(pool, &ids)?;
                let plans = plan_pool(pool, &ids, &cache, &params)?;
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
        // A running rollout is activity: its connection must not idle out meanwhile, nor its
        // session expire.
        let caller = self.caller(&req)?;
        let hold = (caller.hold_connection(), caller);
        let req = req.into_inner();
        expert::rollout_seeds(&req)?;
        let create = proto::CreatePoolRequest {
            num_envs: if req.num_envs == 0 { 4 } else { req.num_envs },
            seed: 0,
            options: req.options.clone(),
            batch_size: None,
        };
        let limits = &self.registry.limits;
        let mut cfg = pool_config(&create, &self.defaults, limits)?;
        cfg.auto_reset = false;
        // Rollout episodes carry no groups.
        cfg.env.grouping = None;
        let params =
            expert::rollout_params(&req, cfg.env.max_translation_m, cfg.env.max_rotation_rad)?;
        let reservation = admit(&self.registry, Demand::Rollout { cfg: &cfg })?;
        let options = pool_options(&cfg, &[]);
        tracing::info!(
            envs = cfg.num_envs,
            scenes = req.scene_seeds.len(),
            perturb = params.perturb_probability,
            "rollout started"
        );
        let job = RolloutJob {
            cfg,
            seeds: req.scene_seeds,
            params,
            options,
            runner: self.runner.clone(),
        };
        let (tx, rx) = mpsc::channel(4);
        spawn_rollout(job, tx, (reservation, hold))?;
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn save_state(
        &self,
        req: Request<proto::SaveStateRequest>,
    ) -> Result<Response<proto::SaveStateResponse>, Status> {
        let caller = self.caller(&req)?;
        let req = req.into_inner();
        let entry = self.registry.get(&req.pool_id, caller.owner())?;
        let envs = envs_named(&req.env_ids, entry.num_envs);
        let demand = Demand::SaveState {
            envs,
            state_bytes: entry.state_bytes,
        };
        let _in_flight = admit(&self.registry, demand)?;
        let reply = self
            .runner
            .with_pool(entry, move |pool, _| {
                let ids = env_ids(&req.env_ids, pool.len())?;
                let states = pool.save_states(&ids)?;
                Ok(proto::SaveStateResponse {
                    states,
                    env_ids: ids.iter().map(|&i| i as u32).collect(),
                })
            })
            .await?;
        Ok(Response::new(reply))
    }

    async fn restore_state(
        &self,
        req: Request<proto::RestoreStateRequest>,
    ) -> Result<Response<proto::StepResponse>, Status> {
        let caller = self.caller(&req)?;
        let req = req.into_inner();
        let started = Instant::now();
        let entry = self.registry.get(&req.pool_id, caller.owner())?;
        let demand = Demand::RestoreState {
            envs: req.states.len(),
            request_bytes: req.states.iter().map(|s| s.len() as u64).sum(),
        };
        let _in_flight = admit(&self.registry, demand)?;
        let reply = self
            .runner
            .with_pool(entry, move |pool, images| {
                let ids = env_ids(&req.env_ids, pool.len())?;
                let blobs: Vec<&[u8]> = req.states.iter().map(|s| s.as_ref()).collect();
                pool.restore_states(&ids, &blobs)?;
                let images = step_images_of(pool, &ids, images)?;
                let pose_of = |i| pool.env(i).and_then(Env::world_from_ee);
                Ok(rows_response(&pool.batch, &ids, pose_of, images, started))
            })
            .await?;
        Ok(Response::new(reply))
    }

    async fn probe_grasp(
        &self,
        req: Request<proto::ProbeGraspRequest>,
    ) -> Result<Response<proto::ProbeGraspResponse>, Status> {
        let caller = self.caller(&req)?;
        let req = req.into_inner();
        let entry = self.registry.get(&req.pool_id, caller.owner())?;
        let envs = envs_named(&req.env_ids, entry.num_envs);
        let _in_flight = admit(&self.registry, Demand::ProbeGrasp { envs })?;
        let reply = self
            .runner
            .with_pool(entry, move |pool, _| {
                let ids = env_ids(&req.env_ids, pool.len())?;
                let probes = pool.probe_grasps(&ids)?;
                Ok(proto::ProbeGraspResponse {
                    env_ids: ids.iter().map(|&i| i as u32).collect(),
                    success: probes.iter().map(|p| p.success()).collect(),
                    termination: probes
                        .iter()
                        .map(|p| super::reply::termination_code(Some(p.termination)) as i32)
                        .collect(),
                    lifted_m: probes.iter().map(|p| p.lifted_m).collect(),
                    tried: probes.iter().map(|p| p.tried).collect(),
                })
            })
            .await?;
        Ok(Response::new(reply))
    }

    async fn render(
        &self,
        req: Request<proto::RenderRequest>,
    ) -> Result<Response<proto::RenderResponse>, Status> {
        let caller = self.caller(&req)?;
        let req = req.into_inner();
        let mut kinds = image_kinds("kinds", &req.kinds)?;
        if kinds.is_empty() {
            kinds.push(proto::ImageKind::Rgb);
        }
        let entry = self.registry.get(&req.pool_id, caller.owner())?;
        let envs = envs_named(&req.env_ids, entry.num_envs);
        let demand = Demand::Render {
            envs,
            image_size: entry.image_size,
            kinds: &kinds,
        };
        let _in_flight = admit(&self.registry, demand)?;
        let images = self
            .runner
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

    async fn open_session(
        &self,
        req: Request<proto::OpenSessionRequest>,
    ) -> Result<Response<proto::OpenSessionResponse>, Status> {
        // Any x-hcg-session it carries is ignored: a client whose session expired opens anew.
        let connection = connection_of(&req).map(|c| c.id.0);
        let ttl = self.sessions.ttl(req.into_inner().ttl_s)?;
        // Room held by sessions that expired since the last tick is given back first.
        self.reap_sessions();
        let session = self.sessions.open(ttl)?;
        tracing::info!(
            session = session.log_id(),
            ttl_s = ttl.as_secs_f64(),
            connection,
            "session opened"
        );
        Ok(Response::new(proto::OpenSessionResponse {
            session: session.secret().into(),
            ttl_s: ttl.as_secs_f64(),
        }))
    }

    async fn renew_session(
        &self,
        req: Request<proto::RenewSessionRequest>,
    ) -> Result<Response<proto::RenewSessionResponse>, Status> {
        let caller = self.session_of(&req)?;
        let session = caller.session().expect("a session call");
        Ok(Response::new(proto::RenewSessionResponse {
            ttl_s: session.ttl.as_secs_f64(),
            pools_open: self.registry.count_owned(Owner::Session(session.id)) as u32,
        }))
    }

    async fn close_session(
        &self,
        req: Request<proto::CloseSessionRequest>,
    ) -> Result<Response<proto::CloseSessionResponse>, Status> {
        let caller = self.session_of(&req)?;
        let session = caller.session().expect("a session call");
        self.sessions.close(session.secret());
        let pools = self.runner.session_ended(session.id, "session closed");
        tracing::info!(session = session.log_id(), pools, "session closed");
        Ok(Response::new(proto::CloseSessionResponse {
            pools_closed: pools as u32,
        }))
    }
}

/// How many envs a request's `env_ids` name in a pool of `num_envs` (empty: all), for its
/// admission; ids past the pool's size are refused later by `env_ids`, here they only bound
/// the count.
fn envs_named(env_ids: &[u32], num_envs: usize) -> usize {
    if env_ids.is_empty() {
        num_envs
    } else {
        env_ids.len().min(num_envs)
    }
}
