//! A batch of envs stepped in parallel on a rayon pool of its own, writing every env's
//! observation into one contiguous batch. Env `i`'s k-th scene is drawn from
//! `mix_seed(seed, i, k)`, so results do not depend on the number of threads.

use std::path::Path;
use std::sync::Arc;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::EnvConfig;
use crate::env::{Env, JOINT_DIMS, check_action};
use crate::episode::StepInfo;
use crate::error::CoreError;
use crate::objects::catalogue;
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

/// Observations and infos of the whole pool, one contiguous buffer per field.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// (B, P, 4) float32: x, y, z in the env's `ee` frame, mask (0 target, 1 obstacle).
    pub points: Vec<f32>,
    /// (B, 9) float32: 7 arm joints and 2 finger positions.
    pub joints: Vec<f32>,
    /// (B,) steps left in each episode.
    pub remaining: Vec<u32>,
    pub infos: Vec<StepInfo>,
    /// (B,) env i was reset by the last call (for `step`: auto-reset, its action ignored).
    pub was_reset: Vec<bool>,
}

pub struct EnvPool {
    envs: Vec<Env>,
    episodes: Vec<u64>,
    threads: Arc<rayon::ThreadPool>,
    cfg: PoolConfig,
    pub batch: Batch,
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
        let envs = (0..cfg.num_envs)
            .map(|i| Env::with_catalogue(i, cfg.env.clone(), deps_dir, objects.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        let b = cfg.num_envs;
        let batch = Batch {
            points: vec![0.0; b * 4 * cfg.env.num_points],
            joints: vec![0.0; b * JOINT_DIMS],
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
        let mut plan: Vec<Option<u64>> = vec![None; self.envs.len()];
        for (k, &i) in all.iter().enumerate() {
            let seed = match seeds {
                Some(s) => s[k],
                None => self.scene_seed(i, self.episodes[i]),
            };
            self.episodes[i] += 1;
            plan[i] = Some(seed);
        }
        let envs = &mut self.envs;
        let results: Vec<Result<(), CoreError>> = self.threads.install(|| {
            envs.par_iter_mut()
                .zip(plan.par_iter())
                .map(|(env, seed)| seed.map_or(Ok(()), |s| env.reset(s)))
                .collect()
        });
        results.into_iter().collect::<Result<(), _>>()?;
        self.gather();
        for (flag, seed) in self.batch.was_reset.iter_mut().zip(&plan) {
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
        if actions.len() != self.envs.len() {
            return Err(CoreError::ActionCount {
                expected: self.envs.len(),
                got: actions.len(),
            });
        }
        if let Some(g) = grasp
            && g.len() != self.envs.len()
        {
            return Err(CoreError::ActionCount {
                expected: self.envs.len(),
                got: g.len(),
            });
        }
        for (env, a) in actions.iter().enumerate() {
            check_action(env, a)?;
        }
        if !self.cfg.auto_reset
            && let Some(env) = self.envs.iter().position(|e| e.is_done())
        {
            return Err(CoreError::EpisodeOver { env });
        }
        let seeds: Vec<Option<u64>> = (0..self.envs.len())
            .map(|i| {
                self.envs[i]
                    .is_done()
                    .then(|| self.scene_seed(i, self.episodes[i]))
            })
            .collect();
        for (i, s) in seeds.iter().enumerate() {
            if s.is_some() {
                self.episodes[i] += 1;
            }
        }
        let envs = &mut self.envs;
        let results: Vec<Result<(), CoreError>> = self.threads.install(|| {
            envs.par_iter_mut()
                .zip(actions.par_iter())
                .zip(seeds.par_iter())
                .enumerate()
                .map(|(i, ((env, a), seed))| match seed {
                    Some(s) => env.reset(*s),
                    None => env.step(a, grasp.is_some_and(|g| g[i])).map(|_| ()),
                })
                .collect()
        });
        results.into_iter().collect::<Result<(), _>>()?;
        self.gather();
        for (flag, seed) in self.batch.was_reset.iter_mut().zip(&seeds) {
            *flag = seed.is_some();
        }
        Ok(&self.batch)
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
        let envs = &mut self.envs;
        let results: Vec<Result<(), CoreError>> = self.threads.install(|| {
            envs.par_iter_mut()
                .enumerate()
                .filter(|(i, _)| selected[*i])
                .map(|(i, env)| env.step(&actions[i], grasp[i]).map(|_| ()))
                .collect()
        });
        results.into_iter().collect::<Result<(), _>>()?;
        self.gather();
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

    /// Copies each env's observation into the batch buffers.
    fn gather(&mut self) {
        let p = 4 * self.cfg.env.num_points;
        for (i, env) in self.envs.iter().enumerate() {
            self.batch.points[i * p..(i + 1) * p].copy_from_slice(&env.points);
            self.batch.joints[i * JOINT_DIMS..(i + 1) * JOINT_DIMS].copy_from_slice(&env.joints);
            self.batch.remaining[i] = env.remaining();
            self.batch.infos[i] = env.info;
        }
    }
}
