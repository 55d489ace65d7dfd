//! The expert through the API: plans for envs of a pool, and streamed batch rollouts. Request
//! checks and conversions only; the planner and the rollout loop live in the core.

use std::collections::HashSet;

use hcg_core::expert::planner::{Plan, PlanFailure, PlannerParams};
use hcg_core::expert::rollout::{RolloutEpisode, RolloutParams};
use nalgebra::Isometry3;

use super::error::ServiceError;
use super::proto;
use super::tensor::{self, matrix};

/// The planner's settings for a request's optional budgets: neither set, the default count of
/// CHOMP iterations; `time_budget_s` alone, the wall clock alone (the planner before 0.4.0);
/// `planning_iterations` alone, that count; both, both bound the plan.
pub fn planner_params(
    time_budget_s: Option<f64>,
    planning_iterations: Option<u32>,
) -> Result<PlannerParams, ServiceError> {
    let mut p = PlannerParams::default();
    if let Some(t) = time_budget_s {
        if !(t.is_finite() && t > 0.0 && t <= 60.0) {
            return Err(ServiceError::invalid(
                "time_budget_s",
                format!("{t} is not in (0, 60] seconds"),
            ));
        }
        p.time_budget_s = Some(t);
        p.planning_iterations = None;
    }
    if let Some(n) = planning_iterations {
        // The whole search (every goal optimised in full, 0.1-0.2 s a goal) is the most a plan
        // can spend: a few seconds on an idle core, so no validated request holds a worker long
        // (a wall clock alone leaves the same bound: the search holds no more).
        let max = p.max_planning_iterations();
        if n == 0 || n as usize > max {
            return Err(ServiceError::invalid(
                "planning_iterations",
                format!(
                    "{n} is not in [1, {max}] CHOMP iterations ({} goals of {} at most: the \
                     whole search)",
                    p.max_goals, p.chomp.max_iterations
                ),
            ));
        }
        p.planning_iterations = Some(n as usize);
    }
    Ok(p)
}

/// A Plan request's settings: its budgets and approach corridor.
pub fn plan_params(req: &proto::PlanRequest) -> Result<PlannerParams, ServiceError> {
    let mut p = planner_params(req.time_budget_s, req.planning_iterations)?;
    if let Some(rad) = req.approach_rad {
        p.approach_rad = within("approach_rad", rad, std::f64::consts::PI, " radians")?;
    }
    if let Some(m) = req.approach_lateral_m {
        p.approach_lateral_m = within("approach_lateral_m", m, p.standoff_m, " metres")?;
    }
    Ok(p)
}

/// `value` if it lies in [0, `max`] (NaN never does), else an invalid-argument error naming
/// `field`.
fn within(field: &'static str, value: f64, max: f64, unit: &str) -> Result<f64, ServiceError> {
    if (0.0..=max).contains(&value) {
        Ok(value)
    } else {
        Err(ServiceError::invalid(
            field,
            format!("{value} is not in [0, {max}]{unit}"),
        ))
    }
}

/// The scenes a Rollout request asks for: 1 to 1000000 seeds, none listed twice.
pub fn rollout_seeds(req: &proto::RolloutRequest) -> Result<(), ServiceError> {
    if req.scene_seeds.is_empty() || req.scene_seeds.len() > 1_000_000 {
        return Err(ServiceError::invalid(
            "scene_seeds",
            format!("{} seeds: give 1 to 1000000", req.scene_seeds.len()),
        ));
    }
    let mut seen = HashSet::with_capacity(req.scene_seeds.len());
    if let Some(seed) = req.scene_seeds.iter().find(|&&s| !seen.insert(s)) {
        return Err(ServiceError::invalid(
            "scene_seeds",
            format!("seed {seed} is listed twice: each scene is rolled out once"),
        ));
    }
    Ok(())
}

/// Rollout settings from a request, checked against the action bounds.
pub fn rollout_params(
    req: &proto::RolloutRequest,
    max_translation_m: f64,
    max_rotation_rad: f64,
) -> Result<RolloutParams, ServiceError> {
    let mut p = RolloutParams {
        planner: planner_params(req.time_budget_s, req.planning_iterations)?,
        perturb_probability: req.perturb_probability,
        noise_seed: req.noise_seed,
        probe_grasps: req.probe_grasps,
        ..Default::default()
    };
    within("perturb_probability", p.perturb_probability, 1.0, "")?;
    if let Some(t) = req.perturb_translation_m {
        p.perturb_translation_m = within("perturb_translation_m", t, max_translation_m, "")?;
    }
    if let Some(r) = req.perturb_rotation_rad {
        p.perturb_rotation_rad = within("perturb_rotation_rad", r, max_rotation_rad, "")?;
    }
    Ok(p)
}

fn poses(list: &[Isometry3<f64>]) -> proto::Tensor {
    let flat: Vec<f64> = list.iter().flat_map(matrix).collect();
    tensor::f64s(&flat, &[list.len(), 4, 4])
}

pub fn env_plan(env_id: usize, plan: Result<Plan, PlanFailure>) -> proto::EnvPlan {
    match plan {
        Ok(p) => {
            let joints: Vec<f64> = p.joint_path.iter().flatten().copied().collect();
            let actions: Vec<f32> = p.actions.iter().flatten().map(|&v| v as f32).collect();
            proto::EnvPlan {
                env_id: env_id as u32,
                found: true,
                failure: String::new(),
                world_from_hand: Some(poses(&p.world_from_hand)),
                joint_path: Some(tensor::f64s(&joints, &[p.joint_path.len(), 7])),
                actions: Some(tensor::f32s(&actions, &[p.actions.len(), 6])),
                world_from_grasp: Some(tensor::f64s(&matrix(&p.world_from_grasp), &[4, 4])),
                planning_time_s: p.planning_time_s,
                goals: p.goals as u32,
            }
        }
        Err(why) => proto::EnvPlan {
            env_id: env_id as u32,
            found: false,
            failure: why.to_string(),
            ..Default::default()
        },
    }
}

/// Packs an episode: one row per step, plan poses padded with identity to the longest.
pub fn rollout_episode(
    e: RolloutEpisode,
    num_points: usize,
    options: &proto::PoolOptions,
) -> proto::RolloutResponse {
    let t = e.steps.len();
    let probed = e.steps.iter().any(|s| s.closure_success.is_some());
    let k = e
        .steps
        .iter()
        .map(|s| s.ee_from_plan.len())
        .max()
        .unwrap_or(0);
    let f32s6 = |f: &dyn Fn(&hcg_core::expert::rollout::RolloutStep) -> [f64; 6]| {
        let flat: Vec<f32> = e
            .steps
            .iter()
            .flat_map(|s| f(s).map(|v| v as f32))
            .collect();
        tensor::f32s(&flat, &[t, 6])
    };
    let identity = matrix(&Isometry3::identity()).map(|v| v as f32);
    let mut plan = Vec::with_capacity(t * k * 16);
    for s in &e.steps {
        for j in 0..k {
            match s.ee_from_plan.get(j) {
                Some(p) => plan.extend(matrix(p).map(|v| v as f32)),
                None => plan.extend(identity),
            }
        }
    }
    let points: Vec<f32> = e
        .steps
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .collect();
    let joints: Vec<f32> = e.steps.iter().flat_map(|s| s.joints).collect();
    let remaining: Vec<u32> = e.steps.iter().map(|s| s.remaining).collect();
    let reward: Vec<f32> = e.steps.iter().map(|s| s.info.reward).collect();
    let plan_length: Vec<u32> = e
        .steps
        .iter()
        .map(|s| s.ee_from_plan.len() as u32)
        .collect();
    proto::RolloutResponse {
        scene_seed: e.scene_seed,
        failure: e.failure.unwrap_or_default(),
        termination: super::reply::termination_code(e.termination) as i32,
        steps: t as u32,
        planning_time_s: e.planning_time_s,
        replans: e.replans,
        points: Some(tensor::f32s(&points, &[t, num_points, 4])),
        joints: Some(tensor::f32s(&joints, &[t, 9])),
        remaining: Some(tensor::u32s(&remaining, &[t])),
        expert_action: Some(f32s6(&|s| s.expert_action)),
        expert_goal: Some(f32s6(&|s| s.expert_goal)),
        expert_grasp: Some(tensor::bools(e.steps.iter().map(|s| s.expert_grasp), &[t])),
        executed_action: Some(f32s6(&|s| s.executed_action)),
        perturbed: Some(tensor::bools(e.steps.iter().map(|s| s.perturbed), &[t])),
        ee_from_plan: Some(tensor::f32s(&plan, &[t, k, 4, 4])),
        plan_length: Some(tensor::u32s(&plan_length, &[t])),
        reward: Some(tensor::f32s(&reward, &[t])),
        done: Some(tensor::bools(e.steps.iter().map(|s| s.info.done), &[t])),
        options: Some(options.clone()),
        closure_success: probed.then(|| {
            tensor::bools(
                e.steps.iter().map(|s| s.closure_success == Some(true)),
                &[t],
            )
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_budgets_select_the_planner() {
        let default = planner_params(None, None).unwrap();
        assert_eq!(
            (default.planning_iterations, default.time_budget_s),
            (
                Some(hcg_core::expert::params::DEFAULT_PLANNING_ITERATIONS),
                None
            )
        );
        let clock = planner_params(Some(0.5), None).unwrap();
        assert_eq!(
            (clock.planning_iterations, clock.time_budget_s),
            (None, Some(0.5))
        );
        let both = planner_params(Some(0.5), Some(80)).unwrap();
        assert_eq!(
            (both.planning_iterations, both.time_budget_s),
            (Some(80), Some(0.5))
        );
        let max = default.max_planning_iterations() as u32;
        assert!(planner_params(None, Some(max)).is_ok());
        for bad in [0, max + 1, u32::MAX] {
            let e = planner_params(None, Some(bad)).unwrap_err();
            assert!(e.to_string().contains("planning_iterations"), "{e}");
        }
    }

    #[test]
    fn a_grasp_now_plan_encodes_as_empty_arrays() {
        let grasp = Isometry3::translation(0.5, 0.0, 0.1);
        let plan = Plan {
            joint_path: vec![[0.1; 7]],
            world_from_hand: Vec::new(),
            actions: Vec::new(),
            world_from_grasp: grasp,
            planning_time_s: 0.01,
            chomp_iterations: 0,
            goals: 1,
            goals_tried: 0,
        };
        let p = env_plan(3, Ok(plan));
        assert!(p.found && p.failure.is_empty());
        let hand = p.world_from_hand.unwrap();
        assert_eq!((hand.shape, hand.data.len()), (vec![0, 4, 4], 0));
        let actions = p.actions.unwrap();
        assert_eq!((actions.shape, actions.data.len()), (vec![0, 6], 0));
        let joints = p.joint_path.unwrap();
        assert_eq!((joints.shape, joints.data.len()), (vec![1, 7], 7 * 8));
        assert_eq!(p.world_from_grasp.unwrap().shape, vec![4, 4]);
    }
}
