//! The fuzzed RPCs, all in this file: each RPC of `SimulatorService` is one line of the
//! `calls!` table (its request type and how it is run) and one line of `case` (its request
//! strategy and weight). `every_rpc_is_fuzzed` compares the table with the service's
//! descriptor, so an RPC added to the proto fails the tests until it is listed here.
//!
//! Covering a new unary RPC `Foo(FooRequest)`: add `Foo(FooRequest) => unary foo,` to
//! `calls!`, and `(1, pooled(t, |id, n| ...).prop_map(|(p, r)| (p, Call::Foo(r))).boxed())` to
//! `case` (`pooled` gives the request's pool id and that pool's size, e.g. for `env_ids(n)`).

use std::time::Duration;

use bytes::Bytes;
use proptest::prelude::*;
use proptest::strategy::Union;
use tokio_stream::StreamExt;
use tonic::{Status, Streaming};

use super::super::proto::{self, simulator_service_server::SimulatorService as _};
use super::fixture::{Caller, Ctx, PoolRef, Targets};
use super::requests::{
    Boxed, actions, env_ids, f64_value, grasp, image_kinds, pool_options, pooled, rows, seeds,
    small, state_blobs, u32_value,
};

/// Longest a call (or one stream message) may take before it counts as hung. Every valid
/// fuzzed request is small (few envs, points and plan iterations): seconds at most.
pub const DEADLINE: Duration = Duration::from_secs(60);
/// Replies read from a Rollout before the stream is dropped (the client going away).
const ROLLOUT_EPISODES: usize = 3;

/// What came of a call: the reply, or its refusal; `Err` is a property broken on the way (a
/// panic, a hang, a stream that goes on after its error).
pub type Outcome = Result<Reply, String>;

#[derive(Debug)]
pub enum Reply {
    Ok,
    Refused(Status),
}

macro_rules! calls {
    ($($name:ident($req:ty) => $kind:ident $run:ident,)*) => {
        /// One fuzzed request, of any RPC.
        #[derive(Clone, Debug)]
        pub enum Call {
            $($name($req),)*
        }

        impl Call {
            /// Every RPC this table covers.
            pub const NAMES: &[&str] = &[$(stringify!($name),)*];

            pub fn name(&self) -> &'static str {
                match self {
                    $(Call::$name(_) => stringify!($name),)*
                }
            }

            /// Runs the call on the service as `caller` would send it.
            pub async fn run(self, ctx: Ctx, caller: Caller) -> Outcome {
                match self {
                    $(Call::$name(req) => calls!(@run $kind $run, ctx, caller, req),)*
                }
            }
        }
    };
    (@run unary $method:ident, $ctx:ident, $caller:ident, $req:ident) => {{
        let request = $ctx.request($caller, $req);
        let service = $ctx.service.clone();
        unary(async move { service.$method(request).await.map(|_| ()) }).await
    }};
    (@run custom $runner:ident, $ctx:ident, $caller:ident, $req:ident) => {
        $runner($ctx, $caller, $req).await
    };
}

calls! {
    GetServerInfo(proto::GetServerInfoRequest) => unary get_server_info,
    CreatePool(proto::CreatePoolRequest) => custom create_and_close,
    ClosePool(proto::ClosePoolRequest) => unary close_pool,
    Reset(proto::ResetRequest) => unary reset,
    Step(proto::StepRequest) => unary step,
    StepStream(StreamInput) => custom step_stream,
    SendStep(proto::StepRequest) => unary send_step,
    RecvStep(proto::RecvStepRequest) => unary recv_step,
    Render(proto::RenderRequest) => unary render,
    Plan(proto::PlanRequest) => unary plan,
    Rollout(proto::RolloutRequest) => custom rollout,
    SaveState(proto::SaveStateRequest) => unary save_state,
    RestoreState(proto::RestoreStateRequest) => unary restore_state,
    ProbeGrasp(proto::ProbeGraspRequest) => unary probe_grasp,
    OpenSession(proto::OpenSessionRequest) => unary open_session,
    RenewSession(proto::RenewSessionRequest) => unary renew_session,
    CloseSession(proto::CloseSessionRequest) => unary close_session,
}

/// One case: who sends what, and which pool the request names (None for requests without one).
#[derive(Clone, Debug)]
pub struct Case {
    pub caller: Caller,
    pub pool: Option<PoolRef>,
    pub call: Call,
}

/// A StepStream's requests, and optionally bytes sent after them as one more message: random
/// bytes (rarely a StepRequest) or a frame cut short.
#[derive(Clone, Debug)]
pub struct StreamInput {
    pub requests: Vec<proto::StepRequest>,
    pub tail: Option<Vec<u8>>,
}

/// The strategy of every fuzzed case (the weights favour the RPCs with the most to check).
pub fn case(t: &Targets) -> Boxed<Case> {
    type Arm = (u32, Boxed<(Option<PoolRef>, Call)>);
    let arms: Vec<Arm> = vec![
        (
            1,
            Just((None, Call::GetServerInfo(proto::GetServerInfoRequest {}))).boxed(),
        ),
        (
            3,
            create_pool()
                .prop_map(|r| (None, Call::CreatePool(r)))
                .boxed(),
        ),
        (
            2,
            close_pool(t)
                .prop_map(|(p, r)| (p, Call::ClosePool(r)))
                .boxed(),
        ),
        (
            6,
            pooled(t, reset)
                .prop_map(|(p, r)| (p, Call::Reset(r)))
                .boxed(),
        ),
        (
            10,
            pooled(t, step)
                .prop_map(|(p, r)| (p, Call::Step(r)))
                .boxed(),
        ),
        (
            4,
            step_stream_input(t)
                .prop_map(|(p, r)| (p, Call::StepStream(r)))
                .boxed(),
        ),
        (
            4,
            pooled(t, step)
                .prop_map(|(p, r)| (p, Call::SendStep(r)))
                .boxed(),
        ),
        (
            2,
            pooled(t, recv_step)
                .prop_map(|(p, r)| (p, Call::RecvStep(r)))
                .boxed(),
        ),
        (
            4,
            pooled(t, render)
                .prop_map(|(p, r)| (p, Call::Render(r)))
                .boxed(),
        ),
        (
            3,
            pooled(t, plan)
                .prop_map(|(p, r)| (p, Call::Plan(r)))
                .boxed(),
        ),
        (
            2,
            rollout_request()
                .prop_map(|r| (None, Call::Rollout(r)))
                .boxed(),
        ),
        (
            3,
            pooled(t, save_state)
                .prop_map(|(p, r)| (p, Call::SaveState(r)))
                .boxed(),
        ),
        (
            5,
            restore_state(t)
                .prop_map(|(p, r)| (p, Call::RestoreState(r)))
                .boxed(),
        ),
        (
            3,
            pooled(t, probe_grasp)
                .prop_map(|(p, r)| (p, Call::ProbeGrasp(r)))
                .boxed(),
        ),
        // Sessions, asked without a secret in the metadata (the fixture's callers are
        // connections): opened with any ttl, renewed and closed with none to name.
        (
            1,
            f64_value(1.0..10.0)
                .prop_map(|ttl_s| (None, Call::OpenSession(proto::OpenSessionRequest { ttl_s })))
                .boxed(),
        ),
        (
            1,
            Just((None, Call::RenewSession(proto::RenewSessionRequest {}))).boxed(),
        ),
        (
            1,
            Just((None, Call::CloseSession(proto::CloseSessionRequest {}))).boxed(),
        ),
    ];
    let callers = prop_oneof![9 => Just(Caller::Owner), 1 => Just(Caller::Other)];
    (callers, Union::new_weighted(arms))
        .prop_map(|(caller, (pool, call))| {
            // A fixture pool is closed only by a caller that does not own it.
            let caller = match (&call, &pool) {
                (Call::ClosePool(_), Some(PoolRef::Own(_))) => Caller::Other,
                (Call::ClosePool(_), Some(PoolRef::Foreign)) => Caller::Owner,
                _ => caller,
            };
            Case { caller, pool, call }
        })
        .boxed()
}

fn create_pool() -> Boxed<proto::CreatePoolRequest> {
    (
        prop_oneof![6 => 1u32..=2, 1 => select_u32(&[0, 8, 9, 21, 1 << 20, u32::MAX])],
        any::<u64>(),
        prop_oneof![1 => Just(None), 2 => pool_options()],
        prop_oneof![3 => Just(None), 1 => u32_value(1..=2)],
    )
        .prop_map(
            |(num_envs, seed, options, batch_size)| proto::CreatePoolRequest {
                num_envs,
                seed,
                options: small(options),
                batch_size,
            },
        )
        .boxed()
}

fn select_u32(values: &[u32]) -> Boxed<u32> {
    prop::sample::select(values.to_vec()).boxed()
}

/// ClosePool names a fixture pool only as a caller that does not own it (`case` sees to that:
/// its owner would close it for the rest of the run), or an id no pool has. The owner's valid closes are CreatePool's cases, which close the pool
/// they made.
fn close_pool(t: &Targets) -> Boxed<(Option<PoolRef>, proto::ClosePoolRequest)> {
    let own: Vec<String> = t.own.iter().map(|p| p.id.clone()).collect();
    let foreign = t.foreign.id.clone();
    prop_oneof![
        prop::sample::select(own).prop_map(|id| (PoolRef::Own(0), id)),
        Just((PoolRef::Foreign, foreign)),
        ".{0,80}".prop_map(|id| (PoolRef::Bogus, id)),
    ]
    .prop_map(|(r, pool_id)| (Some(r), proto::ClosePoolRequest { pool_id }))
    .boxed()
}

fn reset(id: String, n: u32) -> Boxed<proto::ResetRequest> {
    env_ids(n)
        .prop_flat_map(move |ids| {
            let k = rows(&ids, n);
            (Just(id.clone()), Just(ids), seeds(k))
        })
        .prop_map(|(pool_id, env_ids, seeds)| proto::ResetRequest {
            pool_id,
            env_ids,
            seeds,
        })
        .boxed()
}

fn step(id: String, n: u32) -> Boxed<proto::StepRequest> {
    env_ids(n)
        .prop_flat_map(move |ids| {
            let k = rows(&ids, n);
            (Just(id.clone()), Just(ids), actions(k), grasp(k))
        })
        .prop_map(|(pool_id, env_ids, actions, grasp)| proto::StepRequest {
            pool_id,
            actions,
            grasp,
            env_ids,
        })
        .boxed()
}

fn step_stream_input(t: &Targets) -> Boxed<(Option<PoolRef>, StreamInput)> {
    let tail = prop_oneof![
        6 => Just(None),
        1 => prop::collection::vec(any::<u8>(), 0..64).prop_map(Some),
    ];
    pooled(t, move |id, n| {
        (prop::collection::vec(step(id, n), 0..4), tail.clone())
            .prop_map(|(requests, tail)| StreamInput { requests, tail })
            .boxed()
    })
    // A stream without requests names no pool.
    .prop_map(|(pool, s)| (pool.filter(|_| !s.requests.is_empty()), s))
    .boxed()
}

fn recv_step(id: String, _n: u32) -> Boxed<proto::RecvStepRequest> {
    Just(proto::RecvStepRequest { pool_id: id }).boxed()
}

fn render(id: String, n: u32) -> Boxed<proto::RenderRequest> {
    (env_ids(n), image_kinds())
        .prop_map(move |(env_ids, kinds)| proto::RenderRequest {
            pool_id: id.clone(),
            env_ids,
            kinds,
        })
        .boxed()
}

/// A planning budget that keeps valid plans short: a few CHOMP iterations or a fraction of a
/// second (neither set would be the server's default, a few seconds a plan).
fn budget() -> Boxed<(Option<f64>, Option<u32>)> {
    (f64_value(0.01..0.2), u32_value(1..=12))
        .prop_map(|(t, n)| match (t, n) {
            (None, None) => (None, Some(4)),
            other => other,
        })
        .boxed()
}

fn plan(id: String, n: u32) -> Boxed<proto::PlanRequest> {
    (
        env_ids(n),
        budget(),
        f64_value(0.0..0.5),
        f64_value(0.0..0.05),
    )
        .prop_map(
            move |(
                env_ids,
                (time_budget_s, planning_iterations),
                approach_rad,
                approach_lateral_m,
            )| {
                proto::PlanRequest {
                    pool_id: id.clone(),
                    env_ids,
                    time_budget_s,
                    approach_rad,
                    approach_lateral_m,
                    planning_iterations,
                }
            },
        )
        .boxed()
}

/// Rollouts stay tiny: one or two envs, short horizons, few plan iterations; their seeds are
/// none, a few, repeated, or very many (the stream is dropped after a few episodes).
fn rollout_request() -> Boxed<proto::RolloutRequest> {
    let scene_seeds = prop_oneof![
        1 => Just(Vec::new()),
        6 => prop::collection::hash_set(any::<u64>(), 1..3).prop_map(|s| s.into_iter().collect()),
        1 => any::<u64>().prop_map(|s| vec![s, s]),
        1 => Just((0..100_000u64).collect()),
        1 => Just((0..1_000_001u64).collect()),
    ];
    (
        scene_seeds,
        prop_oneof![6 => 1u32..=2, 1 => select_u32(&[0, 9, u32::MAX])],
        // Mostly the small defaults, so that rollouts run as often as they are refused.
        prop_oneof![3 => Just(None), 2 => pool_options()],
        f64_value(0.0..1.0),
        f64_value(0.0..0.03),
        f64_value(0.0..0.2),
        any::<u64>(),
        budget(),
        any::<bool>(),
    )
        .prop_map(
            |(
                scene_seeds,
                num_envs,
                options,
                p,
                t,
                r,
                noise_seed,
                (time_budget_s, iters),
                probe_grasps,
            )| {
                let mut options = small(options);
                if let Some(o) = options.as_mut() {
                    // A short episode: the horizon bounds a valid rollout's cost.
                    o.horizon = o
                        .horizon
                        .map(|h| if (1..=10).contains(&h) { h.min(4) } else { h });
                }
                proto::RolloutRequest {
                    scene_seeds,
                    num_envs,
                    options,
                    perturb_probability: p.unwrap_or(0.0),
                    perturb_translation_m: t,
                    perturb_rotation_rad: r,
                    noise_seed,
                    time_budget_s,
                    planning_iterations: iters,
                    probe_grasps,
                }
            },
        )
        .boxed()
}

fn probe_grasp(id: String, n: u32) -> Boxed<proto::ProbeGraspRequest> {
    env_ids(n)
        .prop_map(move |env_ids| proto::ProbeGraspRequest {
            pool_id: id.clone(),
            env_ids,
        })
        .boxed()
}

fn save_state(id: String, n: u32) -> Boxed<proto::SaveStateRequest> {
    env_ids(n)
        .prop_map(move |env_ids| proto::SaveStateRequest {
            pool_id: id.clone(),
            env_ids,
        })
        .boxed()
}

fn restore_state(t: &Targets) -> Boxed<(Option<PoolRef>, proto::RestoreStateRequest)> {
    let blobs_of = t.clone();
    pooled(t, move |id, n| {
        let blobs_of = blobs_of.clone();
        env_ids(n)
            .prop_flat_map(move |ids| {
                // At most 16 blobs (a few MB each at most): a huge env id list gets the
                // wrong count, not gigabytes of states.
                let k = rows(&ids, n).min(16);
                (Just(id.clone()), Just(ids), state_blobs(&blobs_of, &id, k))
            })
            .prop_map(|(pool_id, env_ids, states)| proto::RestoreStateRequest {
                pool_id,
                env_ids,
                states,
            })
            .boxed()
    })
}

/// Runs a unary handler on its own task under the deadline: a panic or a hang is a finding.
async fn unary(call: impl Future<Output = Result<(), Status>> + Send + 'static) -> Outcome {
    let task = tokio::spawn(call);
    let abort = task.abort_handle();
    match tokio::time::timeout(DEADLINE, task).await {
        Err(_) => {
            abort.abort();
            Err(format!("no reply within {DEADLINE:?}"))
        }
        Ok(Err(join)) => Err(format!("the handler panicked: {join}")),
        Ok(Ok(Ok(()))) => Ok(Reply::Ok),
        Ok(Ok(Err(status))) => Ok(Reply::Refused(status)),
    }
}

/// CreatePool, then (when it succeeds) ClosePool of the new pool by its creator, which must
/// succeed: the owner's valid closes.
async fn create_and_close(ctx: Ctx, caller: Caller, req: proto::CreatePoolRequest) -> Outcome {
    let service = ctx.service.clone();
    let request = ctx.request(caller, req);
    let task = tokio::spawn(async move { service.create_pool(request).await });
    let created = match tokio::time::timeout(DEADLINE, task).await {
        Err(_) => return Err(format!("CreatePool: no reply within {DEADLINE:?}")),
        Ok(Err(join)) => return Err(format!("CreatePool panicked: {join}")),
        Ok(Ok(Err(status))) => return Ok(Reply::Refused(status)),
        Ok(Ok(Ok(r))) => r.into_inner(),
    };
    let close = proto::ClosePoolRequest {
        pool_id: created.pool_id.clone(),
    };
    let service = ctx.service.clone();
    let request = ctx.request(caller, close);
    match unary(async move { service.close_pool(request).await.map(|_| ()) }).await? {
        Reply::Ok => Ok(Reply::Ok),
        Reply::Refused(s) => Err(format!(
            "closing the pool it just created was refused: {s:?}"
        )),
    }
}

/// gRPC's framing of one message: uncompressed, its length, its bytes.
fn frame(out: &mut Vec<u8>, msg: &[u8]) {
    out.push(0);
    out.extend_from_slice(&(msg.len() as u32).to_be_bytes());
    out.extend_from_slice(msg);
}

/// A request body that holds every frame at once, as tonic's server reads it.
struct Body(Option<Bytes>);

impl http_body::Body for Body {
    type Data = Bytes;
    type Error = std::convert::Infallible;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        _: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Bytes>, Self::Error>>> {
        std::task::Poll::Ready(self.0.take().map(|b| Ok(http_body::Frame::data(b))))
    }
}

/// StepStream over the requests' frames (and the tail): every reply read under the deadline;
/// an error must end the stream.
async fn step_stream(ctx: Ctx, caller: Caller, input: StreamInput) -> Outcome {
    use prost::Message;
    let mut body = Vec::new();
    for r in &input.requests {
        frame(&mut body, &r.encode_to_vec());
    }
    if let Some(tail) = &input.tail {
        if tail.len() % 2 == 0 {
            frame(&mut body, tail);
        } else {
            // A frame whose header promises more bytes than follow.
            body.push(0);
            body.extend_from_slice(&(tail.len() as u32 + 100).to_be_bytes());
            body.extend_from_slice(tail);
        }
    }
    let inbound = Streaming::new_request(
        tonic_prost::ProstDecoder::<proto::StepRequest>::default(),
        Body(Some(body.into())),
        None,
        Some(4 << 20),
    );
    let request = ctx.request(caller, inbound);
    let service = ctx.service.clone();
    let task = tokio::spawn(async move {
        let mut replies = match service.step_stream(request).await {
            Ok(r) => r.into_inner(),
            Err(s) => return Ok(Reply::Refused(s)),
        };
        let mut refused = None;
        let mut count = 0;
        loop {
            match tokio::time::timeout(DEADLINE, replies.next()).await {
                Err(_) => return Err(format!("no stream reply within {DEADLINE:?}")),
                Ok(None) => break,
                Ok(Some(_)) if refused.is_some() => {
                    return Err("the stream went on after its error".into());
                }
                Ok(Some(Ok(_))) => count += 1,
                Ok(Some(Err(s))) => refused = Some(s),
            }
        }
        if count > input.requests.len() {
            return Err(format!(
                "{count} replies to {} requests",
                input.requests.len()
            ));
        }
        Ok(refused.map_or(Reply::Ok, Reply::Refused))
    });
    match tokio::time::timeout(DEADLINE * 2, task).await {
        Err(_) => Err("the stream hung".into()),
        Ok(Err(join)) => Err(format!("StepStream panicked: {join}")),
        Ok(Ok(outcome)) => outcome,
    }
}

/// Rollout: the first few episodes read under the deadline, then the stream dropped (the
/// client leaving); the rollout must stop and let go of its envs (`Fixture::settle` checks).
async fn rollout(ctx: Ctx, caller: Caller, req: proto::RolloutRequest) -> Outcome {
    let request = ctx.request(caller, req);
    let service = ctx.service.clone();
    let task = tokio::spawn(async move {
        let mut episodes = match service.rollout(request).await {
            Ok(r) => r.into_inner(),
            Err(s) => return Ok(Reply::Refused(s)),
        };
        let mut refused = None;
        for _ in 0..ROLLOUT_EPISODES {
            match tokio::time::timeout(DEADLINE, episodes.next()).await {
                Err(_) => return Err(format!("no Rollout episode within {DEADLINE:?}")),
                Ok(None) => break,
                Ok(Some(_)) if refused.is_some() => {
                    return Err("the rollout went on after its error".into());
                }
                Ok(Some(Ok(_))) => {}
                Ok(Some(Err(s))) => refused = Some(s),
            }
        }
        Ok(refused.map_or(Reply::Ok, Reply::Refused))
    });
    match tokio::time::timeout(DEADLINE * (ROLLOUT_EPISODES as u32 + 1), task).await {
        Err(_) => Err("the rollout hung".into()),
        Ok(Err(join)) => Err(format!("Rollout panicked: {join}")),
        Ok(Ok(outcome)) => outcome,
    }
}
