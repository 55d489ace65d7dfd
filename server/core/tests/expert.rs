//! The expert on real scenes: plans are collision-free under MuJoCo's own contacts, end at the
//! chosen grasp, are the same for the same seed (bit for bit under the iteration budget, run
//! after run and whatever the thread count), go on (not back) from the approach, and executing
//! one closed-loop grasps.

use hcg_core::expert::params::DEFAULT_PLANNING_ITERATIONS;
use hcg_core::expert::planner::{ExpertCache, Plan, PlanFailure, PlannerParams, densify};
use hcg_core::expert::rollout::{RolloutParams, run_rollouts};
use hcg_core::expert::{plan_env, plan_pool};
use hcg_core::hand::FINGER_OPEN_M;
use hcg_core::pool::{EnvPool, PoolConfig};
use hcg_core::robot::{RobotIds, delta_between};
use hcg_core::{Env, EnvConfig, Termination};
use nalgebra::Vector3;

/// The planner's default parameters: an iteration budget, no clock, so the plans (and these
/// tests) depend on the seed only, never on the machine's speed or load.
fn params() -> PlannerParams {
    let p = PlannerParams::default();
    assert_eq!(
        p.time_budget_s, None,
        "the default planner must not read the clock"
    );
    p
}

/// A plan as bits: every number of its path, actions and grasp, its counts; or its failure.
type PlanBits = Result<(Vec<u64>, usize, usize), PlanFailure>;

fn plan_bits(plan: Result<Plan, PlanFailure>) -> PlanBits {
    plan.map(|p| {
        let mut bits: Vec<u64> = p.joint_path.iter().flatten().map(|v| v.to_bits()).collect();
        bits.extend(p.actions.iter().flatten().map(|v| v.to_bits()));
        bits.extend(
            p.world_from_grasp
                .to_homogeneous()
                .iter()
                .map(|v| v.to_bits()),
        );
        (bits, p.chomp_iterations, p.goals_tried)
    })
}

/// The plans of a `threads`-thread pool for the scenes `seeds`, four envs at a time.
fn pool_plans(threads: usize, seeds: &[u64], params: &PlannerParams) -> Vec<PlanBits> {
    let cfg = PoolConfig {
        num_envs: 4,
        threads,
        seed: 0,
        auto_reset: false,
        env: EnvConfig {
            min_obstacles: 5,
            max_obstacles: 7,
            num_points: 256,
            max_target_points: 64,
            ..Default::default()
        },
    };
    let mut pool = EnvPool::new(cfg, &hcg_core::deps_dir()).unwrap();
    let cache = ExpertCache::default();
    let mut out = Vec::new();
    for wave in seeds.chunks(4) {
        let ids: Vec<usize> = (0..wave.len()).collect();
        pool.reset(&ids, Some(wave)).unwrap();
        let plans = plan_pool(&mut pool, &ids, &cache, params).unwrap();
        out.extend(plans.into_iter().map(plan_bits));
    }
    out
}

#[test]
fn iteration_bounded_plans_are_bit_identical_across_runs_and_threads() {
    let seeds: Vec<u64> = (300..312).collect();
    // The default budget, and one so small that it binds (a goal whose CHOMP needs more than a
    // few iterations is cut short, and the search ends with it).
    for budget in [DEFAULT_PLANNING_ITERATIONS, 3] {
        let params = PlannerParams {
            planning_iterations: Some(budget),
            ..params()
        };
        let reference = pool_plans(1, &seeds, &params);
        for threads in [2, 4, 1] {
            let again = pool_plans(threads, &seeds, &params);
            for (k, (a, b)) in reference.iter().zip(&again).enumerate() {
                assert_eq!(
                    a, b,
                    "budget {budget}, seed {}: {threads} threads planned otherwise than 1",
                    seeds[k]
                );
            }
        }
        let found = reference.iter().filter(|p| p.is_ok()).count();
        assert!(
            found >= 6,
            "budget {budget}: only {found} of 12 scenes planned"
        );
        let spent = reference
            .iter()
            .filter_map(|p| p.as_ref().ok())
            .map(|p| p.1)
            .max()
            .unwrap();
        assert!(
            spent <= budget,
            "a plan spent {spent} of {budget} iterations"
        );
        if budget == 3 {
            let bound = reference.iter().any(|p| match p {
                Ok((_, spent, _)) => *spent == budget,
                Err(e) => matches!(e, PlanFailure::OutOfIterations { .. }),
            });
            assert!(bound, "the 3-iteration budget never bound on these scenes");
        }
    }
}

fn env_with_obstacles(n: usize) -> Env {
    let cfg = EnvConfig {
        min_obstacles: n,
        max_obstacles: n,
        num_points: 1024,
        max_target_points: 256,
        ..Default::default()
    };
    Env::new(0, cfg, &hcg_core::deps_dir()).expect("env (did scripts/setup.sh run?)")
}

#[test]
fn plans_are_collision_free_and_end_at_the_grasp() {
    let mut env = env_with_obstacles(5);
    let cache = ExpertCache::default();
    let params = params();
    let mut planned = 0;
    for seed in 0..8 {
        env.reset(700 + seed).unwrap();
        let Ok(plan) = plan_env(&mut env, &cache, &params) else {
            continue;
        };
        planned += 1;
        let path = densify(&plan.joint_path, 0.01);
        assert_eq!(
            env.first_robot_contact(&path, true),
            None,
            "seed {seed}: the arm touches an obstacle or the table"
        );
        let end = env.hand_pose_at(plan.joint_path.last().unwrap()).unwrap();
        let err = (end.translation.vector - plan.world_from_grasp.translation.vector).norm();
        assert!(
            err < 0.01,
            "seed {seed}: the path ends {err} m from the grasp"
        );
        assert!(plan.world_from_grasp.rotation.angle_to(&end.rotation) < 0.05);
        assert_eq!(plan.world_from_hand.last(), Some(&plan.world_from_grasp));
        assert_eq!(plan.actions.len(), plan.world_from_hand.len());
    }
    assert!(planned >= 6, "only {planned} of 8 scenes planned");
}

#[test]
fn the_same_seed_gives_the_same_plan() {
    let mut env = env_with_obstacles(3);
    let params = params();
    env.reset(42).unwrap();
    let a = plan_env(&mut env, &ExpertCache::default(), &params).unwrap();
    env.reset(42).unwrap();
    let b = plan_env(&mut env, &ExpertCache::default(), &params).unwrap();
    assert_eq!(a.joint_path, b.joint_path);
    assert_eq!(a.actions, b.actions);
}

#[test]
fn executing_a_plan_closed_loop_reaches_the_grasp_and_lifts() {
    let mut env = env_with_obstacles(3);
    let cache = ExpertCache::default();
    let mut successes = 0;
    for seed in 0..4 {
        env.reset(900 + seed).unwrap();
        let plan = plan_env(&mut env, &cache, &params()).unwrap();
        let mut info = None;
        for target in &plan.world_from_hand {
            let now = env.world_from_ee().unwrap();
            let a = delta_between(&now, target).map(|v| v as f32);
            let i = *env.step(&a, false).unwrap();
            if i.done {
                info = Some(i);
                break;
            }
        }
        let info = match info {
            Some(i) => i,
            None => {
                let err = (env.world_from_ee().unwrap().translation.vector
                    - plan.world_from_grasp.translation.vector)
                    .norm();
                assert!(
                    err < 0.01,
                    "seed {seed}: the hand stopped {err} m from the grasp"
                );
                *env.step(&[0.0; 6], true).unwrap()
            }
        };
        assert_ne!(
            info.termination,
            Some(Termination::Collision),
            "seed {seed}"
        );
        successes += (info.termination == Some(Termination::Success)) as usize;
    }
    assert!(
        successes >= 3,
        "{successes} of 4 expert grasps lifted the target"
    );
}

#[test]
fn perturbed_rollouts_replan_and_label_every_step() {
    let cfg = PoolConfig {
        num_envs: 2,
        threads: 2,
        seed: 0,
        auto_reset: false,
        env: EnvConfig {
            max_obstacles: 3,
            num_points: 512,
            max_target_points: 128,
            ..Default::default()
        },
    };
    let mut pool = EnvPool::new(cfg, &hcg_core::deps_dir()).unwrap();
    let params = RolloutParams {
        perturb_probability: 0.5,
        noise_seed: 1,
        planner: params(),
        ..Default::default()
    };
    let mut episodes = Vec::new();
    run_rollouts(&mut pool, &[5, 6, 7], &params, |e| {
        episodes.push(e);
        true
    })
    .unwrap();
    assert_eq!(episodes.len(), 3);
    let mut seeds: Vec<u64> = episodes.iter().map(|e| e.scene_seed).collect();
    seeds.sort();
    assert_eq!(seeds, vec![5, 6, 7]);
    let mut replans = 0;
    for e in episodes.iter().filter(|e| e.failure.is_none()) {
        assert!(!e.steps.is_empty() && e.steps.last().unwrap().info.done);
        for s in &e.steps {
            assert_eq!(s.points.len(), 512 * 4);
            assert_eq!(s.perturbed, s.executed_action != s.expert_action);
            assert!(s.expert_grasp || !s.ee_from_plan.is_empty());
        }
        replans += e.replans;
    }
    assert!(replans > 0, "no step was perturbed and replanned");
}

/// Steps the env closed-loop toward `plan`'s poses `from..to`; false if the episode ended.
fn follow(env: &mut Env, plan: &Plan, from: usize, to: usize) -> bool {
    for target in &plan.world_from_hand[from..to] {
        let now = env.world_from_ee().unwrap();
        let a = delta_between(&now, target).map(|v| v as f32);
        if env.step(&a, false).unwrap().done {
            return false;
        }
    }
    true
}

/// A replan from the approach must not back off: at most the approach steps left (plus one to
/// take the hand back onto the axis), the first pose nearer the grasp than the hand is, and
/// the path free of obstacles and the table.
fn assert_goes_on(env: &mut Env, replan: &Plan, steps_left: usize, what: &str) {
    let hand = env.world_from_ee().unwrap();
    let grasp = replan.world_from_grasp.translation.vector;
    assert!(
        !replan.world_from_hand.is_empty() && replan.world_from_hand.len() <= steps_left + 1,
        "{what}: {} poses for {steps_left} approach steps left",
        replan.world_from_hand.len()
    );
    let first = (replan.world_from_hand[0].translation.vector - grasp).norm();
    let now = (hand.translation.vector - grasp).norm();
    assert!(
        first < now,
        "{what}: the first pose is {first} m from the grasp, the hand {now} m"
    );
    assert_eq!(
        replan.world_from_hand.last(),
        Some(&replan.world_from_grasp)
    );
    assert_eq!(replan.actions.len(), replan.world_from_hand.len());
    let path = densify(&replan.joint_path, 0.01);
    assert_eq!(env.first_robot_contact(&path, true), None, "{what}");
}

#[test]
fn replans_on_the_approach_go_on_and_at_the_grasp_grasp_now() {
    let mut env = env_with_obstacles(3);
    let cache = ExpertCache::default();
    let params = params();
    let mut checked = 0;
    for seed in 0..6 {
        env.reset(900 + seed).unwrap();
        let plan = plan_env(&mut env, &cache, &params).unwrap();
        let g = plan.world_from_grasp;
        let standoff = g.translation.vector - g.rotation * Vector3::z() * params.standoff_m;
        let k = plan
            .world_from_hand
            .iter()
            .position(|p| (p.translation.vector - standoff).norm() < 1e-9)
            .expect("the plan passes the standoff");
        let approach_steps = plan.world_from_hand.len() - 1 - k;
        // At the standoff (where the closed loop landed, a few mm off).
        if !follow(&mut env, &plan, 0, k + 1) {
            continue;
        }
        let at_standoff = plan_env(&mut env, &cache, &params).unwrap();
        assert_goes_on(
            &mut env,
            &at_standoff,
            approach_steps,
            &format!("seed {seed}, standoff"),
        );
        // Two steps further along.
        if !follow(&mut env, &at_standoff, 0, 2) {
            continue;
        }
        let part_way = plan_env(&mut env, &cache, &params).unwrap();
        let left = at_standoff.world_from_hand.len() - 2;
        assert_goes_on(&mut env, &part_way, left, &format!("seed {seed}, part-way"));
        // Put the arm at the grasp configuration (the closed loop might trigger the grasp on
        // its way there): the plan is to grasp now.
        let q = *part_way.joint_path.last().unwrap();
        let data = env.sim_data_mut().unwrap();
        let ids = RobotIds::find(data.model()).unwrap();
        ids.set_configuration(data, &q, FINGER_OPEN_M);
        data.forward();
        let now = plan_env(&mut env, &cache, &params).unwrap();
        assert!(
            now.world_from_hand.is_empty() && now.actions.is_empty(),
            "seed {seed}: {} poses from the grasp pose",
            now.world_from_hand.len()
        );
        assert_eq!(now.joint_path, vec![q]);
        let off = (now.world_from_grasp.translation.vector
            - part_way.world_from_grasp.translation.vector)
            .norm();
        assert!(
            off < 0.01,
            "seed {seed}: grasp now {off} m from the planned grasp"
        );
        checked += 1;
    }
    assert!(
        checked >= 4,
        "only {checked} of 6 scenes reached the approach"
    );
}
