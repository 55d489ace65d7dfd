//! `hcg-server expert`: the expert planner's success, collision and planning-time table over
//! seeded scenes, executed closed-loop in the real env (each step aims the hand at the plan's
//! next pose from where it really is; a grasp step after the last pose).

use std::time::Instant;

use anyhow::Result;
use hcg_core::Termination;
use hcg_core::expert::planner::PlannerParams;
use hcg_core::pool::{EnvPool, PoolConfig};
use hcg_core::robot::delta_between;

/// One scene's outcome.
#[derive(Clone, Debug, Default)]
pub struct Outcome {
    pub planned: bool,
    pub failure: Option<String>,
    pub termination: Option<Termination>,
    pub plan_s: f64,
    pub steps: u32,
    /// Distance of the hand from the planned grasp pose when the grasp was asked for.
    pub grasp_error_m: Option<f64>,
    pub plan_steps: usize,
    pub lifted_m: f32,
    pub target: String,
    pub approach_z: f64,
}

/// Runs the expert on scenes `seeds`, `cfg.num_envs` at a time.
pub fn run_scenes(cfg: &PoolConfig, seeds: &[u64], params: &PlannerParams) -> Result<Vec<Outcome>> {
    let mut pool = EnvPool::new(
        PoolConfig {
            auto_reset: false,
            ..cfg.clone()
        },
        &hcg_core::deps_dir(),
    )?;
    let b = pool.len();
    let mut outcomes = Vec::with_capacity(seeds.len());
    for wave in seeds.chunks(b) {
        let ids: Vec<usize> = (0..wave.len()).collect();
        pool.reset(&ids, Some(wave))?;
        let plans = pool.plan_expert(&ids, params)?;
        let mut results: Vec<Outcome> = plans
            .iter()
            .enumerate()
            .map(|(i, p)| match p {
                Ok(plan) => Outcome {
                    target: pool
                        .env(i)
                        .map(|e| e.objects()[0].name.clone())
                        .unwrap_or_default(),
                    approach_z: (plan.world_from_grasp.rotation * nalgebra::Vector3::z()).z,
                    planned: true,
                    plan_s: plan.planning_time_s,
                    plan_steps: plan.world_from_hand.len(),
                    ..Default::default()
                },
                Err(e) => Outcome {
                    target: pool
                        .env(i)
                        .map(|e| e.objects()[0].name.clone())
                        .unwrap_or_default(),
                    failure: Some(e.to_string()),
                    ..Default::default()
                },
            })
            .collect();
        let targets: Vec<Vec<nalgebra::Isometry3<f64>>> = plans
            .iter()
            .map(|p| {
                p.as_ref()
                    .map(|p| p.world_from_hand.clone())
                    .unwrap_or_default()
            })
            .collect();
        let longest = targets.iter().map(Vec::len).max().unwrap_or(0);
        // Step k aims at pose k; one more step grasps.
        for k in 0..=longest {
            let active: Vec<usize> = ids
                .iter()
                .copied()
                .filter(|&i| {
                    results[i].planned && results[i].termination.is_none() && k <= targets[i].len()
                })
                .collect();
            if active.is_empty() {
                break;
            }
            let mut actions = vec![[0.0f32; 6]; b];
            let mut grasp = vec![false; b];
            for &i in &active {
                if k == targets[i].len() {
                    grasp[i] = true;
                    let now = pool.env(i).and_then(|e| e.world_from_ee()).expect("scene");
                    let goal = targets[i].last().expect("plans end at a grasp");
                    results[i].grasp_error_m =
                        Some((now.translation.vector - goal.translation.vector).norm());
                } else {
                    let now = pool.env(i).and_then(|e| e.world_from_ee()).expect("scene");
                    let d = delta_between(&now, &targets[i][k]);
                    actions[i] = d.map(|v| v as f32);
                }
            }
            let infos = pool.step_some(&active, &actions, &grasp)?;
            for (&i, info) in active.iter().zip(infos) {
                results[i].steps = info.step;
                results[i].lifted_m = info.lifted_m;
                if info.done {
                    results[i].termination = info.termination;
                }
            }
        }
        outcomes.extend(results);
    }
    Ok(outcomes)
}

pub fn run(
    cfg: PoolConfig,
    scenes: usize,
    seed: u64,
    counts: &[usize],
    params: PlannerParams,
    verbose: bool,
) -> Result<()> {
    println!(
        "Expert planner, {} scenes per row from seed {seed}, objects {:?}/{:?}, budget {} s per plan, {} envs in parallel",
        scenes, cfg.env.object_set, cfg.env.split, params.time_budget_s, cfg.num_envs
    );
    println!(
        "\n| obstacles | scenes | success | collision | no plan | other ends | plan s (mean) | plan s (p95) | steps (mean) |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for &n in counts {
        let mut row_cfg = cfg.clone();
        row_cfg.env.min_obstacles = n;
        row_cfg.env.max_obstacles = n;
        let seeds: Vec<u64> = (0..scenes as u64)
            .map(|k| seed + 1000 * n as u64 + k)
            .collect();
        let started = Instant::now();
        let out = run_scenes(&row_cfg, &seeds, &params)?;
        let count = |f: &dyn Fn(&Outcome) -> bool| {
            out.iter().filter(|o| f(o)).count() as f64 / out.len() as f64
        };
        let success = count(&|o| o.termination == Some(Termination::Success));
        let collision = count(&|o| o.termination == Some(Termination::Collision));
        let no_plan = count(&|o| !o.planned);
        let other = 1.0 - success - collision - no_plan;
        let mut times: Vec<f64> = out.iter().map(|o| o.plan_s).filter(|&t| t > 0.0).collect();
        times.sort_by(f64::total_cmp);
        let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
        let p95 = times
            .get(((times.len() as f64 * 0.95) as usize).min(times.len().saturating_sub(1)))
            .copied()
            .unwrap_or(0.0);
        let steps = out.iter().map(|o| o.steps as f64).sum::<f64>() / out.len() as f64;
        println!(
            "| {n} | {} | {success:.3} | {collision:.3} | {no_plan:.3} | {other:.3} | {mean:.3} | {p95:.3} | {steps:.1} |",
            out.len()
        );
        let mut reasons: std::collections::BTreeMap<String, usize> = Default::default();
        for o in &out {
            let key = match (&o.failure, o.termination) {
                (Some(f), _) => f.split(" (").next().unwrap_or(f).to_string(),
                (None, Some(t)) => t.as_str().to_string(),
                (None, None) => "unfinished".into(),
            };
            *reasons.entry(key).or_default() += 1;
            if verbose {
                eprintln!(
                    "  {:?} steps {} of {} grasp error {:?} lifted {:.3} target {} approach z {:.2}",
                    o.termination,
                    o.steps,
                    o.plan_steps,
                    o.grasp_error_m,
                    o.lifted_m,
                    o.target,
                    o.approach_z
                );
            }
        }
        eprintln!(
            "obstacles {n}: {reasons:?} in {:.1} s",
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
