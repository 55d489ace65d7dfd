//! Closed-loop expert rollouts on seeded scenes, with optional DART-style perturbations: on a
//! perturbed step the executed action is the expert's plus noise, and the expert replans from
//! where the arm ends up, so every step's label is the (replanned) expert's action. Any step
//! but the grasp itself may be perturbed, the approach included: from a hand still on the
//! approach the replan goes straight on to the grasp (or grasps at once), not back.

use nalgebra::Isometry3;

use super::envs::plan_pool;
use super::planner::{ExpertCache, Plan, PlannerParams};
use crate::episode::{StepInfo, Termination};
use crate::error::CoreError;
use crate::pool::EnvPool;
use crate::rng::{Rng, mix_seed};
use crate::robot::delta_between;

#[derive(Clone, Debug)]
pub struct RolloutParams {
    pub planner: PlannerParams,
    /// Chance per step (every step but the grasp step, the approach included) that the
    /// executed action is perturbed; the expert replans after each perturbed step.
    pub perturb_probability: f64,
    /// Uniform noise bounds per axis: translation (m) and rotation vector (rad).
    pub perturb_translation_m: f64,
    pub perturb_rotation_rad: f64,
    /// The bounds' scale on the approach (within the standoff distance of the grasp): noise
    /// that is recoverable in the open is a collision or a failed grasp next to the target,
    /// where the policy must learn precise corrections rather than big ones.
    pub approach_noise_scale: f64,
    pub noise_seed: u64,
    /// Probe every step's state with a grasp (`Env::probe_grasp`) and record whether closing
    /// there would have succeeded (`RolloutStep::closure_success`): hindsight grasp labels.
    pub probe_grasps: bool,
}

impl Default for RolloutParams {
    fn default() -> Self {
        Self {
            planner: PlannerParams::default(),
            perturb_probability: 0.0,
            perturb_translation_m: 0.03,
            perturb_rotation_rad: 0.2,
            approach_noise_scale: 0.3,
            noise_seed: 0,
            probe_grasps: false,
        }
    }
}

/// One step of an expert episode: what the policy saw and what the expert says.
#[derive(Clone, Debug)]
pub struct RolloutStep {
    /// Observation before the step: (P, 4) points, 9 joints, steps left.
    pub points: Vec<f32>,
    pub joints: [f32; 9],
    pub remaining: u32,
    /// The expert's action from here (to its plan's next pose), in the current `ee` frame.
    pub expert_action: [f64; 6],
    /// The expert's grasp pose relative to the current hand pose.
    pub expert_goal: [f64; 6],
    /// Does the expert grasp on this step?
    pub expert_grasp: bool,
    /// Would a grasp asked on this step (instead of the action) have succeeded? Probed from
    /// the state before the step when `RolloutParams::probe_grasps`, else `None`.
    pub closure_success: Option<bool>,
    /// What was executed (the expert's action, perturbed or not).
    pub executed_action: [f64; 6],
    pub perturbed: bool,
    /// The plan's remaining hand poses (from the next one to the grasp) in the current `ee` frame.
    pub ee_from_plan: Vec<Isometry3<f64>>,
    pub info: StepInfo,
}

#[derive(Clone, Debug)]
pub struct RolloutEpisode {
    pub scene_seed: u64,
    pub steps: Vec<RolloutStep>,
    /// Why the expert had no plan at the start (the episode then has no steps).
    pub failure: Option<String>,
    pub termination: Option<Termination>,
    pub planning_time_s: f64,
    pub replans: u32,
    /// Each plan found (the first, then every replan): its planning time and the CHOMP
    /// iterations it spent, in order.
    pub plans: Vec<PlanCost>,
}

/// What one plan cost: wall-clock seconds (the machine's) and CHOMP iterations (the state's).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanCost {
    pub time_s: f64,
    pub chomp_iterations: usize,
}

impl PlanCost {
    fn of(plan: &Plan) -> Self {
        Self {
            time_s: plan.planning_time_s,
            chomp_iterations: plan.chomp_iterations,
        }
    }
}

struct Active {
    plan: Plan,
    /// Index of the plan pose the next step aims at; `plan.world_from_hand.len()` = grasp step
    /// (at once for an empty plan: the hand is at the grasp).
    next: usize,
    episode: RolloutEpisode,
}

/// Runs one episode per seed on `pool` (`pool.len()` at a time; the pool must not auto-reset)
/// and hands each finished episode to `emit`; stops early when `emit` returns false.
pub fn run_rollouts(
    pool: &mut EnvPool,
    seeds: &[u64],
    params: &RolloutParams,
    mut emit: impl FnMut(RolloutEpisode) -> bool,
) -> Result<(), CoreError> {
    let b = pool.len();
    // Grasp sets and shapes are computed once per object for the whole run.
    let cache = ExpertCache::default();
    for wave in seeds.chunks(b) {
        let ids: Vec<usize> = (0..wave.len()).collect();
        pool.reset(&ids, Some(wave))?;
        let plans = plan_pool(pool, &ids, &cache, &params.planner)?;
        let mut active: Vec<Option<Active>> = Vec::with_capacity(b);
        for (&seed, plan) in wave.iter().zip(plans) {
            match plan {
                Ok(plan) => active.push(Some(Active {
                    episode: RolloutEpisode {
                        scene_seed: seed,
                        steps: Vec::new(),
                        failure: None,
                        termination: None,
                        planning_time_s: plan.planning_time_s,
                        replans: 0,
                        plans: vec![PlanCost::of(&plan)],
                    },
                    plan,
                    next: 0,
                })),
                Err(why) => {
                    active.push(None);
                    let failed = RolloutEpisode {
                        scene_seed: seed,
                        steps: Vec::new(),
                        failure: Some(why.to_string()),
                        termination: None,
                        planning_time_s: 0.0,
                        replans: 0,
                        plans: Vec::new(),
                    };
                    if !emit(failed) {
                        return Ok(());
                    }
                }
            }
        }
        let mut rngs: Vec<Rng> = wave
            .iter()
            .map(|&s| Rng::new(mix_seed(&[params.noise_seed, s])))
            .collect();
        loop {
            let running: Vec<usize> = ids
                .iter()
                .copied()
                .filter(|&i| active[i].is_some())
                .collect();
            if running.is_empty() {
                break;
            }
            let mut actions = vec![[0.0f32; 6]; b];
            let mut grasp = vec![false; b];
            let mut perturbed = vec![false; b];
            let mut closure = vec![None; b];
            if params.probe_grasps {
                for (&i, probe) in running.iter().zip(pool.probe_grasps(&running)?) {
                    closure[i] = Some(probe.success());
                }
            }
            for &i in &running {
                let a = active[i].as_mut().expect("running");
                let env = pool.env(i).expect("env");
                let now = env.world_from_ee().expect("scene");
                let at_grasp = a.next >= a.plan.world_from_hand.len();
                let target = if at_grasp {
                    now
                } else {
                    a.plan.world_from_hand[a.next]
                };
                let expert_action = delta_between(&now, &target);
                let mut executed = expert_action;
                // Perturb anywhere on the way, the approach too; the grasp step stays clean (a
                // perturbed grasp would close the fingers where the expert did not choose).
                if !at_grasp && rngs[i].unit() < params.perturb_probability {
                    let to_grasp = (target.translation.vector
                        - a.plan.world_from_grasp.translation.vector)
                        .norm();
                    let scale = if to_grasp <= params.planner.standoff_m + 0.01 {
                        params.approach_noise_scale
                    } else {
                        1.0
                    };
                    for k in 0..6 {
                        let bound = scale
                            * if k < 3 {
                                params.perturb_translation_m
                            } else {
                                params.perturb_rotation_rad
                            };
                        executed[k] += rngs[i].uniform(-bound, bound);
                    }
                    perturbed[i] = true;
                }
                let ee_from_world = now.inverse();
                a.episode.steps.push(RolloutStep {
                    points: pool.batch.points_of(i).to_vec(),
                    joints: *pool.batch.joints_of(i),
                    remaining: env.remaining(),
                    expert_action,
                    expert_goal: delta_between(&now, &a.plan.world_from_grasp),
                    expert_grasp: at_grasp,
                    closure_success: closure[i],
                    executed_action: executed,
                    perturbed: perturbed[i],
                    ee_from_plan: a.plan.world_from_hand
                        [a.next.min(a.plan.world_from_hand.len())..]
                        .iter()
                        .map(|p| ee_from_world * p)
                        .collect(),
                    info: StepInfo::default(),
                });
                actions[i] = executed.map(|v| v as f32);
                grasp[i] = at_grasp;
            }
            let infos = pool.step_some(&running, &actions, &grasp)?;
            let mut replan = Vec::new();
            for (&i, info) in running.iter().zip(infos) {
                let a = active[i].as_mut().expect("running");
                a.episode.steps.last_mut().expect("just pushed").info = info;
                if info.done {
                    let mut done = active[i].take().expect("running");
                    done.episode.termination = info.termination;
                    if !emit(done.episode) {
                        return Ok(());
                    }
                } else if perturbed[i] {
                    replan.push(i);
                } else {
                    a.next += 1;
                }
            }
            if !replan.is_empty() {
                for (i, plan) in
                    replan
                        .iter()
                        .zip(plan_pool(pool, &replan, &cache, &params.planner)?)
                {
                    let a = active[*i].as_mut().expect("running");
                    match plan {
                        Ok(plan) => {
                            a.episode.planning_time_s += plan.planning_time_s;
                            a.episode.replans += 1;
                            a.episode.plans.push(PlanCost::of(&plan));
                            a.plan = plan;
                            a.next = 0;
                        }
                        // No new plan from here: keep following the old one.
                        Err(_) => a.next += 1,
                    }
                }
            }
        }
    }
    Ok(())
}
