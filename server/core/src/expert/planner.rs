//! The expert planner, in the spirit of OMG-Planner: from the current state, keep the target's
//! grasps whose open gripper is free of the other objects and the table and whose grasp and
//! standoff poses have IK solutions; then, goal by goal in order of preference, optimise a
//! joint path to the standoff with CHOMP, check it (and the straight approach to the grasp)
//! against MuJoCo's own contacts, and resample the first good one into env steps. A hand that
//! is already at a grasp gets an empty plan (grasp now), and one already on a grasp's approach
//! goes straight on to it, so states near the target (a perturbed approach, a learned policy's
//! visit) are labelled forward, not back to the standoff.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use mujoco_rs::mujoco_c::mj_collision;
use mujoco_rs::prelude::*;
use nalgebra::{Isometry3, Translation3, Vector3};

use super::arm_model::{ArmSphere, SpheresAt, arm_spheres, pose_arm, spheres_at};
use super::chomp::{ChompParams, Q, WaypointCost, hinge, optimise};
use super::geometry::{
    ObjectShape, PlacedShape, SceneGeometry, gripper_hits, gripper_lowest_z, signed_distance,
    to_pose,
};
use super::grasps::{Grasp, GraspCache, GraspParams, antipodal_along, grasp_centre};
use crate::env::ObjectState;
use crate::episode::BodyClass;
use crate::error::CoreError;
use crate::objects::ObjectModel;
use crate::robot::{ARM_JOINTS, IkParams, RobotIds, body_pose, delta_between, solve_ik};

/// Height above the table the open gripper must keep at the grasp.
const TABLE_CLEARANCE_M: f64 = 0.004;
/// How much higher than the grasp sampler chose a top-down grasp may hold a low object.
const MAX_SHALLOWER_M: f64 = 0.015;

#[derive(Clone, Debug)]
pub struct PlannerParams {
    /// Wall-clock budget of one plan.
    pub time_budget_s: f64,
    /// Distance of the standoff pose behind the grasp, along the approach.
    pub standoff_m: f64,
    /// Most goals (grasp + standoff with IK) kept from the grasp set.
    pub max_goals: usize,
    pub chomp: ChompParams,
    /// Clearances the obstacle cost asks of arm spheres: obstacles, table, target (arm links
    /// only; the gripper may come close to the target).
    pub margin_obstacle_m: f64,
    pub margin_table_m: f64,
    pub margin_target_m: f64,
    /// Largest hand motion per env step on the way to the standoff, and on the approach.
    pub step_m: f64,
    pub step_rad: f64,
    pub approach_step_m: f64,
    /// A hand this close to a grasp pose (position, and rotation angle) grasps now: an empty
    /// plan. The env's steps land within about 3 mm (up to 9 mm) and a degree of their pose.
    pub grasp_now_m: f64,
    pub grasp_now_rad: f64,
    /// A hand on a grasp's approach corridor goes straight on to the grasp instead of back to
    /// the standoff: turned at most `approach_rad` from the grasp orientation, at most
    /// `approach_lateral_m` off the approach axis, and along it between the standoff and the
    /// grasp, `approach_along_m` of slack at either end. Wide enough to hold about half the
    /// DART perturbations of the approach (+-3 cm, +-0.2 rad per axis; at 0.15 rad and 1.5 cm
    /// most of them backed off); the path back onto the axis is contact-checked like any.
    pub approach_rad: f64,
    pub approach_lateral_m: f64,
    pub approach_along_m: f64,
}

impl Default for PlannerParams {
    fn default() -> Self {
        Self {
            time_budget_s: 1.0,
            standoff_m: 0.08,
            max_goals: 12,
            chomp: ChompParams::default(),
            margin_obstacle_m: 0.04,
            margin_table_m: 0.03,
            margin_target_m: 0.03,
            step_m: 0.05,
            step_rad: 0.3,
            approach_step_m: 0.02,
            grasp_now_m: 0.01,
            grasp_now_rad: 0.1,
            approach_rad: 0.25,
            approach_lateral_m: 0.025,
            approach_along_m: 0.01,
        }
    }
}

/// A plan from the current state to a grasp.
#[derive(Clone, Debug)]
pub struct Plan {
    /// Joint path from the current configuration through the standoff to the grasp (from a
    /// hand on the approach, straight to the grasp; just the current configuration when the
    /// plan is to grasp now).
    pub joint_path: Vec<Q>,
    /// Hand poses (world) the env steps should reach, one per step; the last is the grasp.
    /// Empty when the hand is at the grasp already: grasp on this step.
    pub world_from_hand: Vec<Isometry3<f64>>,
    /// The env actions that follow them from the current hand pose (relative transforms in the
    /// current `ee` frame, the env's own action type). Grasp after the last one (at once when
    /// there is none).
    pub actions: Vec<[f64; 6]>,
    pub world_from_grasp: Isometry3<f64>,
    pub planning_time_s: f64,
    /// Goals (reachable, collision-free grasps) found, and how many were optimised (1 and 0
    /// when the hand was at or on the approach of a grasp: no search).
    pub goals: usize,
    pub goals_tried: usize,
}

/// Why no plan came back.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PlanFailure {
    #[error("the target has no grasps")]
    NoGrasps,
    #[error(
        "none of the target's {grasps} grasps is collision-free and reachable here ({blocked} blocked \
         by objects or the table, {too_low} too low to hold, {unreachable} out of reach or touching)"
    )]
    NoGoal {
        grasps: usize,
        blocked: usize,
        too_low: usize,
        unreachable: usize,
    },
    #[error("no collision-free path to any of {goals} goals ({tried} optimised)")]
    NoPath { goals: usize, tried: usize },
    #[error("the time budget ran out after {tried} of {goals} goals")]
    OutOfTime { goals: usize, tried: usize },
    #[error("the env has no scene")]
    NoScene,
    #[error("{0}")]
    Geometry(String),
}

/// What plans need that does not change between scenes: grasp sets and shapes per object,
/// and the arm's spheres. Shared by all envs of a pool.
#[derive(Default)]
pub struct ExpertCache {
    pub grasps: GraspCache,
    shapes: Mutex<HashMap<String, ObjectShape>>,
    spheres: OnceLock<Vec<ArmSphere>>,
}

impl ExpertCache {
    pub fn new(grasp_params: GraspParams) -> Self {
        Self {
            grasps: GraspCache::new(grasp_params),
            ..Default::default()
        }
    }

    pub fn shape(&self, model: &ObjectModel) -> Result<ObjectShape, CoreError> {
        if let Some(s) = self.shapes.lock().unwrap().get(&model.name) {
            return Ok(s.clone());
        }
        let s = ObjectShape::new(model)?;
        self.shapes
            .lock()
            .unwrap()
            .insert(model.name.clone(), s.clone());
        Ok(s)
    }

    pub fn geometry(&self, objects: &[ObjectState]) -> Result<SceneGeometry, CoreError> {
        let objects = objects
            .iter()
            .map(|o| {
                let s = self.shape(&o.model)?;
                Ok(PlacedShape {
                    name: o.name.clone(),
                    is_target: o.is_target,
                    shape: s.shape,
                    pose: to_pose(&(o.world_from_object * s.body_from_shape)),
                    world_from_object: o.world_from_object,
                })
            })
            .collect::<Result<Vec<_>, CoreError>>()?;
        Ok(SceneGeometry { objects })
    }
}

/// The state a plan starts from. `scratch` is a second MjData of the scene's model; the planner
/// copies `qpos` (the simulation's current state) into it and may change it freely.
pub struct PlanInput<'a> {
    pub scratch: &'a mut MjData<Arc<MjModel>>,
    pub qpos: &'a [f64],
    pub ids: &'a RobotIds,
    pub body_class: &'a [BodyClass],
    pub objects: &'a [ObjectState],
    pub target_model: &'a ObjectModel,
}

struct Goal {
    grasp: Isometry3<f64>,
    standoff: Isometry3<f64>,
    q_standoff: Q,
    q_grasp: Q,
}

pub fn plan(
    input: PlanInput<'_>,
    cache: &ExpertCache,
    params: &PlannerParams,
) -> Result<Plan, PlanFailure> {
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(params.time_budget_s);
    let PlanInput {
        scratch,
        qpos,
        ids,
        body_class,
        objects,
        target_model,
    } = input;
    scratch.qpos_mut().copy_from_slice(qpos);
    let q_now: Q = ids.arm_q(scratch);
    let geometry = cache
        .geometry(objects)
        .map_err(|e| PlanFailure::Geometry(e.to_string()))?;
    let grasps = cache
        .grasps
        .get(target_model)
        .map_err(|e| PlanFailure::Geometry(e.to_string()))?;
    if grasps.is_empty() {
        return Err(PlanFailure::NoGrasps);
    }
    let target = geometry.target().ok_or(PlanFailure::NoScene)?.clone();
    pose_arm(scratch, ids, &q_now);
    let hand_now = body_pose(scratch, ids.hand_body);

    // Goal set: grasps in the scene, preferred top-down and close to the current orientation.
    // Rejections are counted so that a failure can say why.
    let (mut blocked, mut too_low) = (0, 0);
    let mut candidates: Vec<(f64, Isometry3<f64>, Isometry3<f64>)> = Vec::new();
    for g in grasps.iter() {
        match scene_grasp(g, &target, &geometry, &hand_now, cache, params) {
            Ok(c) => candidates.push(c),
            Err(Rejected::Blocked) => blocked += 1,
            Err(Rejected::TooLow) => too_low += 1,
        }
    }
    candidates.sort_by(|a, b| b.0.total_cmp(&a.0));

    let ik = IkParams {
        max_iterations: 150,
        ..IkParams::default()
    };
    // Near the target already: grasp now, or go straight on along the approach, in the goals'
    // order. Backing off to the standoff would undo a perturbed approach and teach a policy
    // near the target to retreat.
    let found = |joint_path: Vec<Q>, world_from_hand: Vec<Isometry3<f64>>, grasp| Plan {
        joint_path,
        actions: actions_along(&hand_now, &world_from_hand),
        world_from_hand,
        world_from_grasp: grasp,
        planning_time_s: started.elapsed().as_secs_f64(),
        goals: 1,
        goals_tried: 0,
    };
    if let Some((_, grasp, _)) = candidates
        .iter()
        .find(|(_, g, _)| at_grasp(&hand_now, g, params))
    {
        return Ok(found(vec![q_now], Vec::new(), *grasp));
    }
    // At most `max_goals` of them, like the goal set: a count, not the clock, keeps it
    // deterministic.
    let on_corridor = candidates
        .iter()
        .filter(|(_, g, _)| on_approach(&hand_now, g, params))
        .take(params.max_goals);
    for (_, grasp, _) in on_corridor {
        let Some((path, poses)) = straight_on(scratch, ids, &q_now, &hand_now, grasp, &ik, params)
        else {
            continue;
        };
        if first_contact(scratch, ids, body_class, &densify(&path, 0.02), false).is_none() {
            return Ok(found(path, poses, *grasp));
        }
    }
    let mut goals = Vec::new();
    let mut unreachable = 0;
    for (_, grasp, standoff) in &candidates {
        if goals.len() >= params.max_goals || Instant::now() > deadline {
            break;
        }
        let s = solve_ik(scratch, ids, &q_now, standoff, &ik);
        if !s.converged(&ik) {
            unreachable += 1;
            continue;
        }
        let g = solve_ik(scratch, ids, &s.q, grasp, &ik);
        if !g.converged(&ik) {
            unreachable += 1;
            continue;
        }
        if first_contact(scratch, ids, body_class, &[s.q], true).is_some()
            || first_contact(scratch, ids, body_class, &[g.q], false).is_some()
        {
            unreachable += 1;
            continue;
        }
        goals.push(Goal {
            grasp: *grasp,
            standoff: *standoff,
            q_standoff: s.q,
            q_grasp: g.q,
        });
    }
    if goals.is_empty() {
        return Err(PlanFailure::NoGoal {
            grasps: grasps.len(),
            blocked,
            too_low,
            unreachable,
        });
    }

    let spheres: &[ArmSphere] = cache
        .spheres
        .get_or_init(|| arm_spheres(scratch.model(), ids));
    let mut tried = 0;
    for goal in &goals {
        if Instant::now() > deadline {
            return Err(PlanFailure::OutOfTime {
                goals: goals.len(),
                tried,
            });
        }
        tried += 1;
        let mut cost = SceneCost {
            scratch,
            ids,
            spheres,
            geometry: &geometry,
            params,
            buffer: SpheresAt {
                centres: Vec::new(),
                jacobians: Vec::new(),
            },
        };
        let trajectory = optimise(
            &q_now,
            &goal.q_standoff,
            &ids.arm_range,
            &params.chomp,
            &mut cost,
            // A fixed iteration count keeps plans deterministic; the budget is checked between
            // goals.
            || true,
        );
        let to_standoff = trajectory.waypoints;
        if first_contact(scratch, ids, body_class, &densify(&to_standoff, 0.02), true).is_some() {
            continue;
        }
        let Some(approach) = approach_path(scratch, ids, goal, &ik) else {
            continue;
        };
        if first_contact(scratch, ids, body_class, &densify(&approach, 0.02), false).is_some() {
            continue;
        }
        let world_from_hand = env_steps(
            scratch,
            ids,
            &to_standoff,
            &approach,
            &hand_now,
            goal,
            params,
        );
        let mut path = to_standoff;
        path.extend(approach.into_iter().skip(1));
        return Ok(Plan {
            joint_path: path,
            actions: actions_along(&hand_now, &world_from_hand),
            world_from_hand,
            world_from_grasp: goal.grasp,
            planning_time_s: started.elapsed().as_secs_f64(),
            goals: goals.len(),
            goals_tried: tried,
        });
    }
    Err(PlanFailure::NoPath {
        goals: goals.len(),
        tried,
    })
}

/// Why a grasp is no goal in this scene.
enum Rejected {
    /// Its gripper, standoff or approach meets another object or the table.
    Blocked,
    /// The object is too low to hold without the fingertips in the table.
    TooLow,
}

/// A grasp placed in the scene: (preference, grasp pose, standoff pose), or why not.
fn scene_grasp(
    g: &Grasp,
    target: &PlacedShape,
    geometry: &SceneGeometry,
    hand_now: &Isometry3<f64>,
    cache: &ExpertCache,
    params: &PlannerParams,
) -> Result<(f64, Isometry3<f64>, Isometry3<f64>), Rejected> {
    let mut grasp = target.world_from_object * g.object_from_hand;
    let approach = grasp.rotation * Vector3::z();
    // Low objects: hold them higher up rather than put the fingertips into the table.
    let low = TABLE_CLEARANCE_M - gripper_lowest_z(&grasp, 0.0);
    if low > 0.0 && approach.z < -0.3 {
        let back = low / -approach.z;
        if back > MAX_SHALLOWER_M {
            return Err(Rejected::TooLow);
        }
        grasp.translation.vector -= approach * back;
        // Higher up, a curved side may no longer hold: the contacts must stay antipodal.
        if !still_antipodal(target, &grasp, &cache.grasps.params) {
            return Err(Rejected::TooLow);
        }
    }
    let standoff = Isometry3::from_parts(
        Translation3::from(grasp.translation.vector - approach * params.standoff_m),
        grasp.rotation,
    );
    let free = |pose: &Isometry3<f64>, with_target: bool| {
        gripper_lowest_z(pose, 0.0) > TABLE_CLEARANCE_M - 1e-9
            && geometry
                .objects
                .iter()
                .filter(|o| with_target || !o.is_target)
                .all(|o| !gripper_hits(pose, o, 0.004))
    };
    if !free(&grasp, false) {
        return Err(Rejected::Blocked);
    }
    if !free(&standoff, true) {
        return Err(Rejected::Blocked);
    }
    // The straight approach must stay clear of the obstacles too.
    for s in [0.33, 0.66] {
        let mid = Isometry3::from_parts(
            Translation3::from(grasp.translation.vector - approach * params.standoff_m * s),
            grasp.rotation,
        );
        if !free(&mid, false) {
            return Err(Rejected::Blocked);
        }
    }
    let down = -approach.z;
    let turn = hand_now.rotation.angle_to(&grasp.rotation) / std::f64::consts::PI;
    Ok((down + 0.5 * g.quality - 0.5 * turn, grasp, standoff))
}

/// Are the contacts where the closed fingers would meet `target` from the grasp centre of
/// `world_from_hand` still antipodal? The pads' friction (1.0 against the objects' 1.0) holds
/// up to 45 degrees; the sampler asks 20, a raised grasp gets 30.
fn still_antipodal(
    target: &PlacedShape,
    world_from_hand: &Isometry3<f64>,
    params: &GraspParams,
) -> bool {
    let centre = grasp_centre(world_from_hand).coords;
    let axis = world_from_hand.rotation * Vector3::y();
    antipodal_along(&target.shape, &target.pose, &centre, &axis, 0.2).is_some_and(
        |(width, quality)| {
            width <= params.max_width_m && quality >= (params.max_normal_angle_rad + 0.17).cos()
        },
    )
}

/// The env actions that take the hand from `hand_now` through `poses`, one per pose.
fn actions_along(hand_now: &Isometry3<f64>, poses: &[Isometry3<f64>]) -> Vec<[f64; 6]> {
    let mut from = *hand_now;
    poses
        .iter()
        .map(|to| {
            let a = delta_between(&from, to);
            from = *to;
            a
        })
        .collect()
}

/// Is the hand within `grasp_now_m` / `grasp_now_rad` of the grasp pose?
fn at_grasp(hand: &Isometry3<f64>, grasp: &Isometry3<f64>, params: &PlannerParams) -> bool {
    (hand.translation.vector - grasp.translation.vector).norm() <= params.grasp_now_m
        && hand.rotation.angle_to(&grasp.rotation) <= params.grasp_now_rad
}

/// Is the hand on the grasp's approach corridor: turned little from it, close to its approach
/// axis, and between the standoff and the grasp along it?
fn on_approach(hand: &Isometry3<f64>, grasp: &Isometry3<f64>, params: &PlannerParams) -> bool {
    let axis = grasp.rotation * Vector3::z();
    let offset = hand.translation.vector - grasp.translation.vector;
    let along = offset.dot(&axis);
    let lateral = (offset - axis * along).norm();
    let slack = params.approach_along_m;
    hand.rotation.angle_to(&grasp.rotation) <= params.approach_rad
        && lateral <= params.approach_lateral_m
        && (-params.standoff_m - slack..=slack).contains(&along)
}

/// The rest of the grasp's approach from a hand on its corridor: poses on the approach axis in
/// the grasp's orientation, from one step ahead of the hand's depth along it to the grasp, at
/// most `approach_step_m` apart (the first step also takes the hand back onto the axis, so it
/// arrives as a full approach would); the joint path by IK at every pose from `q_now`, and the
/// poses. None when the IK loses the line.
fn straight_on(
    scratch: &mut MjData<Arc<MjModel>>,
    ids: &RobotIds,
    q_now: &Q,
    hand_now: &Isometry3<f64>,
    grasp: &Isometry3<f64>,
    ik: &IkParams,
    params: &PlannerParams,
) -> Option<(Vec<Q>, Vec<Isometry3<f64>>)> {
    let axis = grasp.rotation * Vector3::z();
    let behind = (grasp.translation.vector - hand_now.translation.vector)
        .dot(&axis)
        .max(0.0);
    let steps = ((behind / params.approach_step_m).ceil() as usize).max(1);
    let mut path = vec![*q_now];
    let mut poses = Vec::with_capacity(steps);
    let mut q = *q_now;
    for k in 1..=steps {
        let left = behind * (steps - k) as f64 / steps as f64;
        let pose = Isometry3::from_parts(
            Translation3::from(grasp.translation.vector - axis * left),
            grasp.rotation,
        );
        let sol = solve_ik(scratch, ids, &q, &pose, ik);
        if !sol.converged(ik) {
            return None;
        }
        q = sol.q;
        path.push(q);
        poses.push(pose);
    }
    Some((path, poses))
}

/// The straight approach from the standoff to the grasp, by IK at a few points along it.
fn approach_path(
    scratch: &mut MjData<Arc<MjModel>>,
    ids: &RobotIds,
    goal: &Goal,
    ik: &IkParams,
) -> Option<Vec<Q>> {
    let mut path = vec![goal.q_standoff];
    let mut q = goal.q_standoff;
    for k in 1..=4 {
        let s = k as f64 / 4.0;
        let pose = Isometry3::from_parts(
            Translation3::from(
                goal.standoff
                    .translation
                    .vector
                    .lerp(&goal.grasp.translation.vector, s),
            ),
            goal.grasp.rotation,
        );
        let sol = solve_ik(scratch, ids, &q, &pose, ik);
        if !sol.converged(ik) {
            return None;
        }
        q = sol.q;
        path.push(q);
    }
    let last = path.last_mut().expect("four points");
    *last = goal.q_grasp;
    Some(path)
}

/// Joint waypoints no further apart than `max_rad` in any joint.
pub fn densify(path: &[Q], max_rad: f64) -> Vec<Q> {
    let mut out = vec![path[0]];
    for pair in path.windows(2) {
        let gap = (0..ARM_JOINTS)
            .map(|j| (pair[1][j] - pair[0][j]).abs())
            .fold(0.0, f64::max);
        let k = ((gap / max_rad).ceil() as usize).max(1);
        for i in 1..=k {
            let s = i as f64 / k as f64;
            out.push(std::array::from_fn(|j| {
                pair[0][j] + s * (pair[1][j] - pair[0][j])
            }));
        }
    }
    out
}

/// The first configuration of `path` (fingers open) at which a robot link touches an obstacle
/// or the table under MuJoCo's own collision detection; the target too unless `allow_target`.
/// The scratch data must hold the scene's current object poses.
pub fn first_contact(
    scratch: &mut MjData<Arc<MjModel>>,
    ids: &RobotIds,
    body_class: &[BodyClass],
    path: &[Q],
    allow_target: bool,
) -> Option<usize> {
    for (k, q) in path.iter().enumerate() {
        pose_arm(scratch, ids, q);
        // SAFETY: model and data belong together; pose_arm ran the kinematics.
        unsafe {
            let m = scratch.model().ffi() as *const _;
            let d = scratch.ffi_mut() as *mut _;
            mj_collision(m, d);
        }
        let geom_body = scratch.model().geom_bodyid();
        let hit = scratch.contact().iter().any(|c| {
            if c.geom1 < 0 || c.geom2 < 0 || c.dist > 0.0 {
                return false;
            }
            let a = body_class[geom_body[c.geom1 as usize] as usize];
            let b = body_class[geom_body[c.geom2 as usize] as usize];
            let robot_and = |x: BodyClass, y: BodyClass| {
                x == BodyClass::Robot
                    && match y {
                        BodyClass::Obstacle | BodyClass::Static => true,
                        BodyClass::Target => !allow_target,
                        BodyClass::Robot => false,
                    }
            };
            robot_and(a, b) || robot_and(b, a)
        });
        if hit {
            return Some(k);
        }
    }
    None
}

/// Hand poses for the env's steps: along `to_standoff` at most `step_m` / `step_rad` apart,
/// the standoff itself, then along `approach` at most `approach_step_m` apart; the last is the
/// grasp.
fn env_steps(
    scratch: &mut MjData<Arc<MjModel>>,
    ids: &RobotIds,
    to_standoff: &[Q],
    approach: &[Q],
    hand_now: &Isometry3<f64>,
    goal: &Goal,
    params: &PlannerParams,
) -> Vec<Isometry3<f64>> {
    let mut hand_poses = |path: &[Q]| -> Vec<Isometry3<f64>> {
        densify(path, 0.01)
            .iter()
            .map(|q| {
                pose_arm(scratch, ids, q);
                body_pose(scratch, ids.hand_body)
            })
            .collect()
    };
    let main = hand_poses(to_standoff);
    let last_leg = hand_poses(approach);
    let mut out = Vec::new();
    let mut last = *hand_now;
    spaced(&main, &mut last, params.step_m, params.step_rad, &mut out);
    if let Some(end) = out.last_mut() {
        *end = goal.standoff;
    } else {
        out.push(goal.standoff);
    }
    last = goal.standoff;
    spaced(
        &last_leg,
        &mut last,
        params.approach_step_m,
        params.step_rad,
        &mut out,
    );
    match out.last_mut() {
        Some(end) if (end.translation.vector - goal.standoff.translation.vector).norm() > 1e-6 => {
            *end = goal.grasp
        }
        _ => out.push(goal.grasp),
    }
    out
}

/// Appends poses of `dense` so that consecutive ones are at most `step_m` / `step_rad` apart
/// (the last of `dense` always included).
fn spaced(
    dense: &[Isometry3<f64>],
    last: &mut Isometry3<f64>,
    step_m: f64,
    step_rad: f64,
    out: &mut Vec<Isometry3<f64>>,
) {
    let far = |a: &Isometry3<f64>, b: &Isometry3<f64>| {
        (a.translation.vector - b.translation.vector).norm() > step_m
            || a.rotation.angle_to(&b.rotation) > step_rad
    };
    for (i, pose) in dense.iter().enumerate() {
        let is_last = i + 1 == dense.len();
        let next_too_far = dense.get(i + 1).is_none_or(|n| far(last, n));
        let moved = (pose.translation.vector - last.translation.vector).norm() > 1e-4
            || last.rotation.angle_to(&pose.rotation) > 1e-3;
        if moved && (next_too_far || is_last) {
            out.push(*pose);
            *last = *pose;
        }
    }
}

/// The obstacle cost of a waypoint: CHOMP hinges on every arm sphere's clearance to its
/// nearest object and to the table.
struct SceneCost<'a> {
    scratch: &'a mut MjData<Arc<MjModel>>,
    ids: &'a RobotIds,
    spheres: &'a [ArmSphere],
    geometry: &'a SceneGeometry,
    params: &'a PlannerParams,
    buffer: SpheresAt,
}

impl WaypointCost for SceneCost<'_> {
    fn cost(&mut self, q: &Q, gradient: Option<&mut Q>) -> f64 {
        let want_grad = gradient.is_some();
        spheres_at(
            self.scratch,
            self.ids,
            self.spheres,
            q,
            want_grad,
            &mut self.buffer,
        );
        let mut total = 0.0;
        let mut grad = [0.0; ARM_JOINTS];
        for (k, s) in self.spheres.iter().enumerate() {
            let c = self.buffer.centres[k];
            let mut terms: Vec<(f64, f64, Vector3<f64>)> = Vec::with_capacity(2);
            // Table: the plane z = 0.
            terms.push((c.z - s.radius_m, self.params.margin_table_m, Vector3::z()));
            // The nearest object that counts for this sphere.
            let mut nearest: Option<(f64, f64, Vector3<f64>)> = None;
            for o in &self.geometry.objects {
                if o.is_target && s.on_gripper {
                    continue;
                }
                let (d, n) = signed_distance(o, &c);
                let d = d - s.radius_m;
                let eps = if o.is_target {
                    self.params.margin_target_m
                } else {
                    self.params.margin_obstacle_m
                };
                if nearest.is_none_or(|(best, _, _)| d < best) {
                    nearest = Some((d, eps, n));
                }
            }
            terms.extend(nearest);
            for (d, eps, n) in terms {
                let (cost, slope) = hinge(d, eps);
                total += cost;
                if want_grad && slope != 0.0 {
                    let g = self.buffer.jacobians[k].transpose() * (n * slope);
                    for j in 0..ARM_JOINTS {
                        grad[j] += g[j];
                    }
                }
            }
        }
        if let Some(out) = gradient {
            for j in 0..ARM_JOINTS {
                out[j] += grad[j];
            }
        }
        total
    }
}
