//! One grasping env: a seeded scene compiled in MuJoCo, the Panda driven by `ee`-frame
//! actions, the wrist camera's aggregated cloud, and the episode rules.
//!
//! This file holds the env's state and its lifecycle (`new`, `reset`, `step`); each part of a
//! step lives in a file of its own: `build` (scene building), `arm` (arm control), `grasp`
//! (grasp trigger and execution), `observe` (render and cloud into the observation), `pictures`
//! (RGB for people), `state` (what tools and the expert read), `snapshot` (saving and
//! restoring the env's state, `env_state`). The env writes its observation
//! into the slot it is given (`reset_into`, `step_into`): an env of a pool writes straight into
//! the pool's batch, a standalone env (`reset`, `step`) into buffers of its own. It knows
//! nothing of threads, of any wire format, or of the expert that plans on it.

mod arm;
mod build;
mod grasp;
mod observe;
mod pictures;
mod sim;
mod snapshot;
mod state;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::camera::Intrinsics;
use crate::cloud::{CloudConfig, CloudMemory};
use crate::config::EnvConfig;
use crate::episode::{StepInfo, Termination};
use crate::error::CoreError;
use crate::objects::{ObjectModel, catalogue};
use crate::render::{CloudOnlyCounts, Frame, Renderer};
use crate::rng::{Rng, mix_seed};

pub use grasp::GraspProbe;
pub use state::{ObjectState, SceneState};

use sim::Sim;

/// Wall-clock seconds spent in each part of the steps so far (for benchmarks). `physics_s` and
/// `ik_s` are the arm's control steps; `grasp_s` a grasp's close and lift (its own physics and
/// IK, several control steps' worth, once an episode). Resets are counted apart (`resets`,
/// `reset_s`: building the scene and its first frame), outside `total_s`.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepTimings {
    pub steps: u64,
    pub resets: u64,
    pub reset_s: f64,
    pub ik_s: f64,
    pub physics_s: f64,
    pub grasp_s: f64,
    pub render_s: f64,
    pub cloud_s: f64,
    pub total_s: f64,
}

/// Refuses an action with a NaN or infinite component, naming env and index.
pub fn check_action(env: usize, action: &[f32; 6]) -> Result<(), CoreError> {
    match action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        Some((index, &value)) => Err(CoreError::NonFiniteAction { env, index, value }),
        None => Ok(()),
    }
}

/// Number of joint values in an observation: 7 arm + 2 fingers (`robot::OBSERVED_JOINTS`).
pub const JOINT_DIMS: usize = crate::robot::OBSERVED_JOINTS;

/// Where an env writes its observation: `num_points` x (x, y, z, mask) points in the `ee`
/// frame and `JOINT_DIMS` joint values. A pool hands out slices of its batch.
pub struct ObsSlot<'a> {
    pub points: &'a mut [f32],
    pub joints: &'a mut [f32],
}

/// A standalone env's own observation, allocated on its first reset (an env of a pool never
/// allocates one: it writes into the pool's batch).
#[derive(Default)]
struct OwnObservation {
    points: Vec<f32>,
    joints: [f32; JOINT_DIMS],
}

pub struct Env {
    id: usize,
    cfg: EnvConfig,
    cloud_cfg: CloudConfig,
    deps_dir: PathBuf,
    catalogue: Arc<Vec<ObjectModel>>,
    intrinsics: Intrinsics,
    renderer: Renderer,
    sim: Option<Sim>,
    cloud: CloudMemory,
    frame: Frame,
    obs_rng: Rng,
    /// `obs_rng` before the last observation was drawn (a saved state draws it again).
    obs_rng_before_observe: Rng,
    /// `env_state::compat_key` of `cfg`, which saved states carry.
    compat_key: u64,
    episode: u64,
    scene_seed: u64,
    t: u32,
    done: bool,
    own: OwnObservation,
    pub info: StepInfo,
    pub timings: StepTimings,
}

/// Sends MuJoCo's messages to the `log`/`tracing` target `mujoco` instead of its default
/// handler, which appends warnings to `MUJOCO_LOG.TXT` in the working directory (tests and
/// tools would write it into the source tree). Done once, before the first env's model loads;
/// `hcg-server serve` does it at start-up already.
fn route_mujoco_logs() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    // SAFETY: the first env is made before any MuJoCo model exists in this process, so no
    // thread uses MuJoCo while the handler is set; later calls return at once.
    ONCE.call_once(|| unsafe { mujoco_rs::logging::install_logging_hook() });
}

impl Env {
    /// A new env; call `reset` before stepping.
    pub fn new(id: usize, cfg: EnvConfig, deps_dir: &Path) -> Result<Self, CoreError> {
        cfg.validate()?;
        let objects = catalogue(cfg.object_set, cfg.split, deps_dir)?;
        if objects.is_empty() {
            return Err(CoreError::Config {
                field: "split",
                value: format!("{:?}", cfg.split),
                reason: "this object set has no objects in that split".into(),
            });
        }
        Self::with_catalogue(id, cfg, deps_dir, Arc::new(objects), 0)
    }

    /// Like `new`, sharing an already loaded catalogue, rendering in OSMesa render slot
    /// `render_slot` (`render::Renderer::new`).
    pub fn with_catalogue(
        id: usize,
        cfg: EnvConfig,
        deps_dir: &Path,
        catalogue: Arc<Vec<ObjectModel>>,
        render_slot: usize,
    ) -> Result<Self, CoreError> {
        cfg.validate()?;
        route_mujoco_logs();
        let cloud_cfg = CloudConfig {
            num_points: cfg.num_points,
            max_target_points: cfg.max_target_points,
            first_frame_points: cfg.first_frame_points,
            frame_points: cfg.frame_points,
        };
        Ok(Self {
            id,
            intrinsics: Intrinsics::from_fov(cfg.image_size, cfg.fov_deg),
            renderer: Renderer::new(cfg.image_size, cfg.near_m, cfg.far_m, render_slot)?,
            frame: Frame::new(cfg.image_size),
            cloud_cfg,
            deps_dir: deps_dir.to_path_buf(),
            catalogue,
            sim: None,
            cloud: CloudMemory::default(),
            obs_rng: Rng::new(0),
            obs_rng_before_observe: Rng::new(0),
            compat_key: crate::env_state::compat_key(&cfg),
            episode: 0,
            scene_seed: 0,
            t: 0,
            done: true,
            own: OwnObservation::default(),
            info: StepInfo::default(),
            timings: StepTimings::default(),
            cfg,
        })
    }

    pub fn id(&self) -> usize {
        self.id
    }
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }
    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }
    pub fn is_done(&self) -> bool {
        self.done
    }
    pub fn steps_taken(&self) -> u32 {
        self.t
    }
    pub fn remaining(&self) -> u32 {
        self.cfg.horizon.saturating_sub(self.t)
    }
    pub fn scene_seed(&self) -> u64 {
        self.scene_seed
    }

    /// Obstacles of the current scene (its layout less the target); 0 before the first reset.
    pub fn num_obstacles(&self) -> u32 {
        self.sim
            .as_ref()
            .map_or(0, |sim| sim.layout.len().saturating_sub(1) as u32)
    }
    /// A standalone env's last observation: `num_points` x (x, y, z, mask) in the `ee` frame
    /// (empty for an env of a pool: its observation is in the pool's batch).
    pub fn points(&self) -> &[f32] {
        &self.own.points
    }
    /// A standalone env's last joint observation (7 arm + 2 fingers; zeros for an env of a
    /// pool).
    pub fn joints(&self) -> &[f32; JOINT_DIMS] {
        &self.own.joints
    }
    /// The last rendered depth and labels.
    pub fn frame(&self) -> &Frame {
        &self.frame
    }
    pub fn cloud(&self) -> &CloudMemory {
        &self.cloud
    }
    /// Cloud-only frames drawn so far, and how many of them were drawn whole after a tie.
    pub fn cloud_only_counts(&self) -> CloudOnlyCounts {
        self.renderer.cloud_only_counts
    }

    /// Starts a new episode on the scene drawn from `scene_seed`; the observation goes into the
    /// env's own buffers (`points`, `joints`).
    pub fn reset(&mut self, scene_seed: u64) -> Result<(), CoreError> {
        let mut own = std::mem::take(&mut self.own);
        own.points.resize(4 * self.cfg.num_points, 0.0);
        let done = self.reset_into(scene_seed, own.slot());
        self.own = own;
        done
    }

    /// `step` with the observation into the env's own buffers.
    pub fn step(&mut self, action: &[f32; 6], grasp: bool) -> Result<&StepInfo, CoreError> {
        let mut own = std::mem::take(&mut self.own);
        own.points.resize(4 * self.cfg.num_points, 0.0);
        let done = self.step_into(action, grasp, own.slot()).map(|_| ());
        self.own = own;
        done.map(|()| &self.info)
    }

    /// Starts a new episode on the scene drawn from `scene_seed`, writing the first
    /// observation into `out`.
    pub fn reset_into(&mut self, scene_seed: u64, mut out: ObsSlot<'_>) -> Result<(), CoreError> {
        let started = std::time::Instant::now();
        self.sim = None;
        self.done = true;
        self.sim = Some(self.build_scene(scene_seed)?);
        self.episode += 1;
        self.scene_seed = scene_seed;
        self.t = 0;
        self.done = false;
        self.cloud.clear();
        self.obs_rng = Rng::new(mix_seed(&[scene_seed, 0x6f6273]));
        self.info = StepInfo {
            episode: self.episode,
            scene_seed,
            num_obstacles: self.num_obstacles(),
            ..Default::default()
        };
        // The first frame is part of the reset's cost (benchmarks time resets apart), so the
        // step timings leave it out and their parts add up to the whole step.
        let mut steps_only = self.timings;
        let observed = self.observe(&mut out);
        steps_only.resets += 1;
        steps_only.reset_s += started.elapsed().as_secs_f64();
        self.timings = steps_only;
        observed
    }

    /// Advances one control step with an action `[dx, dy, dz, rx, ry, rz]` in the current `ee`
    /// frame, clipped to the configured bounds, and writes the observation into `out`. `grasp`
    /// asks for the grasp now.
    pub fn step_into(
        &mut self,
        action: &[f32; 6],
        grasp: bool,
        mut out: ObsSlot<'_>,
    ) -> Result<&StepInfo, CoreError> {
        check_action(self.id, action)?;
        if self.done || self.sim.is_none() {
            return Err(CoreError::EpisodeOver { env: self.id });
        }
        let (tmax, rmax) = (self.cfg.max_translation_m, self.cfg.max_rotation_rad);
        let delta: [f64; 6] = std::array::from_fn(|i| {
            let bound = if i < 3 { tmax } else { rmax };
            (action[i] as f64).clamp(-bound, bound)
        });
        let started = std::time::Instant::now();
        self.t += 1;
        let mut info = StepInfo {
            step: self.t,
            episode: self.episode,
            scene_seed: self.scene_seed,
            num_obstacles: self.num_obstacles(),
            ..Default::default()
        };
        if grasp {
            self.execute_grasp(&mut info);
        } else {
            self.step_arm(&delta, &mut info);
        }
        self.observe_into(&mut info, &mut out)?;
        if !info.done && self.grasp_triggered() {
            self.execute_grasp(&mut info);
            self.observe_into(&mut info, &mut out)?;
        }
        if !info.done && self.t >= self.cfg.horizon {
            info.end(Termination::Timeout);
        }
        self.done = info.done;
        self.info = info;
        self.timings.steps += 1;
        self.timings.total_s += started.elapsed().as_secs_f64();
        Ok(&self.info)
    }
}

impl OwnObservation {
    fn slot(&mut self) -> ObsSlot<'_> {
        ObsSlot {
            points: &mut self.points,
            joints: &mut self.joints,
        }
    }
}
