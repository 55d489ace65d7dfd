//! A batch of envs stepped in parallel on a rayon pool of its own, every env writing its
//! observation straight into its slot of one contiguous batch (no gather, no per-step
//! allocation). Env `i`'s k-th scene is drawn from
//! `mix_seed(seed, i, k)`, so results do not depend on the number of threads.

use std::path::Path;
use std::sync::Arc;

use rayon::iter::Either;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::EnvConfig;
use crate::env::{Env, GraspProbe, JOINT_DIMS, ObsSlot, check_action};
use crate::env_state::{EnvState, StateError};
use crate::episode::StepInfo;
use crate::error::CoreError;
use crate::grouping::{GroupScratch, GroupingSpec, group_cloud};
use crate::objects::catalogue;
use crate::render::Frame;
use crate::rng::mix_seed;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoolConfig {
    pub num_envs: usize,
    /// Worker threads; 0 means one per core.
    pub threads: usize,
    pub seed: u64,
    /// Step a finished env by resetting it (gymnasium's next-step autoreset).
    pub auto_reset: bool,
    pub env: EnvConfig,
}

impl Default for PoolConfig {
    fn default() -> Self {
        Self {
            num_envs: 4,
            threads: 0,
            seed: 0,
            auto_reset: true,
            env: EnvConfig::default(),
        }
    }
}

/// Observations and infos of the whole pool, one contiguous buffer per field. Each env writes
/// its observation straight into its slot of `points` and `joints`; those two are shared
/// (`Arc`) with whoever encodes them (a reply still being sent), so a step writes in place when
/// nobody else holds them and into a fresh copy otherwise (`Arc::make_mut`).
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// (B, P, 4) float32: x, y, z in the env's `ee` frame, mask (0 target, 1 obstacle).
    pub points: Arc<Vec<f32>>,
    /// (B, 9) float32: 7 arm joints and 2 finger positions.
    pub joints: Arc<Vec<f32>>,
    /// (B, G) PointNet++ grouping indices of each env's points (`EnvConfig::grouping`; empty
    /// without it), computed beside the cloud, shared as `points` is.
    pub groups: Arc<Vec<u16>>,
    /// (B,) steps left in each episode.
    pub remaining: Vec<u32>,
    pub infos: Vec<StepInfo>,
    /// (B,) env i was reset by the last call (for `step`: auto-reset, its action ignored).
    pub was_reset: Vec<bool>,
}

impl Batch {
    /// Env `i`'s points, (P, 4).
    pub fn points_of(&self, i: usize) -> &[f32] {
        let p = self.points.len() / self.infos.len();
        &self.points[i * p..(i + 1) * p]
    }

    /// Env `i`'s grouping indices, (G,) (empty without `EnvConfig::grouping`).
    pub fn groups_of(&self, i: usize) -> &[u16] {
        let g = self.groups.len() / self.infos.len();
        &self.groups[i * g..(i + 1) * g]
    }

    /// Env `i`'s joints, (9,).
    pub fn joints_of(&self, i: usize) -> &[f32; JOINT_DIMS] {
        self.joints[i * JOINT_DIMS..(i + 1) * JOINT_DIMS]
            .try_into()
            .expect("JOINT_DIMS values an env")
    }
}

/// Pools made in this process so far (where the next one's render slots start).
static POOLS_MADE: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

pub struct EnvPool {
    envs: Vec<Env>,
    episodes: Vec<u64>,
    threads: Arc<rayon::ThreadPool>,
    cfg: PoolConfig,
    pub batch: Batch,
    /// Per call, per env: the scene seed it is reset to, if any (kept to not allocate a step).
    seeds: Vec<Option<u64>>,
    /// Per call, per env: the error it ended with, if any.
    errors: Vec<Option<CoreError>>,
}

impl EnvPool {
    /// A pool with its own `cfg.threads` worker threads.
    pub fn new(cfg: PoolConfig, deps_dir: &Path) -> Result<Self, CoreError> {
        let threads = rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.threads)
            .thread_name(|i| format!("hcg-env-{i}"))
            .build()
            .map_err(|e| CoreError::ThreadPool(e.to_string()))?;
        Self::with_thread_pool(cfg, deps_dir, Arc::new(threads))
    }

    /// A pool stepped on a rayon pool shared with others (a server's pools share one, so that
    /// many pools do not oversubscribe the cores); `cfg.threads` is ignored.
    pub fn with_thread_pool(
        cfg: PoolConfig,
        deps_dir: &Path,
        threads: Arc<rayon::ThreadPool>,
    ) -> Result<Self, CoreError> {
        cfg.env.validate()?;
        if cfg.num_envs == 0 {
            return Err(CoreError::Config {
                field: "num_envs",
                value: "0".into(),
                reason: "a pool needs at least one env".into(),
            });
        }
        let objects = Arc::new(catalogue(cfg.env.object_set, cfg.env.split, deps_dir)?);
        if objects.is_empty() {
            return Err(CoreError::Config {
                field: "split",
                value: format!("{:?}", cfg.env.split),
                reason: "no objects in that split".into(),
            });
        }
        // Rayon splits the envs into contiguous runs, one per thread, so giving each run its
        // own render slot lets the threads rasterize without waiting for one another; each
        // new pool starts one slot further, so small pools stepped side by side (a server's
        // clients) do not all land in slot 0.
        let slots = threads.current_num_threads().max(1);
        let first = POOLS_MADE.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let n = cfg.num_envs;
        let envs = (0..n)
            .map(|i| {
                let slot = (first + i * slots / n) % slots;
                Env::with_catalogue(i, cfg.env.clone(), deps_dir, objects.clone(), slot)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let b = cfg.num_envs;
        let batch = Batch {
            points: Arc::new(vec![0.0; b * 4 * cfg.env.num_points]),
            joints: Arc::new(vec![0.0; b * JOINT_DIMS]),
            groups: Arc::new(vec![
                0;
                b * cfg
                    .env
                    .grouping
                    .as_ref()
                    .map_or(0, |g| g.indices_per_env())
            ]),
            remaining: vec![0; b],
            infos: vec![StepInfo::default(); b],
            was_reset: vec![false; b],
        };
        Ok(Self {
            envs,
            episodes: vec![0; b],
            threads,
            cfg,
            batch,
            seeds: vec![None; b],
            errors: (0..b).map(|_| None).collect(),
        })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    pub fn config(&self) -> &PoolConfig {
        &self.cfg
    }
    pub fn env(&self, i: usize) -> Option<&Env> {
        self.envs.get(i)
    }
    pub fn env_mut(&mut self, i: usize) -> Option<&mut Env> {
        self.envs.get_mut(i)
    }
    pub fn num_threads(&self) -> usize {
        self.threads.current_num_threads()
    }

    /// The scene seed of env `i`'s `k`-th episode.
    pub fn scene_seed(&self, env: usize, episode: u64) -> u64 {
        mix_seed(&[self.cfg.seed, env as u64, episode])
    }

    /// Resets the envs in `ids` (all when empty), with explicit scene seeds if given.
    pub fn reset(&mut self, ids: &[usize], seeds: Option<&[u64]>) -> Result<&Batch, CoreError> {
        let all: Vec<usize> = if ids.is_empty() {
            (0..self.envs.len()).collect()
        } else {
            ids.to_vec()
        };
        for &i in &all {
            if i >= self.envs.len() {
                return Err(CoreError::UnknownEnv {
                    env: i,
                    size: self.envs.len(),
                });
            }
        }
        if let Some(s) = seeds
            && s.len() != all.len()
        {
            return Err(CoreError::Config {
                field: "seeds",
                value: s.len().to_string(),
                reason: format!("need one seed per env reset ({})", all.len()),
            });
        }
        self.seeds.fill(None);
        for (k, &i) in all.iter().enumerate() {
            let seed = match seeds {
                Some(s) => s[k],
                None => self.scene_seed(i, self.episodes[i]),
            };
            self.episodes[i] += 1;
            self.seeds[i] = Some(seed);
        }
        let plan = &self.seeds;
        run_envs(
            &self.threads,
            &mut self.envs,
            &mut self.batch,
            &mut self.errors,
            self.cfg.env.grouping.as_ref(),
            |i, env, out| plan[i].map(|s| env.reset_into(s, out)),
        )?;
        for (flag, seed) in self.batch.was_reset.iter_mut().zip(&self.seeds) {
            *flag = seed.is_some();
        }
        Ok(&self.batch)
    }

    /// Steps every env with its action (`grasp[i]` asks env i to grasp now). All actions are
    /// checked before any env moves, so a bad request changes nothing.
    pub fn step(
        &mut self,
        actions: &[[f32; 6]],
        grasp: Option<&[bool]>,
    ) -> Result<&Batch, CoreError> {
        self.step_rows(self.envs.len(), Some, actions, grasp)
    }

    /// Steps only the envs in `ids`, each once: `actions[k]` and `grasp[k]` are env `ids[k]`'s,
    /// and a finished env is reset as `step` does. The others keep their state and their slots
    /// of the batch (their `was_reset` is false). An env's trajectory depends only on its own
    /// seed and actions, never on which envs stepped beside it.
    pub fn step_envs(
        &mut self,
        ids: &[usize],
        actions: &[[f32; 6]],
        grasp: Option<&[bool]>,
    ) -> Result<&Batch, CoreError> {
        let row = self.rows_of(ids)?;
        self.step_rows(ids.len(), |i| row[i], actions, grasp)
    }

    /// Steps env `i` with row `row_of(i)` of `actions` and `grasp` (`rows` of them), or leaves
    /// it alone when None. Everything is checked before any env moves.
    fn step_rows(
        &mut self,
        rows: usize,
        row_of: impl Fn(usize) -> Option<usize> + Sync,
        actions: &[[f32; 6]],
        grasp: Option<&[bool]>,
    ) -> Result<&Batch, CoreError> {
        if actions.len() != rows {
            return Err(CoreError::ActionCount {
                expected: rows,
                got: actions.len(),
            });
        }
        if let Some(g) = grasp
            && g.len() != rows
        {
            return Err(CoreError::ActionCount {
                expected: rows,
                got: g.len(),
            });
        }
        for i in 0..self.envs.len() {
            let Some(k) = row_of(i) else { continue };
            check_action(i, &actions[k])?;
            if !self.cfg.auto_reset && self.envs[i].is_done() {
                return Err(CoreError::EpisodeOver { env: i });
            }
        }
        for i in 0..self.envs.len() {
            self.seeds[i] = match row_of(i) {
                Some(_) if self.envs[i].is_done() => Some(self.next_scene_seed(i)),
                _ => None,
            };
        }
        let seeds = &self.seeds;
        run_envs(
            &self.threads,
            &mut self.envs,
            &mut self.batch,
            &mut self.errors,
            self.cfg.env.grouping.as_ref(),
            |i, env, out| {
                let k = row_of(i)?;
                Some(match seeds[i] {
                    Some(s) => env.reset_into(s, out),
                    None => env
                        .step_into(&actions[k], grasp.is_some_and(|g| g[k]), out)
                        .map(|_| ()),
                })
            },
        )?;
        for (flag, seed) in self.batch.was_reset.iter_mut().zip(&self.seeds) {
            *flag = seed.is_some();
        }
        Ok(&self.batch)
    }

    /// The saved states (`env_state` blobs) of the envs in `ids`, in that order, saved in
    /// parallel. The pool is not changed.
    pub fn save_states(&mut self, ids: &[usize]) -> Result<Vec<Vec<u8>>, CoreError> {
        self.map_envs(ids, |env| env.save_state().map(|s| s.encode()))?
            .into_iter()
            .collect()
    }

    /// What a grasp asked now would end in, for each env of `ids` (each at most once, each in
    /// an episode), probed in parallel; every env is left as it was (`Env::probe_grasp`).
    pub fn probe_grasps(&mut self, ids: &[usize]) -> Result<Vec<GraspProbe>, CoreError> {
        self.rows_of(ids)?;
        self.map_envs(ids, Env::probe_grasp)?.into_iter().collect()
    }

    /// Restores env `ids[k]` to the state in `blobs[k]` (saved by any env of a pool with the
    /// same env options), each env at most once, and writes their observations and infos into
    /// the batch (their `was_reset` false; the others keep their slots). Every blob is decoded
    /// and checked against the pool's options before any env changes. A restored env that
    /// ends is reset by the next step to this pool's next scene for it, as any env is.
    pub fn restore_states(&mut self, ids: &[usize], blobs: &[&[u8]]) -> Result<&Batch, CoreError> {
        if blobs.len() != ids.len() {
            return Err(CoreError::StateCount {
                expected: ids.len(),
                got: blobs.len(),
            });
        }
        let row = self.rows_of(ids)?;
        let mut states = Vec::with_capacity(blobs.len());
        let max_bytes = crate::env_state::max_blob_bytes(&self.cfg.env);
        for (k, blob) in blobs.iter().enumerate() {
            if blob.len() > max_bytes {
                return Err(CoreError::State {
                    env: ids[k],
                    source: StateError::Malformed(format!(
                        "{} bytes, more than a state of this pool can be ({max_bytes})",
                        blob.len()
                    )),
                });
            }
            let state = EnvState::decode(blob)
                .and_then(|s| s.check_compatible(&self.cfg.env).map(|()| s))
                .map_err(|source| CoreError::State {
                    env: ids[k],
                    source,
                })?;
            states.push(state);
        }
        let states = &states;
        run_envs(
            &self.threads,
            &mut self.envs,
            &mut self.batch,
            &mut self.errors,
            self.cfg.env.grouping.as_ref(),
            |i, env, out| row[i].map(|k| env.restore_state_into(&states[k], out)),
        )?;
        self.batch.was_reset.fill(false);
        Ok(&self.batch)
    }

    /// The scene seed of env `i`'s next episode, counted as begun.
    pub(crate) fn next_scene_seed(&mut self, i: usize) -> u64 {
        let seed = self.scene_seed(i, self.episodes[i]);
        self.episodes[i] += 1;
        seed
    }

    /// Lends every env out (the async pool steps them one by one); the pool has none until
    /// `return_envs`, and nothing but the async pool may use it meanwhile.
    pub(crate) fn lend_envs(&mut self) -> Vec<Env> {
        std::mem::take(&mut self.envs)
    }

    /// Takes back the envs `lend_envs` lent, in env-id order.
    pub(crate) fn return_envs(&mut self, envs: Vec<Env>) {
        debug_assert!(self.envs.is_empty() && envs.len() == self.cfg.num_envs);
        self.envs = envs;
    }

    /// The rayon pool the envs step on.
    pub(crate) fn thread_pool(&self) -> &Arc<rayon::ThreadPool> {
        &self.threads
    }

    /// Steps only the envs in `ids` (with `actions[i]` and `grasp[i]` indexed by env id);
    /// the others keep their state. Returns the infos of `ids`, in order.
    pub fn step_some(
        &mut self,
        ids: &[usize],
        actions: &[[f32; 6]],
        grasp: &[bool],
    ) -> Result<Vec<StepInfo>, CoreError> {
        if actions.len() != self.envs.len() || grasp.len() != self.envs.len() {
            return Err(CoreError::ActionCount {
                expected: self.envs.len(),
                got: actions.len().min(grasp.len()),
            });
        }
        let selected = self.selection(ids)?;
        for &i in ids {
            check_action(i, &actions[i])?;
            if self.envs[i].is_done() {
                return Err(CoreError::EpisodeOver { env: i });
            }
        }
        run_envs(
            &self.threads,
            &mut self.envs,
            &mut self.batch,
            &mut self.errors,
            self.cfg.env.grouping.as_ref(),
            |i, env, out| {
                selected[i].then(|| env.step_into(&actions[i], grasp[i], out).map(|_| ()))
            },
        )?;
        self.batch.was_reset.fill(false);
        Ok(ids.iter().map(|&i| self.batch.infos[i]).collect())
    }

    /// Runs `work` on each env of `ids` in parallel on the pool's threads; the results come
    /// back in `ids` order. For work that reads or renders envs (the expert's plans, pictures);
    /// steps go through `step` and `step_some`, which keep the batch.
    pub fn map_envs<R: Send>(
        &mut self,
        ids: &[usize],
        work: impl Fn(&mut Env) -> R + Sync,
    ) -> Result<Vec<R>, CoreError> {
        let mut slot = vec![usize::MAX; self.envs.len()];
        for (k, &i) in ids.iter().enumerate() {
            if i >= self.envs.len() {
                return Err(CoreError::UnknownEnv {
                    env: i,
                    size: self.envs.len(),
                });
            }
            slot[i] = k;
        }
        let envs = &mut self.envs;
        let mut out: Vec<(usize, R)> = self.threads.install(|| {
            envs.par_iter_mut()
                .enumerate()
                .filter(|(i, _)| slot[*i] != usize::MAX)
                .map(|(i, env)| (slot[i], work(env)))
                .collect()
        });
        out.sort_by_key(|(k, _)| *k);
        Ok(out.into_iter().map(|(_, r)| r).collect())
    }

    /// RGB pictures (rows top-down, 3 bytes a pixel) of the envs in `ids`, rendered in parallel
    /// and concatenated in `ids` order: the wrist camera, or the overview camera if `overview`.
    pub fn render_rgb(&mut self, ids: &[usize], overview: bool) -> Result<Vec<u8>, CoreError> {
        let pictures = self.map_envs(ids, |env| {
            let mut rgb = Vec::new();
            let drawn = if overview {
                env.render_overview(&mut rgb)
            } else {
                env.render_rgb(&mut rgb)
            };
            drawn.map(|_| rgb)
        })?;
        let mut out = Vec::new();
        for rgb in pictures {
            out.extend_from_slice(&rgb?);
        }
        Ok(out)
    }

    /// The depth + labels frames of envs `ids` with every pixel as drawn (`Env::whole_frame`).
    pub fn whole_frames(&mut self, ids: &[usize]) -> Result<Vec<Frame>, CoreError> {
        self.map_envs(ids, |env| env.whole_frame())?
            .into_iter()
            .collect()
    }

    /// Per env, its index in `ids` (None for envs `ids` leaves out), each env named at most
    /// once and within the pool.
    fn rows_of(&self, ids: &[usize]) -> Result<Vec<Option<usize>>, CoreError> {
        let mut row = vec![None; self.envs.len()];
        for (k, &i) in ids.iter().enumerate() {
            let slot = row.get_mut(i).ok_or(CoreError::UnknownEnv {
                env: i,
                size: self.envs.len(),
            })?;
            if slot.replace(k).is_some() {
                return Err(CoreError::DuplicateEnv { env: i });
            }
        }
        Ok(row)
    }

    /// Which envs `ids` names, checked against the pool size.
    fn selection(&self, ids: &[usize]) -> Result<Vec<bool>, CoreError> {
        let mut selected = vec![false; self.envs.len()];
        for &i in ids {
            if i >= self.envs.len() {
                return Err(CoreError::UnknownEnv {
                    env: i,
                    size: self.envs.len(),
                });
            }
            selected[i] = true;
        }
        Ok(selected)
    }
}

thread_local! {
    /// Each worker thread's grouping buffers (`group_cloud`), grown once.
    static GROUP_SCRATCH: std::cell::RefCell<GroupScratch> = Default::default();
}

/// `group_cloud` of one env's points into `out`, with this thread's scratch buffers.
pub(crate) fn group_points(spec: &GroupingSpec, points: &[f32], out: &mut [u16]) {
    GROUP_SCRATCH.with_borrow_mut(|scratch| group_cloud(spec, points, scratch, out));
}

/// Runs `work(i, env, slot)` for every env in parallel, each writing its observation straight
/// into its slot of the batch, then its grouping indices (with `grouping`), info and steps
/// left; `work` returns `None` for an env it leaves alone (its slot keeps what it held). The
/// first env's error (by id) is returned, after every env has run.
fn run_envs(
    threads: &rayon::ThreadPool,
    envs: &mut [Env],
    batch: &mut Batch,
    errors: &mut [Option<CoreError>],
    grouping: Option<&GroupingSpec>,
    work: impl Fn(usize, &mut Env, ObsSlot<'_>) -> Option<Result<(), CoreError>> + Sync,
) -> Result<(), CoreError> {
    let p = batch.points.len() / envs.len();
    let g = batch.groups.len() / envs.len();
    let points = Arc::make_mut(&mut batch.points);
    let joints = Arc::make_mut(&mut batch.joints);
    let groups = Arc::make_mut(&mut batch.groups);
    // One grouping slot per env, or none for any env without grouping.
    let group_slots = match grouping {
        Some(_) if g > 0 => Either::Left(groups.par_chunks_mut(g).map(Some)),
        _ => Either::Right((0..envs.len()).into_par_iter().map(|_| None)),
    };
    threads.install(|| {
        envs.par_iter_mut()
            .zip(points.par_chunks_mut(p))
            .zip(joints.par_chunks_mut(JOINT_DIMS))
            .zip(group_slots)
            .zip(batch.infos.par_iter_mut())
            .zip(batch.remaining.par_iter_mut())
            .zip(errors.par_iter_mut())
            .enumerate()
            .for_each(
                |(i, ((((((env, points), joints), group), info), remaining), error))| {
                    let slot = ObsSlot {
                        points: &mut *points,
                        joints,
                    };
                    *error = match work(i, env, slot) {
                        None => return,
                        Some(done) => done.err(),
                    };
                    if let (Some(spec), Some(out), None) = (grouping, group, &error) {
                        group_points(spec, points, out);
                    }
                    *info = env.info;
                    *remaining = env.remaining();
                },
            )
    });
    match errors.iter_mut().find_map(Option::take) {
        Some(e) => {
            errors.iter_mut().for_each(|e| *e = None);
            Err(e)
        }
        None => Ok(()),
    }
}
