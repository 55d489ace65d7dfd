//! Asynchronous stepping in the EnvPool manner over an `EnvPool`: `send` hands envs to the
//! pool's rayon threads and returns at once; `recv` blocks until `batch_size` of the envs sent
//! have finished and returns their ids, first finished first, their rows in `batch()`. A pool
//! step no longer waits for its slowest env (a grasp's close-and-lift is three ordinary steps).
//!
//! Order: envs finish into one queue, in the order their workers reach its lock; `recv` takes
//! the `batch_size` that reached it first, in that order, and the rest wait for the next `recv`.
//! Envs finishing "at once" are ordered by whichever worker took the lock first: the order is
//! timing, not a function of the ids, so where results must not depend on it, send and receive
//! fixed groups (or use `EnvPool::step_envs`). What each env computes does not depend on it:
//! an env's trajectory is a function of its own seed and actions only.
//!
//! While any env is out (sent and not yet received) the envs are lent from the `EnvPool`
//! (`pool_mut` refuses with `AsyncError::InFlight`); when the last one is received they go
//! back, so synchronous calls work again. Owns no thread: the jobs run on the pool's rayon
//! threads, and dropping the pool waits for the envs still out.

use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use crate::env::{Env, JOINT_DIMS, ObsSlot, check_action};
use crate::error::CoreError;
use crate::grouping::GroupingSpec;
use crate::pool::{Batch, EnvPool, group_points};

#[derive(Debug, thiserror::Error)]
pub enum AsyncError {
    #[error(transparent)]
    Core(#[from] CoreError),
    #[error("batch_size = {batch_size}: must be between 1 and the pool's {num_envs} envs")]
    BatchSize { batch_size: usize, num_envs: usize },
    #[error("env {env} is already in flight: receive it before sending it again")]
    EnvInFlight { env: usize },
    #[error(
        "{in_flight} envs in flight and batch_size is {batch_size}: recv would wait forever; \
         send more envs first"
    )]
    NotEnoughInFlight { in_flight: usize, batch_size: usize },
    #[error(
        "{in_flight} envs are in flight: receive them (recv) before a synchronous call (step, \
         reset, render, plan)"
    )]
    Busy { in_flight: usize },
    #[error("env {env}'s step panicked: {message}")]
    Panicked { env: usize, message: String },
}

/// One env's observation buffers while it is out (`groups` empty without grouping).
struct EnvOut {
    points: Vec<f32>,
    joints: [f32; JOINT_DIMS],
    groups: Vec<u16>,
}

/// An env that finished, with what it wrote.
struct Done {
    env: Env,
    id: usize,
    out: Box<EnvOut>,
    was_reset: bool,
    result: Result<(), AsyncError>,
}

type Hook = Arc<dyn Fn() + Send + Sync>;

/// The queue finished envs wait in, shared with the jobs.
#[derive(Default)]
struct Finished {
    queue: Mutex<VecDeque<Done>>,
    changed: Condvar,
    on_finish: Mutex<Option<Hook>>,
}

impl Finished {
    fn push(&self, done: Done) {
        self.queue.lock().unwrap().push_back(done);
        self.changed.notify_all();
        let hook = self.on_finish.lock().unwrap().clone();
        if let Some(hook) = hook {
            hook();
        }
    }
}

pub struct AsyncPool {
    pool: EnvPool,
    batch_size: usize,
    /// While envs are lent: every env by id, None while it is out.
    parked: Vec<Option<Env>>,
    /// Per env, its observation buffers (None while it is out).
    outs: Vec<Option<Box<EnvOut>>>,
    /// Per env: sent and not received yet.
    out: Vec<bool>,
    num_out: usize,
    finished: Arc<Finished>,
    /// The ids the last `recv` returned, in order.
    received: Vec<usize>,
    /// The pool's PointNet++ grouping, computed in each env's job as a pool step does.
    grouping: Option<Arc<GroupingSpec>>,
}

impl AsyncPool {
    /// `pool` stepped asynchronously, `batch_size` envs (1..=its size) per `recv`.
    pub fn new(pool: EnvPool, batch_size: usize) -> Result<Self, AsyncError> {
        let n = pool.len();
        if batch_size == 0 || batch_size > n {
            return Err(AsyncError::BatchSize {
                batch_size,
                num_envs: n,
            });
        }
        let p = pool.config().env.num_points;
        let grouping = pool.config().env.grouping.clone().map(Arc::new);
        let g = grouping.as_ref().map_or(0, |s| s.indices_per_env());
        Ok(Self {
            pool,
            batch_size,
            parked: Vec::new(),
            outs: (0..n)
                .map(|_| {
                    Some(Box::new(EnvOut {
                        points: vec![0.0; 4 * p],
                        joints: [0.0; JOINT_DIMS],
                        groups: vec![0; g],
                    }))
                })
                .collect(),
            out: vec![false; n],
            num_out: 0,
            finished: Arc::default(),
            received: Vec::new(),
            grouping,
        })
    }

    pub fn len(&self) -> usize {
        self.out.len()
    }
    pub fn is_empty(&self) -> bool {
        self.out.is_empty()
    }
    pub fn batch_size(&self) -> usize {
        self.batch_size
    }
    /// Envs sent and not received yet (stepping, or finished and waiting for `recv`).
    pub fn in_flight(&self) -> usize {
        self.num_out
    }
    /// Envs finished and waiting for `recv`.
    pub fn ready(&self) -> usize {
        self.finished.queue.lock().unwrap().len()
    }

    /// Calls `hook` (on a worker thread) each time an env finishes, e.g. to wake an async
    /// waiter; it must not block.
    pub fn set_on_finish(&self, hook: impl Fn() + Send + Sync + 'static) {
        *self.finished.on_finish.lock().unwrap() = Some(Arc::new(hook));
    }

    /// The pool for synchronous calls; refused while envs are in flight.
    pub fn pool_mut(&mut self) -> Result<&mut EnvPool, AsyncError> {
        match self.num_out {
            0 => Ok(&mut self.pool),
            in_flight => Err(AsyncError::Busy { in_flight }),
        }
    }

    pub fn config(&self) -> &crate::pool::PoolConfig {
        self.pool.config()
    }

    /// The latest rows of every env (`EnvPool::batch`): each received env's row is written
    /// there by `recv`.
    pub fn batch(&self) -> &Batch {
        &self.pool.batch
    }

    /// Env `i`, unless it is out.
    pub fn env(&self, i: usize) -> Option<&Env> {
        if self.parked.is_empty() {
            self.pool.env(i)
        } else {
            self.parked.get(i)?.as_ref()
        }
    }

    /// Starts env `ids[k]` on `actions[k]` (grasping if `grasp[k]`) and returns at once; a
    /// finished env is reset instead, as `EnvPool::step` does. Everything is checked before
    /// any env starts, so a refused send changes nothing.
    pub fn send(
        &mut self,
        ids: &[usize],
        actions: &[[f32; 6]],
        grasp: Option<&[bool]>,
    ) -> Result<(), AsyncError> {
        let n = self.len();
        let mut listed = vec![false; n];
        for &i in ids {
            if i >= n {
                return Err(CoreError::UnknownEnv { env: i, size: n }.into());
            }
            if std::mem::replace(&mut listed[i], true) {
                return Err(CoreError::DuplicateEnv { env: i }.into());
            }
            if self.out[i] {
                return Err(AsyncError::EnvInFlight { env: i });
            }
        }
        for got in [Some(actions.len()), grasp.map(<[bool]>::len)]
            .into_iter()
            .flatten()
        {
            if got != ids.len() {
                let expected = ids.len();
                return Err(CoreError::ActionCount { expected, got }.into());
            }
        }
        for (&i, a) in ids.iter().zip(actions) {
            check_action(i, a)?;
            let done = self.env(i).expect("an env not out is home").is_done();
            if done && !self.pool.config().auto_reset {
                return Err(CoreError::EpisodeOver { env: i }.into());
            }
        }
        if self.parked.is_empty() && !ids.is_empty() {
            self.parked = self.pool.lend_envs().into_iter().map(Some).collect();
        }
        let threads = self.pool.thread_pool().clone();
        for (k, &i) in ids.iter().enumerate() {
            let mut env = self.parked[i].take().expect("checked: not out");
            let mut out = self.outs[i].take().expect("an env's buffers go with it");
            let seed = env.is_done().then(|| self.pool.next_scene_seed(i));
            let (action, grasp) = (actions[k], grasp.is_some_and(|g| g[k]));
            self.out[i] = true;
            self.num_out += 1;
            let finished = self.finished.clone();
            let grouping = self.grouping.clone();
            threads.spawn(move || {
                let EnvOut {
                    points,
                    joints,
                    groups,
                } = &mut *out;
                let result = catch_unwind(AssertUnwindSafe(|| {
                    let slot = ObsSlot {
                        points: &mut *points,
                        joints,
                    };
                    match seed {
                        Some(s) => env.reset_into(s, slot),
                        None => env.step_into(&action, grasp, slot).map(|_| ()),
                    }?;
                    if let Some(spec) = &grouping {
                        group_points(spec, points, groups);
                    }
                    Ok::<(), CoreError>(())
                }));
                let result = match result {
                    Ok(r) => r.map_err(AsyncError::from),
                    Err(panic) => Err(AsyncError::Panicked {
                        env: i,
                        message: panic_message(&panic),
                    }),
                };
                finished.push(Done {
                    env,
                    id: i,
                    out,
                    was_reset: seed.is_some(),
                    result,
                });
            });
        }
        Ok(())
    }

    /// Waits until `batch_size` envs have finished and returns their ids, first finished
    /// first (their rows are in `batch()`). Refused at once, never a hang, when fewer than
    /// `batch_size` are in flight. An env's failure is returned after every env of the batch
    /// was taken back.
    pub fn recv(&mut self) -> Result<&[usize], AsyncError> {
        self.check_recv()?;
        let taken: Vec<Done> = {
            let mut queue = self.finished.queue.lock().unwrap();
            while queue.len() < self.batch_size {
                queue = self.finished.changed.wait(queue).unwrap();
            }
            queue.drain(..self.batch_size).collect()
        };
        self.take_back(taken)
    }

    /// `recv` without waiting: None while fewer than `batch_size` envs have finished.
    pub fn try_recv(&mut self) -> Result<Option<&[usize]>, AsyncError> {
        self.check_recv()?;
        let taken: Vec<Done> = {
            let mut queue = self.finished.queue.lock().unwrap();
            if queue.len() < self.batch_size {
                return Ok(None);
            }
            queue.drain(..self.batch_size).collect()
        };
        self.take_back(taken).map(Some)
    }

    fn check_recv(&self) -> Result<(), AsyncError> {
        if self.num_out < self.batch_size {
            return Err(AsyncError::NotEnoughInFlight {
                in_flight: self.num_out,
                batch_size: self.batch_size,
            });
        }
        Ok(())
    }

    /// Parks the finished envs, writes their rows into the batch, and returns the envs to the
    /// pool once none is out.
    fn take_back(&mut self, taken: impl IntoIterator<Item = Done>) -> Result<&[usize], AsyncError> {
        self.received.clear();
        let mut first_error = None;
        let batch = &mut self.pool.batch;
        let p = batch.points.len() / self.out.len();
        let g = batch.groups.len() / self.out.len();
        let points = Arc::make_mut(&mut batch.points);
        let joints = Arc::make_mut(&mut batch.joints);
        let groups = Arc::make_mut(&mut batch.groups);
        for done in taken {
            let i = done.id;
            points[i * p..(i + 1) * p].copy_from_slice(&done.out.points);
            joints[i * JOINT_DIMS..(i + 1) * JOINT_DIMS].copy_from_slice(&done.out.joints);
            groups[i * g..(i + 1) * g].copy_from_slice(&done.out.groups);
            batch.infos[i] = done.env.info;
            batch.remaining[i] = done.env.remaining();
            batch.was_reset[i] = done.was_reset;
            if let Err(e) = done.result {
                first_error.get_or_insert(e);
            }
            self.parked[i] = Some(done.env);
            self.outs[i] = Some(done.out);
            self.out[i] = false;
            self.num_out -= 1;
            self.received.push(i);
        }
        if self.num_out == 0 {
            let envs = self
                .parked
                .drain(..)
                .map(|e| e.expect("none out"))
                .collect();
            self.pool.return_envs(envs);
        }
        match first_error {
            Some(e) => Err(e),
            None => Ok(&self.received),
        }
    }
}

impl Drop for AsyncPool {
    /// Waits for the envs still being stepped (on a thread of the pool itself, by running its
    /// queued jobs), so that every env is freed here, not on a worker afterwards.
    fn drop(&mut self) {
        let threads = self.pool.thread_pool().clone();
        let all_back = |queue: &VecDeque<Done>| queue.len() == self.num_out;
        loop {
            if all_back(&self.finished.queue.lock().unwrap()) {
                break;
            }
            // On a thread of this pool, run its queued jobs (the lock is not held: a job run
            // here pushes into the queue); elsewhere, or with nothing queued, wait for one.
            if matches!(threads.yield_now(), Some(rayon::Yield::Executed)) {
                continue;
            }
            let queue = self.finished.queue.lock().unwrap();
            if all_back(&queue) {
                break;
            }
            drop(
                self.finished
                    .changed
                    .wait_timeout(queue, Duration::from_millis(5))
                    .unwrap(),
            );
        }
        let left: Vec<Done> = self.finished.queue.lock().unwrap().drain(..).collect();
        drop(left);
    }
}

fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::EnvConfig;
    use crate::pool::PoolConfig;
    use crate::scripted::TopDownGrasp;

    fn pool(num_envs: usize, threads: usize) -> EnvPool {
        grouped_pool(num_envs, threads, None)
    }

    fn grouped_pool(num_envs: usize, threads: usize, grouping: Option<GroupingSpec>) -> EnvPool {
        let cfg = PoolConfig {
            num_envs,
            threads,
            seed: 7,
            auto_reset: true,
            env: EnvConfig {
                num_points: 512,
                max_target_points: 128,
                grouping,
                ..Default::default()
            },
        };
        EnvPool::new(cfg, &crate::deps_dir()).unwrap()
    }

    fn two_levels() -> GroupingSpec {
        let level = |npoint, radius_m, nsample| crate::grouping::GroupLevel {
            npoint,
            radius_m,
            nsample,
        };
        GroupingSpec {
            levels: vec![level(64, 0.1, 16), level(16, 0.2, 8)],
        }
    }

    /// One env's row: points, joints, grouping indices, and its info as text.
    type Row = (Vec<f32>, Vec<f32>, Vec<u16>, String);

    fn row(batch: &Batch, i: usize) -> Row {
        (
            batch.points_of(i).to_vec(),
            batch.joints_of(i).to_vec(),
            batch.groups_of(i).to_vec(),
            format!(
                "{:?} {} {}",
                batch.infos[i], batch.remaining[i], batch.was_reset[i]
            ),
        )
    }

    /// The scripted policy's action for env `i` (a new episode gets a new policy).
    fn act(policies: &mut [TopDownGrasp], env: &Env, i: usize) -> ([f32; 6], bool) {
        if env.is_done() {
            policies[i] = TopDownGrasp::new(0);
        }
        policies[i].act(env)
    }

    const STEPS: usize = 12;

    /// Every env's rows over `STEPS` synchronous steps of the whole pool.
    fn synchronous(n: usize, grouping: Option<GroupingSpec>) -> Vec<Vec<Row>> {
        let mut pool = grouped_pool(n, 2, grouping);
        let mut policies: Vec<_> = (0..n).map(|_| TopDownGrasp::new(0)).collect();
        let mut rows = vec![Vec::new(); n];
        for _ in 0..STEPS {
            let (actions, grasp): (Vec<_>, Vec<_>) = (0..n)
                .map(|i| act(&mut policies, pool.env(i).unwrap(), i))
                .unzip();
            let batch = pool.step(&actions, Some(&grasp)).unwrap();
            for (i, r) in rows.iter_mut().enumerate() {
                r.push(row(batch, i));
            }
        }
        rows
    }

    #[test]
    fn send_recv_returns_each_env_once_with_the_synchronous_observations() {
        send_recv_matches_synchronous(None);
    }

    #[test]
    fn send_recv_computes_the_grouping_a_pool_step_does() {
        send_recv_matches_synchronous(Some(two_levels()));
    }

    fn send_recv_matches_synchronous(grouping: Option<GroupingSpec>) {
        let n = 4;
        let grouped = grouping.is_some();
        let expected = synchronous(n, grouping.clone());
        let mut pool = AsyncPool::new(grouped_pool(n, 2, grouping), 2).unwrap();
        let mut policies: Vec<_> = (0..n).map(|_| TopDownGrasp::new(0)).collect();
        let mut rows = vec![Vec::new(); n];
        let send = |pool: &mut AsyncPool, policies: &mut [TopDownGrasp], ids: &[usize]| {
            let (actions, grasp): (Vec<_>, Vec<_>) = ids
                .iter()
                .map(|&i| act(policies, pool.env(i).unwrap(), i))
                .unzip();
            pool.send(ids, &actions, Some(&grasp)).unwrap();
        };
        let all: Vec<usize> = (0..n).collect();
        send(&mut pool, &mut policies, &all);
        assert_eq!(pool.in_flight(), n);
        assert!(matches!(
            pool.pool_mut(),
            Err(AsyncError::Busy { in_flight: 4 })
        ));
        let mut sent = vec![1; n];
        let mut received = vec![0; n];
        // Every received env is sent again (past STEPS too, so that batch_size stay out).
        while received.iter().any(|&r| r < STEPS) {
            let ids = pool.recv().unwrap().to_vec();
            assert_eq!(ids.len(), 2, "batch_size envs per recv");
            for &i in &ids {
                received[i] += 1;
                assert_eq!(received[i], sent[i], "env {i} came back once per send");
                rows[i].push(row(pool.batch(), i));
                sent[i] += 1;
            }
            send(&mut pool, &mut policies, &ids);
        }
        while pool.in_flight() > 0 {
            let ids = loop {
                match pool.try_recv().unwrap() {
                    Some(ids) => break ids.to_vec(),
                    None => std::thread::sleep(Duration::from_millis(1)),
                }
            };
            for &i in &ids {
                received[i] += 1;
            }
        }
        assert_eq!(received, sent);
        for r in &mut rows {
            r.truncate(STEPS);
        }
        assert_eq!(pool.in_flight(), 0);
        assert!(pool.pool_mut().is_ok(), "envs are home again");
        assert_eq!(
            rows, expected,
            "the same rows as synchronous stepping, bit for bit"
        );
        assert_eq!(rows[0][0].2.is_empty(), !grouped);
    }

    #[test]
    fn stepping_a_subset_gives_each_env_the_rows_of_a_full_step() {
        let n = 3;
        let expected = synchronous(n, None);
        let mut pool = pool(n, 1);
        let mut policies: Vec<_> = (0..n).map(|_| TopDownGrasp::new(0)).collect();
        let mut rows = vec![Vec::new(); n];
        for step in 0..STEPS {
            // Env 1 steps alone, envs 2 and 0 (in that order) together.
            for ids in [vec![1], vec![2, 0]] {
                let (actions, grasp): (Vec<_>, Vec<_>) = ids
                    .iter()
                    .map(|&i| act(&mut policies, pool.env(i).unwrap(), i))
                    .unzip();
                let batch = pool.step_envs(&ids, &actions, Some(&grasp)).unwrap();
                for &i in &ids {
                    rows[i].push(row(batch, i));
                }
                if step == 0 && ids == [1] {
                    assert!(!batch.was_reset[0], "envs not stepped are not marked reset");
                }
            }
        }
        assert_eq!(rows, expected);
        let a = [[0.0f32; 6]];
        assert!(matches!(
            pool.step_envs(&[3], &a, None),
            Err(CoreError::UnknownEnv { env: 3, size: 3 })
        ));
        assert!(matches!(
            pool.step_envs(&[1, 1], &[[0.0; 6]; 2], None),
            Err(CoreError::DuplicateEnv { env: 1 })
        ));
        assert!(matches!(
            pool.step_envs(&[0, 1], &a, None),
            Err(CoreError::ActionCount {
                expected: 2,
                got: 1
            })
        ));
    }

    #[test]
    fn bad_sends_and_receives_are_refused_and_change_nothing() {
        assert!(matches!(
            AsyncPool::new(pool(2, 1), 3),
            Err(AsyncError::BatchSize { batch_size: 3, .. })
        ));
        let mut pool = AsyncPool::new(pool(2, 1), 1).unwrap();
        assert!(matches!(
            pool.recv(),
            Err(AsyncError::NotEnoughInFlight { in_flight: 0, .. })
        ));
        let a = [[0.0f32; 6]];
        pool.send(&[1], &a, None).unwrap();
        let e = pool.send(&[1], &a, None).unwrap_err();
        assert!(matches!(e, AsyncError::EnvInFlight { env: 1 }), "{e}");
        assert!(e.to_string().contains("env 1"));
        assert!(matches!(
            pool.send(&[0, 0], &[[0.0; 6]; 2], None),
            Err(AsyncError::Core(CoreError::DuplicateEnv { env: 0 }))
        ));
        assert!(matches!(
            pool.send(&[2], &a, None),
            Err(AsyncError::Core(CoreError::UnknownEnv { env: 2, .. }))
        ));
        assert!(matches!(
            pool.send(&[0], &[[f32::NAN; 6]], None),
            Err(AsyncError::Core(CoreError::NonFiniteAction { env: 0, .. }))
        ));
        assert!(matches!(
            pool.send(&[0], &a, Some(&[true, false])),
            Err(AsyncError::Core(CoreError::ActionCount { .. }))
        ));
        assert_eq!(pool.in_flight(), 1);
        assert_eq!(pool.recv().unwrap(), &[1]);
        // Env 1 was never reset: its send reset it.
        assert!(pool.batch().was_reset[1]);
        assert_eq!(pool.in_flight(), 0);
    }

    #[test]
    fn dropping_a_pool_with_envs_in_flight_waits_for_them_on_any_thread() {
        // Off the pool's threads.
        let mut p = AsyncPool::new(pool(2, 1), 2).unwrap();
        p.send(&[0, 1], &[[0.0; 6]; 2], None).unwrap();
        drop(p);
        // On the pool's only thread: the drop runs the queued jobs itself.
        let mut p = AsyncPool::new(pool(2, 1), 1).unwrap();
        let threads = p.pool.thread_pool().clone();
        p.send(&[0, 1], &[[0.0; 6]; 2], None).unwrap();
        threads.install(move || drop(p));
    }
}
