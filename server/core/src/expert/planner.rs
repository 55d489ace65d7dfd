//! The expert planner, in the spirit of OMG-Planner: from the current state, keep the target's
//! grasps whose open gripper is free of the other objects and the table and whose grasp and
//! standoff poses have IK solutions; then, goal by goal in order of preference, optimise a
//! joint path to the standoff with CHOMP, check it (and the straight approach to the grasp)
//! against MuJoCo's own contacts, and resample the first good one into env steps. A hand that
//! is already at a grasp gets an empty plan (grasp now), and one already on a grasp's approach
//! goes straight on to it, so states near the target (a perturbed approach, a learned policy's
//! visit) are labelled forward, not back to the standoff.

//!
//! This file holds the search; the parts live beside it: `params` (the knobs every part reads),
//! `cache` (what plans share across scenes), `goal_set` (grasps placed in the scene, the hand
//! near one), `waypoints` (joint paths to env steps), `scene_cost` (the obstacle cost CHOMP
//! minimises).
//!
//! The search's work is bounded by a count (`PlannerParams.planning_iterations`: CHOMP
//! iterations summed over the goals tried), so the same state gives the same plan on any
//! machine; a wall-clock budget (`time_budget_s`) is an option, checked between goals.

use std::time::{Duration, Instant};

use nalgebra::Isometry3;

use super::arm_model::{ArmSphere, SpheresAt};
use super::chomp::{ChompParams, Q, optimise};
use super::goal_set::{Goal, Rejected, at_grasp, on_approach, scene_grasp};
use super::scene_cost::SceneCost;
use super::waypoints::{actions_along, approach_path, env_steps, straight_on};
use crate::contact::first_contact;
use crate::env::SceneState;
use crate::robot::{IkParams, body_pose, pose_arm, solve_ik};

pub use super::cache::ExpertCache;
pub use super::params::PlannerParams;
pub use super::waypoints::densify;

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
    /// CHOMP iterations spent, summed over the goals optimised (what `planning_iterations`
    /// bounds).
    pub chomp_iterations: usize,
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
    #[error(
        "the iteration budget ({iterations} CHOMP iterations) ran out after {tried} of {goals} goals"
    )]
    OutOfIterations {
        goals: usize,
        tried: usize,
        iterations: usize,
    },
    #[error("the env has no scene")]
    NoScene,
    #[error("{0}")]
    Geometry(String),
}

/// A plan from the scene's current state to a grasp of its target. Works on the scene's
/// scratch data only: the simulation itself is not touched.
pub fn plan(
    scene: SceneState<'_>,
    cache: &ExpertCache,
    params: &PlannerParams,
) -> Result<Plan, PlanFailure> {
    let started = Instant::now();
    let deadline = params
        .time_budget_s
        .map(|t| started + Duration::from_secs_f64(t));
    let out_of_time = || deadline.is_some_and(|d| Instant::now() > d);
    let SceneState {
        scratch,
        qpos,
        ids,
        body_class,
        objects,
    } = scene;
    let target_model = &objects.first().ok_or(PlanFailure::NoScene)?.model;
    scratch.qpos_mut().copy_from_slice(qpos);
    let q_now: Q = ids.arm_q(scratch);
    let geometry = cache
        .geometry(&objects)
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
        chomp_iterations: 0,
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
        if goals.len() >= params.max_goals || out_of_time() {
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

    let spheres: &[ArmSphere] = cache.spheres(scratch.model(), ids);
    let mut tried = 0;
    // CHOMP iterations left to spend: the last goal tried gets what remains of the budget.
    let budget = params.planning_iterations.unwrap_or(usize::MAX);
    let mut spent = 0;
    for goal in &goals {
        if out_of_time() {
            return Err(PlanFailure::OutOfTime {
                goals: goals.len(),
                tried,
            });
        }
        if spent >= budget {
            return Err(PlanFailure::OutOfIterations {
                goals: goals.len(),
                tried,
                iterations: budget,
            });
        }
        tried += 1;
        let chomp = ChompParams {
            max_iterations: params.chomp.max_iterations.min(budget - spent),
            ..params.chomp.clone()
        };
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
            &chomp,
            &mut cost,
            // Counted iterations keep plans deterministic; the clock, if any, is checked
            // between goals.
            || true,
        );
        spent += trajectory.iterations;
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
            chomp_iterations: spent,
            goals: goals.len(),
            goals_tried: tried,
        });
    }
    Err(PlanFailure::NoPath {
        goals: goals.len(),
        tried,
    })
}
