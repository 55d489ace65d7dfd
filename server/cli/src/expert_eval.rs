//! `hcg-server expert`: the expert planner's success, collision and planning-time table over
//! seeded scenes, executed closed-loop in the real env (each step aims the hand at the plan's
//! next pose from where it really is; a grasp step after the last pose, or at once when the
//! plan is empty). With `--perturb`, DART-perturbed steps as in the rollouts, each replanned.

use std::time::Instant;

use anyhow::Result;
use hcg_core::Termination;
use hcg_core::expert::rollout::{RolloutParams, run_rollouts};
use hcg_core::pool::{EnvPool, PoolConfig};

/// One scene's outcome.
#[derive(Clone, Debug, Default)]
pub struct Outcome {
    pub scene_seed: u64,
    /// Why the expert had no plan, if it had none.
    pub failure: Option<String>,
    pub termination: Option<Termination>,
    pub plan_s: f64,
    pub steps: u32,
    pub lifted_m: f32,
    pub replans: u32,
}

/// Runs the expert closed-loop on scenes `seeds`, `cfg.num_envs` at a time (the core's rollout
/// loop, with nothing recorded beyond the outcome).
pub fn run_scenes(
    cfg: &PoolConfig,
    seeds: &[u64],
    rollout: &RolloutParams,
) -> Result<Vec<Outcome>> {
    let mut pool = EnvPool::new(
        PoolConfig {
            auto_reset: false,
            ..cfg.clone()
        },
        &hcg_core::deps_dir(),
    )?;
    let mut outcomes = Vec::with_capacity(seeds.len());
    run_rollouts(&mut pool, seeds, rollout, |e| {
        let last = e.steps.last().map(|s| s.info);
        outcomes.push(Outcome {
            scene_seed: e.scene_seed,
            failure: e.failure,
            termination: e.termination,
            plan_s: e.planning_time_s,
            steps: last.map_or(0, |i| i.step),
            lifted_m: last.map_or(0.0, |i| i.lifted_m),
            replans: e.replans,
        });
        true
    })?;
    Ok(outcomes)
}

pub fn run(
    cfg: PoolConfig,
    scenes: usize,
    seed: u64,
    counts: &[usize],
    params: RolloutParams,
    verbose: bool,
) -> Result<()> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&params.perturb_probability),
        "--perturb {} is not in [0, 1]",
        params.perturb_probability
    );
    println!(
        "Expert planner, {} scenes per row from seed {seed}, objects {:?}/{:?}, budget {} s per plan, {} envs in parallel, perturbation chance {} per step",
        scenes,
        cfg.env.object_set,
        cfg.env.split,
        params.planner.time_budget_s,
        cfg.num_envs,
        params.perturb_probability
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
        let no_plan = count(&|o| o.failure.is_some());
        let other = 1.0 - success - collision - no_plan;
        let mut times: Vec<f64> = out
            .iter()
            .filter(|o| o.failure.is_none())
            .map(|o| o.plan_s)
            .collect();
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
                    "  seed {}: {:?} after {} steps, lifted {:.3} m{}",
                    o.scene_seed,
                    o.termination,
                    o.steps,
                    o.lifted_m,
                    o.failure
                        .as_deref()
                        .map(|f| format!(" ({f})"))
                        .unwrap_or_default()
                );
            }
        }
        let replans: u32 = out.iter().map(|o| o.replans).sum();
        eprintln!(
            "obstacles {n}: {reasons:?}, {replans} replans, in {:.1} s",
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
