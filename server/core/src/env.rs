//! One grasping env: a seeded scene compiled in MuJoCo, the Panda driven by `ee`-frame
//! actions, the wrist camera's aggregated cloud, and the episode rules.
//!
//! The env writes its observation into its own preallocated buffers (`points`, `joints`);
//! the pool copies them into a batch. It knows nothing of threads or of any wire format.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use mujoco_rs::prelude::*;
use nalgebra::{Isometry3, Point3, Vector3};

use crate::camera::{Frame, Intrinsics, Label, Renderer, world_from_camera};
use crate::cloud::{CloudConfig, CloudMemory};
use crate::config::EnvConfig;
use crate::episode::{BodyClass, StepInfo, Termination, is_collision};
use crate::error::CoreError;
use crate::expert::planner::{self, ExpertCache, Plan, PlanFailure, PlanInput, PlannerParams};
use crate::mjcf::{PlacedObject, TABLE_TOP_Z_M, object_body_name, scene_xml};
use crate::objects::{ObjectModel, catalogue};
use crate::rng::{Rng, mix_seed};
use crate::robot::{
    ARM_JOINTS, FINGER_OPEN_M, HOME_Q, IkParams, RobotIds, TCP_IN_HAND_M, apply_delta, body_pose,
    solve_ik,
};
use crate::scene::{sample_layout, sample_start_pose};

const MAX_SCENE_ATTEMPTS: usize = 40;
const START_POSE_ATTEMPTS: usize = 8;
const SETTLE_S: f64 = 0.4;
/// An object that moves more than this while settling was not placed stably.
const SETTLE_TOLERANCE_M: f64 = 0.015;
/// ... and one that moves more than this in the last 0.1 s of settling is still rolling.
const SETTLED_DRIFT_M: f64 = 0.002;
const GRASP_CLOSE_S: f64 = 0.45;
const LIFT_STEPS: usize = 5;
const LIFT_STEP_M: f64 = 0.03;
/// Region between the finger pads, hand frame: |x| <= half width, |y| <= opening, z range.
const BETWEEN_FINGERS_HALF_X_M: f32 = 0.012;
const BETWEEN_FINGERS_HALF_Y_M: f32 = 0.04;
const BETWEEN_FINGERS_Z_M: (f32, f32) = (0.085, 0.100);
/// Start pose sanity check: TCP distance to the target.
const START_DISTANCE_M: (f64, f64) = (0.2, 0.65);

/// Wall-clock seconds spent in each part of the steps so far (for benchmarks).
#[derive(Clone, Copy, Debug, Default)]
pub struct StepTimings {
    pub steps: u64,
    pub ik_s: f64,
    pub physics_s: f64,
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

/// Number of joint values in an observation: 7 arm + 2 fingers.
pub const JOINT_DIMS: usize = 9;

/// The compiled scene of one episode.
struct Sim {
    data: MjData<Arc<MjModel>>,
    /// A second MjData of the same model for IK, so planning never disturbs the state.
    scratch: MjData<Arc<MjModel>>,
    ids: RobotIds,
    /// Model geom id -> camera label.
    geom_labels: Vec<u8>,
    /// Model body id -> contact class.
    body_class: Vec<BodyClass>,
    layout: Vec<PlacedObject>,
    object_bodies: Vec<usize>,
    target_rest_z_m: f64,
    /// The MJCF text the model was compiled from (for tools that rebuild the scene elsewhere).
    xml: String,
}

/// An object of the current scene where it is now.
#[derive(Clone, Debug)]
pub struct ObjectState {
    pub name: String,
    pub is_target: bool,
    pub world_from_object: Isometry3<f64>,
    pub model: ObjectModel,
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
    episode: u64,
    scene_seed: u64,
    t: u32,
    done: bool,
    /// Last observation: `num_points` x (x, y, z, mask) in the `ee` frame.
    pub points: Vec<f32>,
    pub joints: [f32; JOINT_DIMS],
    pub info: StepInfo,
    pub timings: StepTimings,
}

enum Reject {
    Retry(String),
    Fatal(CoreError),
}

impl From<CoreError> for Reject {
    fn from(e: CoreError) -> Self {
        Reject::Fatal(e)
    }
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
        Self::with_catalogue(id, cfg, deps_dir, Arc::new(objects))
    }

    /// Like `new`, sharing an already loaded catalogue.
    pub fn with_catalogue(
        id: usize,
        cfg: EnvConfig,
        deps_dir: &Path,
        catalogue: Arc<Vec<ObjectModel>>,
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
            renderer: Renderer::new(cfg.image_size, cfg.near_m, cfg.far_m)?,
            frame: Frame::new(cfg.image_size),
            points: vec![0.0; 4 * cfg.num_points],
            cloud_cfg,
            deps_dir: deps_dir.to_path_buf(),
            catalogue,
            sim: None,
            cloud: CloudMemory::default(),
            obs_rng: Rng::new(0),
            episode: 0,
            scene_seed: 0,
            t: 0,
            done: true,
            joints: [0.0; JOINT_DIMS],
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
    /// The last rendered depth and labels.
    pub fn frame(&self) -> &Frame {
        &self.frame
    }
    pub fn cloud(&self) -> &CloudMemory {
        &self.cloud
    }

    /// Starts a new episode on the scene drawn from `scene_seed`.
    pub fn reset(&mut self, scene_seed: u64) -> Result<(), CoreError> {
        let mut rng = Rng::new(scene_seed);
        let mut last = String::from("none");
        self.sim = None;
        self.done = true;
        for _ in 0..MAX_SCENE_ATTEMPTS {
            match self.try_scene(scene_seed, &mut rng) {
                Ok(()) => {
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
                    self.observe()?;
                    return Ok(());
                }
                Err(Reject::Retry(why)) => last = why,
                Err(Reject::Fatal(e)) => return Err(e),
            }
        }
        Err(CoreError::SceneRejected {
            seed: scene_seed,
            attempts: MAX_SCENE_ATTEMPTS,
            last,
        })
    }

    fn try_scene(&mut self, seed: u64, rng: &mut Rng) -> Result<(), Reject> {
        let Some(layout) = sample_layout(&self.cfg, &self.catalogue, rng) else {
            return Err(Reject::Retry(
                "the drawn obstacles do not fit on the table".into(),
            ));
        };
        let xml = scene_xml(&self.cfg, &self.deps_dir, &layout);
        let model = Arc::new(
            MjModel::from_xml_string(&xml).map_err(|e| CoreError::Compile {
                seed,
                message: e.to_string(),
            })?,
        );
        let mut data = MjData::new(model.clone());
        let scratch = MjData::new(model.clone());
        let ids = RobotIds::find(&model)?;
        let object_bodies: Vec<usize> = (0..layout.len())
            .map(|i| {
                model
                    .name_to_id(MjtObjBase::mjOBJ_BODY, &object_body_name(i))
                    .expect("object body")
            })
            .collect();
        let nbody = model.ffi().nbody as usize;
        let body_class: Vec<BodyClass> = (0..nbody)
            .map(|b| {
                if ids.is_robot_body(b) {
                    BodyClass::Robot
                } else if b == object_bodies[0] {
                    BodyClass::Target
                } else if object_bodies.contains(&b) {
                    BodyClass::Obstacle
                } else {
                    BodyClass::Static
                }
            })
            .collect();
        let geom_labels: Vec<u8> = model
            .geom_bodyid()
            .iter()
            .map(|&b| match body_class[b as usize] {
                BodyClass::Robot => Label::Robot as u8,
                BodyClass::Target => Label::Target as u8,
                BodyClass::Obstacle => Label::Obstacle as u8,
                BodyClass::Static => Label::Background as u8,
            })
            .collect();
        ids.set_configuration(&mut data, &HOME_Q, FINGER_OPEN_M);
        data.forward();
        if data.ffi().ncon > 0 {
            return Err(Reject::Retry("objects touch at placement".into()));
        }
        // Let the objects settle with the arm held at home; unstable placements are resampled.
        let placed: Vec<[f64; 3]> = object_bodies.iter().map(|&b| data.xpos()[b]).collect();
        let settle_steps = (SETTLE_S / self.cfg.timestep_s) as usize;
        let late_steps = (0.1 / self.cfg.timestep_s) as usize;
        let mut late: Vec<[f64; 3]> = Vec::new();
        for k in 0..settle_steps {
            if k + late_steps == settle_steps {
                late = object_bodies.iter().map(|&b| data.xpos()[b]).collect();
            }
            data.step();
        }
        let distance =
            |a: [f64; 3], b: [f64; 3]| Vector3::from(a).metric_distance(&Vector3::from(b));
        for (i, &b) in object_bodies.iter().enumerate() {
            let p = data.xpos()[b];
            let moved = distance(p, placed[i]);
            if !moved.is_finite() || moved > SETTLE_TOLERANCE_M {
                return Err(Reject::Retry(format!(
                    "object {i} ({}) moved {moved:.3} m while settling",
                    layout[i].model.name
                )));
            }
            if distance(p, late[i]) >= SETTLED_DRIFT_M {
                return Err(Reject::Retry(format!(
                    "object {i} ({}) still moving after settling",
                    layout[i].model.name
                )));
            }
        }
        let mut sim = Sim {
            target_rest_z_m: data.xpos()[object_bodies[0]][2],
            data,
            scratch,
            ids,
            geom_labels,
            body_class,
            layout,
            object_bodies,
            xml,
        };
        self.renderer.bind(&model)?;
        let target = Vector3::from(sim.data.xpos()[sim.object_bodies[0]]);
        let mut last = String::new();
        for _ in 0..START_POSE_ATTEMPTS {
            let hand_goal = sample_start_pose(&target, rng);
            let ik = solve_ik(
                &mut sim.scratch,
                &sim.ids,
                &HOME_Q,
                &hand_goal,
                &IkParams {
                    max_iterations: 200,
                    ..Default::default()
                },
            );
            if !ik.converged(&IkParams::default()) {
                last = format!("start pose out of reach ({:.3} m off)", ik.position_error_m);
                continue;
            }
            sim.ids
                .set_configuration(&mut sim.data, &ik.q, FINGER_OPEN_M);
            sim.data.forward();
            if robot_in_contact(&sim) {
                last = "arm touches the scene at the start pose".into();
                continue;
            }
            let tcp = tcp_position(&sim);
            let distance = (tcp - target).norm();
            if !(START_DISTANCE_M.0..=START_DISTANCE_M.1).contains(&distance) {
                last = format!("gripper {distance:.2} m from the target");
                continue;
            }
            self.renderer.depth_and_labels(
                &mut sim.data,
                sim.ids.camera,
                &sim.geom_labels,
                &mut self.frame,
            )?;
            let visible = self.frame.count(Label::Target);
            if visible < self.cfg.min_target_pixels_scaled() {
                last = format!("target barely visible ({visible} pixels)");
                continue;
            }
            self.sim = Some(sim);
            return Ok(());
        }
        Err(Reject::Retry(last))
    }

    /// Advances one control step with an action `[dx, dy, dz, rx, ry, rz]` in the current `ee`
    /// frame, clipped to the configured bounds. `grasp` asks for the grasp now.
    pub fn step(&mut self, action: &[f32; 6], grasp: bool) -> Result<&StepInfo, CoreError> {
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
            let sim = self.sim.as_mut().expect("checked");
            let q_now = sim.ids.arm_q(&sim.data);
            let goal = apply_delta(&body_pose(&sim.data, sim.ids.hand_body), &delta);
            let t_ik = std::time::Instant::now();
            let ik = solve_ik(
                &mut sim.scratch,
                &sim.ids,
                &q_now,
                &goal,
                &IkParams::default(),
            );
            let t_physics = std::time::Instant::now();
            let moved = move_arm(sim, &self.cfg, &q_now, &ik.q, true);
            self.timings.ik_s += (t_physics - t_ik).as_secs_f64();
            self.timings.physics_s += t_physics.elapsed().as_secs_f64();
            if moved.unstable {
                info.end(Termination::Unstable);
            } else if moved.collision {
                info.end(Termination::Collision);
            } else if target_dropped(sim) {
                info.end(Termination::Dropped);
            }
        }
        self.observe_into(&mut info)?;
        if !info.done && self.grasp_triggered() {
            self.execute_grasp(&mut info);
            self.observe_into(&mut info)?;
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

    fn execute_grasp(&mut self, info: &mut StepInfo) {
        info.grasp_attempted = true;
        let sim = self.sim.as_mut().expect("env has a scene");
        let q_hold = sim.ids.arm_q(&sim.data);
        sim.data.ctrl_mut()[sim.ids.finger_actuator] = 0.0;
        sim.ids.set_arm_ctrl(&mut sim.data, &q_hold);
        let mut unstable = false;
        for _ in 0..(GRASP_CLOSE_S / self.cfg.timestep_s) as usize {
            unstable |= physics_substep(sim);
        }
        for _ in 0..LIFT_STEPS {
            let q_now = sim.ids.arm_q(&sim.data);
            let mut goal = body_pose(&sim.data, sim.ids.hand_body);
            goal.translation.vector.z += LIFT_STEP_M;
            let ik = solve_ik(
                &mut sim.scratch,
                &sim.ids,
                &q_now,
                &goal,
                &IkParams::default(),
            );
            unstable |= move_arm(sim, &self.cfg, &q_now, &ik.q, false).unstable;
        }
        let lifted = target_lift(sim);
        if unstable {
            info.end(Termination::Unstable);
        } else if lifted > self.cfg.success_lift_m {
            info.end(Termination::Success);
        } else {
            info.end(Termination::FailedGrasp);
        }
    }

    fn grasp_triggered(&self) -> bool {
        // 0 turns the trigger off: the env grasps only on request.
        if self.cfg.grasp_trigger_points == 0 {
            return false;
        }
        let Some(sim) = self.sim.as_ref() else {
            return false;
        };
        let kept = self.cloud.target_world.len();
        if kept == 0 {
            return false;
        }
        let ee_from_world = body_pose(&sim.data, sim.ids.hand_body).inverse();
        let between = self
            .cloud
            .target_world
            .iter()
            .filter(|p| {
                let q = ee_from_world * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let (x, y, z) = (q.x as f32, q.y as f32, q.z as f32);
                x.abs() <= BETWEEN_FINGERS_HALF_X_M
                    && y.abs() <= BETWEEN_FINGERS_HALF_Y_M
                    && (BETWEEN_FINGERS_Z_M.0..=BETWEEN_FINGERS_Z_M.1).contains(&z)
            })
            .count();
        // Memory holds every target point seen until its reservoir fills, a uniform subset of
        // them after: the count scales by seen / kept (exact before, unbiased after).
        between as u128 * self.cloud.target_seen() as u128
            >= self.cfg.grasp_trigger_points as u128 * kept as u128
    }

    fn observe(&mut self) -> Result<(), CoreError> {
        let mut info = self.info;
        self.observe_into(&mut info)?;
        self.info = info;
        Ok(())
    }

    /// Renders the wrist camera, adds the frame to the cloud, writes the observation buffers.
    fn observe_into(&mut self, info: &mut StepInfo) -> Result<(), CoreError> {
        let sim = self.sim.as_mut().expect("env has a scene");
        let t_render = std::time::Instant::now();
        self.renderer.depth_and_labels(
            &mut sim.data,
            sim.ids.camera,
            &sim.geom_labels,
            &mut self.frame,
        )?;
        let t_cloud = std::time::Instant::now();
        let world_from_cam = world_from_camera(&sim.data, sim.ids.camera);
        info.fresh_target_points = self.cloud.add_frame(
            &self.cloud_cfg,
            &self.frame,
            &self.intrinsics,
            &world_from_cam,
            &mut self.obs_rng,
        ) as u32;
        info.target_pixels = self.cloud.last_target_pixels() as u32;
        debug_assert_eq!(info.target_pixels as usize, self.frame.count(Label::Target));
        let world_from_ee = body_pose(&sim.data, sim.ids.hand_body);
        self.cloud.observe(
            &self.cloud_cfg,
            &world_from_ee,
            &mut self.obs_rng,
            &mut self.points,
        );
        self.timings.render_s += (t_cloud - t_render).as_secs_f64();
        self.timings.cloud_s += t_cloud.elapsed().as_secs_f64();
        let q = sim.ids.arm_q(&sim.data);
        let f = sim.ids.finger_q(&sim.data);
        for j in 0..ARM_JOINTS {
            self.joints[j] = q[j] as f32;
        }
        self.joints[7] = f[0] as f32;
        self.joints[8] = f[1] as f32;
        info.lifted_m = target_lift(sim) as f32;
        Ok(())
    }

    /// An RGB picture of the wrist camera (rows top-down).
    pub fn render_rgb(&mut self, out: &mut Vec<u8>) -> Result<(), CoreError> {
        let sim = self
            .sim
            .as_mut()
            .ok_or(CoreError::EpisodeOver { env: self.id })?;
        self.renderer
            .rgb(&mut sim.data, sim.ids.camera, self.cfg.visual_meshes, out)
    }

    /// An RGB picture from the fixed overview camera that looks at the table from the side.
    pub fn render_overview(&mut self, out: &mut Vec<u8>) -> Result<(), CoreError> {
        let sim = self
            .sim
            .as_mut()
            .ok_or(CoreError::EpisodeOver { env: self.id })?;
        let cam = sim
            .data
            .model()
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, "overview")
            .expect("overview camera");
        self.renderer
            .rgb(&mut sim.data, cam, self.cfg.visual_meshes, out)
    }

    /// World pose of the hand (`ee` frame).
    pub fn world_from_ee(&self) -> Option<Isometry3<f64>> {
        self.sim
            .as_ref()
            .map(|s| body_pose(&s.data, s.ids.hand_body))
    }

    /// World pose of the camera (OpenCV convention).
    pub fn world_from_camera(&self) -> Option<Isometry3<f64>> {
        self.sim
            .as_ref()
            .map(|s| world_from_camera(&s.data, s.ids.camera))
    }

    /// The fixed overview camera: its pose (OpenCV convention) and intrinsics, for drawing on
    /// `render_overview` pictures.
    pub fn overview_camera(&self) -> Option<(Isometry3<f64>, Intrinsics)> {
        let sim = self.sim.as_ref()?;
        let cam = sim
            .data
            .model()
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, "overview")?;
        let fovy = sim.data.model().cam_fovy()[cam];
        Some((
            world_from_camera(&sim.data, cam),
            Intrinsics::from_fov(self.cfg.image_size, fovy),
        ))
    }

    /// The objects of the scene where they are now (object 0 is the target).
    pub fn objects(&self) -> Vec<ObjectState> {
        let Some(sim) = self.sim.as_ref() else {
            return Vec::new();
        };
        sim.layout
            .iter()
            .zip(&sim.object_bodies)
            .enumerate()
            .map(|(i, (o, &b))| ObjectState {
                name: o.model.name.clone(),
                is_target: i == 0,
                world_from_object: body_pose(&sim.data, b),
                model: o.model.clone(),
            })
            .collect()
    }

    /// The expert's plan from the current state to a grasp of the target (see `expert`).
    pub fn plan_expert(
        &mut self,
        cache: &ExpertCache,
        params: &PlannerParams,
    ) -> Result<Plan, PlanFailure> {
        let objects = self.objects();
        let sim = self.sim.as_mut().ok_or(PlanFailure::NoScene)?;
        let qpos = sim.data.qpos().to_vec();
        let target_model = sim.layout[0].model.clone();
        planner::plan(
            PlanInput {
                scratch: &mut sim.scratch,
                qpos: &qpos,
                ids: &sim.ids,
                body_class: &sim.body_class,
                objects: &objects,
                target_model: &target_model,
            },
            cache,
            params,
        )
    }

    /// The first configuration of a joint path (fingers open, objects where they are now) at
    /// which a robot link touches an obstacle or the table, under MuJoCo's own contacts; the
    /// target counts too unless `allow_target`.
    pub fn first_robot_contact(
        &mut self,
        path: &[[f64; ARM_JOINTS]],
        allow_target: bool,
    ) -> Option<usize> {
        let sim = self.sim.as_mut()?;
        let qpos = sim.data.qpos().to_vec();
        sim.scratch.qpos_mut().copy_from_slice(&qpos);
        planner::first_contact(
            &mut sim.scratch,
            &sim.ids,
            &sim.body_class,
            path,
            allow_target,
        )
    }

    /// The hand pose (world) at arm configuration `q`, by forward kinematics on scratch data.
    pub fn hand_pose_at(&mut self, q: &[f64; ARM_JOINTS]) -> Option<Isometry3<f64>> {
        let sim = self.sim.as_mut()?;
        crate::expert::arm_model::pose_arm(&mut sim.scratch, &sim.ids, q);
        Some(body_pose(&sim.scratch, sim.ids.hand_body))
    }

    /// Direct access to the simulation, for tests and tools (not for policies).
    pub fn sim_data_mut(&mut self) -> Option<&mut MjData<Arc<MjModel>>> {
        self.sim.as_mut().map(|s| &mut s.data)
    }

    /// The MJCF text of the current scene (compiled as is by `reset`); `None` before it.
    pub fn scene_xml(&self) -> Option<&str> {
        self.sim.as_ref().map(|s| s.xml.as_str())
    }

    /// Joint angles of the arm now.
    pub fn arm_q(&self) -> Option<[f64; ARM_JOINTS]> {
        self.sim.as_ref().map(|s| s.ids.arm_q(&s.data))
    }
}

struct Moved {
    collision: bool,
    unstable: bool,
}

/// Moves the arm's position targets from `q_from` to `q_to` over one control step (smoothly
/// in the first 70% of it, then holding), checking contacts after every substep.
/// Share of a control step over which the joint targets ramp to the IK solution; the rest lets
/// the arm settle, so a step lands close to the pose it asked for.
const RAMP_FRACTION: f64 = 0.5;

fn move_arm(
    sim: &mut Sim,
    cfg: &EnvConfig,
    q_from: &[f64; ARM_JOINTS],
    q_to: &[f64; ARM_JOINTS],
    check_collision: bool,
) -> Moved {
    let n = cfg.substeps();
    let ramp = ((n as f64) * RAMP_FRACTION).max(1.0);
    let mut moved = Moved {
        collision: false,
        unstable: false,
    };
    for k in 0..n {
        let s = ((k + 1) as f64 / ramp).min(1.0);
        let s = s * s * (3.0 - 2.0 * s);
        let q: [f64; ARM_JOINTS] = std::array::from_fn(|j| q_from[j] + s * (q_to[j] - q_from[j]));
        sim.ids.set_arm_ctrl(&mut sim.data, &q);
        if physics_substep(sim) {
            moved.unstable = true;
            return moved;
        }
        if check_collision && robot_in_contact(sim) {
            moved.collision = true;
            return moved;
        }
    }
    moved
}

/// One physics step; true when the physics diverged.
fn physics_substep(sim: &mut Sim) -> bool {
    let before: i32 = sim.data.ffi().warning.iter().map(|w| w.number).sum();
    sim.data.step();
    let after: i32 = sim.data.ffi().warning.iter().map(|w| w.number).sum();
    after > before || !sim.data.qpos().iter().all(|v| v.is_finite())
}

fn robot_in_contact(sim: &Sim) -> bool {
    let model = sim.data.model();
    let geom_body = model.geom_bodyid();
    sim.data.contact().iter().any(|c| {
        if c.geom1 < 0 || c.geom2 < 0 || c.dist > 0.0 {
            return false;
        }
        let a = sim.body_class[geom_body[c.geom1 as usize] as usize];
        let b = sim.body_class[geom_body[c.geom2 as usize] as usize];
        is_collision(a, b)
    })
}

fn tcp_position(sim: &Sim) -> Vector3<f64> {
    let hand = body_pose(&sim.data, sim.ids.hand_body);
    (hand * Point3::from(TCP_IN_HAND_M)).coords
}

fn target_lift(sim: &Sim) -> f64 {
    sim.data.xpos()[sim.object_bodies[0]][2] - sim.target_rest_z_m
}

fn target_dropped(sim: &Sim) -> bool {
    sim.data.xpos()[sim.object_bodies[0]][2] < TABLE_TOP_Z_M - 0.02
}
