//! The service the fuzzer drives, built once per run: a real `SimulatorService` over a real
//! registry (small limits, so that large requests meet them), a real pool runner on two rayon
//! threads, and real MuJoCo pools owned by two callers (connections 1 and 2), reset once. Also
//! what every case ends with: pools with envs in flight drained through SendStep/RecvStep, and
//! the registry's usage back to its baseline.

use std::sync::Arc;
use std::time::{Duration, Instant};

use hcg_core::EnvConfig;
use tonic::Request;

use super::super::budget::{ByteLimits, MB};
use super::super::connection::{Activity, ConnectionId, ConnectionInfo};
use super::super::options::Limits;
use super::super::proto::{self, simulator_service_server::SimulatorService as _};
use super::super::registry::{Registry, Usage};
use super::super::runner::PoolRunner;
use super::super::session::{Owner, SessionLimits, Sessions};
use super::super::simulator::SimulatorService;
use super::super::teardown::LivePools;

/// The limits of the fuzzed server: room for the fixture's pools and a few more small ones.
pub fn limits() -> Limits {
    Limits {
        max_envs_per_pool: 8,
        max_envs_total: 20,
        idle_timeout: Duration::from_secs(3600),
        bytes: ByteLimits {
            max_reply_bytes: 32 * MB,
            max_memory_bytes: 1024 * MB,
        },
        sessions: SessionLimits::default(),
    }
}

/// Who sends a request: the connection that owns the fixture's pools, or another one (which
/// owns one pool of its own).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Caller {
    Owner,
    Other,
}

/// What a case's request names as its pool.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PoolRef {
    /// The owner's fixture pool of this index.
    Own(usize),
    /// The other caller's pool.
    Foreign,
    /// An id no pool has (empty, random, unicode, long).
    Bogus,
}

/// A fixture pool: its id, size and the saved states of its envs just after their reset.
#[derive(Clone, Debug)]
pub struct FixturePool {
    pub id: String,
    pub name: &'static str,
    pub num_envs: u32,
    pub batch_size: u32,
    pub owner: Caller,
    pub states: Vec<Vec<u8>>,
}

/// The fixture pools' ids and states, all the strategies need to know.
#[derive(Clone, Debug)]
pub struct Targets {
    pub own: Vec<FixturePool>,
    pub foreign: FixturePool,
}

impl Targets {
    pub fn pool(&self, r: &PoolRef) -> Option<&FixturePool> {
        match r {
            PoolRef::Own(i) => self.own.get(*i),
            PoolRef::Foreign => Some(&self.foreign),
            PoolRef::Bogus => None,
        }
    }

    fn all(&self) -> impl Iterator<Item = &FixturePool> {
        self.own.iter().chain(std::iter::once(&self.foreign))
    }
}

/// The service and its callers; cheap to clone into a spawned call.
#[derive(Clone)]
pub struct Ctx {
    pub service: Arc<SimulatorService>,
    owner: ConnectionInfo,
    other: ConnectionInfo,
}

impl Ctx {
    /// A request as tonic hands it to a handler: with its connection's info.
    pub fn request<T>(&self, caller: Caller, msg: T) -> Request<T> {
        let mut req = Request::new(msg);
        let conn = match caller {
            Caller::Owner => &self.owner,
            Caller::Other => &self.other,
        };
        req.extensions_mut().insert(conn.clone());
        req
    }
}

pub struct Fixture {
    pub rt: tokio::runtime::Runtime,
    pub ctx: Ctx,
    pub targets: Targets,
    pub baseline: Usage,
}

fn connection(id: u64) -> ConnectionInfo {
    ConnectionInfo {
        id: ConnectionId(id),
        peer: None,
        activity: Activity::new(),
    }
}

/// Small pools: few envs, few points and obstacles, small images.
fn small_options(images: &[proto::ImageKind], auto_reset: bool) -> proto::PoolOptions {
    proto::PoolOptions {
        min_obstacles: Some(1),
        max_obstacles: Some(2),
        num_points: Some(64),
        horizon: Some(12),
        image_size: Some(24),
        auto_reset: Some(auto_reset),
        images: images.iter().map(|&k| k as i32).collect(),
        ..Default::default()
    }
}

impl Fixture {
    pub fn build() -> Self {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("the fuzzer's runtime");
        let threads = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .thread_name(|i| format!("hcg-fuzz-sim-{i}"))
            .build()
            .expect("the simulation threads");
        let defaults = EnvConfig::default();
        let deps = hcg_core::deps_dir();
        let joint_ranges =
            hcg_core::robot::robot_joint_ranges(&defaults, &deps).expect("the robot's model");
        let registry = Arc::new(Registry::new(limits()));
        let runner = PoolRunner::new(
            registry.clone(),
            threads,
            deps,
            Arc::new(LivePools::default()),
        );
        let ctx = Ctx {
            service: Arc::new(SimulatorService {
                sessions: Sessions::new(SessionLimits::default()),
                registry,
                runner,
                defaults,
                joint_ranges,
            }),
            owner: connection(1),
            other: connection(2),
        };
        use proto::ImageKind::{Depth, Rgb};
        let specs: [(&str, u32, Option<u32>, proto::PoolOptions, Caller); 5] = [
            ("plain", 2, None, small_options(&[], true), Caller::Owner),
            (
                "no_auto_reset",
                2,
                Some(1),
                small_options(&[], false),
                Caller::Owner,
            ),
            (
                "images",
                1,
                None,
                small_options(&[Rgb, Depth], true),
                Caller::Owner,
            ),
            ("async", 3, Some(2), small_options(&[], true), Caller::Owner),
            ("foreign", 1, None, small_options(&[], true), Caller::Other),
        ];
        let mut pools = rt.block_on(async {
            let mut pools = Vec::new();
            for (i, (name, num_envs, batch_size, options, owner)) in specs.into_iter().enumerate() {
                pools.push(
                    make_pool(&ctx, name, i as u64, num_envs, batch_size, options, owner).await,
                );
            }
            pools
        });
        let foreign = pools.pop().expect("the foreign pool");
        let baseline = ctx.service.registry.usage();
        Fixture {
            rt,
            ctx,
            targets: Targets {
                own: pools,
                foreign,
            },
            baseline,
        }
    }

    /// Drains every fixture pool's envs in flight and waits (at most `wait`) for the registry's
    /// usage to come back to the baseline (a rollout's thread lets go of its reservation when
    /// it ends); says what is wrong otherwise.
    pub fn settle(&self, wait: Duration) -> Result<(), String> {
        self.rt.block_on(async {
            for pool in self.targets.all() {
                drain(&self.ctx, pool).await?;
            }
            let deadline = Instant::now() + wait;
            loop {
                let usage = self.ctx.service.registry.usage();
                if usage == self.baseline {
                    break;
                }
                if Instant::now() > deadline {
                    return Err(format!(
                        "the registry's usage {usage:?} did not come back to the baseline {:?} \
                         within {wait:?}",
                        self.baseline
                    ));
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            for pool in self.targets.all() {
                let caller = Some(Owner::Connection(match pool.owner {
                    Caller::Owner => ConnectionId(1),
                    Caller::Other => ConnectionId(2),
                }));
                if self.ctx.service.registry.get(&pool.id, caller).is_err() {
                    return Err(format!("the fixture pool {} is gone", pool.name));
                }
            }
            Ok(())
        })
    }
}

async fn make_pool(
    ctx: &Ctx,
    name: &'static str,
    seed: u64,
    num_envs: u32,
    batch_size: Option<u32>,
    options: proto::PoolOptions,
    owner: Caller,
) -> FixturePool {
    let s = &ctx.service;
    let create = proto::CreatePoolRequest {
        num_envs,
        seed,
        options: Some(options),
        batch_size,
    };
    let created = s
        .create_pool(ctx.request(owner, create))
        .await
        .unwrap_or_else(|e| panic!("creating the fixture pool {name}: {e:?}"))
        .into_inner();
    let id = created.pool_id;
    let reset = proto::ResetRequest {
        pool_id: id.clone(),
        ..Default::default()
    };
    s.reset(ctx.request(owner, reset))
        .await
        .unwrap_or_else(|e| panic!("resetting the fixture pool {name}: {e:?}"));
    let save = proto::SaveStateRequest {
        pool_id: id.clone(),
        env_ids: Vec::new(),
    };
    let states = s
        .save_state(ctx.request(owner, save))
        .await
        .unwrap_or_else(|e| panic!("saving the fixture pool {name}: {e:?}"))
        .into_inner()
        .states;
    FixturePool {
        id,
        name,
        num_envs,
        batch_size: created.batch_size,
        owner,
        states,
    }
}

/// Envs in flight of `pool` now, read from the registry.
async fn in_flight(ctx: &Ctx, pool: &FixturePool) -> usize {
    let caller = Some(Owner::Connection(match pool.owner {
        Caller::Owner => ConnectionId(1),
        Caller::Other => ConnectionId(2),
    }));
    match ctx.service.registry.get(&pool.id, caller) {
        Ok(entry) => entry.pool.lock().await.in_flight(),
        Err(_) => 0,
    }
}

/// Receives every env a case left in flight, first topping them up to a whole batch where fewer
/// are (a zero action each), through the service's own SendStep and RecvStep.
async fn drain(ctx: &Ctx, pool: &FixturePool) -> Result<(), String> {
    let s = &ctx.service;
    for _ in 0..(4 * pool.num_envs) {
        let n = in_flight(ctx, pool).await;
        if n == 0 {
            return Ok(());
        }
        if n < pool.batch_size as usize {
            for env in 0..pool.num_envs {
                if in_flight(ctx, pool).await >= pool.batch_size as usize {
                    break;
                }
                let send = proto::StepRequest {
                    pool_id: pool.id.clone(),
                    actions: Some(super::super::tensor::f32s(&[0.0; 6], &[1, 6])),
                    grasp: None,
                    env_ids: vec![env],
                };
                // Envs already in flight are refused; the others start.
                let _ = s.send_step(ctx.request(pool.owner, send)).await;
            }
        }
        let recv = proto::RecvStepRequest {
            pool_id: pool.id.clone(),
        };
        let got = tokio::time::timeout(
            Duration::from_secs(30),
            s.recv_step(ctx.request(pool.owner, recv)),
        )
        .await;
        match got {
            Err(_) => return Err(format!("draining {}: RecvStep hung", pool.name)),
            Ok(Err(e)) => return Err(format!("draining {}: RecvStep refused: {e:?}", pool.name)),
            Ok(Ok(_)) => {}
        }
    }
    Err(format!("{} still has envs in flight", pool.name))
}
