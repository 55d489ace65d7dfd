//! `hcg-server expert`: the expert planner's success, collision and planning-time table over
//! seeded scenes, executed closed-loop in the real env (each step aims the hand at the plan's
//! next pose from where it really is; a grasp step after the last pose, or at once when the
//! plan is empty). With `--perturb`, DART-perturbed steps as in the rollouts, each replanned.
//! With `--compare`, the wall-clock planner beside the iteration-bounded one on the same scenes.

use std::time::Instant;

use anyhow::Result;
use hcg_core::Termination;
use hcg_core::expert::planner::PlannerParams;
use hcg_core::expert::rollout::{PlanCost, RolloutParams, run_rollouts};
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
    /// Every plan found on the way (the first and the replans).
    pub plans: Vec<PlanCost>,
}

/// The planner's budgets from the command line: the wall clock, the count, or both; with
/// `compare`, the wall clock (default 1 s) against the count (default the default).
#[derive(Clone, Copy, Debug, Default)]
pub struct Budgets {
    pub time_s: Option<f64>,
    pub iterations: Option<usize>,
    pub compare: bool,
}

impl Budgets {
    /// The planners to play, each with its name: one, or the two compared.
    fn planners(&self) -> Result<Vec<(String, PlannerParams)>> {
        let defaults = PlannerParams::default();
        let max = defaults.max_planning_iterations();
        if let Some(n) = self.iterations {
            anyhow::ensure!(
                (1..=max).contains(&n),
                "--planning-iterations {n} is not in [1, {max}]"
            );
        }
        if let Some(t) = self.time_s {
            anyhow::ensure!(
                t.is_finite() && t > 0.0,
                "--budget-s {t} is not a positive number of seconds"
            );
        }
        let clock = |t: f64| (format!("wall clock {t} s"), PlannerParams::wall_clock(t));
        let count = |n: usize| {
            (
                format!("{n} iterations"),
                PlannerParams {
                    planning_iterations: Some(n),
                    ..PlannerParams::default()
                },
            )
        };
        let default_n = defaults
            .planning_iterations
            .expect("the default planner counts");
        Ok(match (self.compare, self.time_s, self.iterations) {
            (true, t, n) => vec![clock(t.unwrap_or(1.0)), count(n.unwrap_or(default_n))],
            (false, None, n) => vec![count(n.unwrap_or(default_n))],
            (false, Some(t), None) => vec![clock(t)],
            (false, Some(t), Some(n)) => {
                let (_, mut p) = count(n);
                p.time_budget_s = Some(t);
                vec![(format!("{n} iterations and wall clock {t} s"), p)]
            }
        })
    }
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
            plans: e.plans,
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
    budgets: Budgets,
    verbose: bool,
) -> Result<()> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&params.perturb_probability),
        "--perturb {} is not in [0, 1]",
        params.perturb_probability
    );
    let planners = budgets.planners()?;
    let names: Vec<&str> = planners.iter().map(|(n, _)| n.as_str()).collect();
    println!(
        "Expert planner, {} scenes per row from seed {seed}, objects {:?}/{:?}, budget per plan: {}, {} envs in parallel, perturbation chance {} per step",
        scenes,
        cfg.env.object_set,
        cfg.env.split,
        names.join(" against "),
        cfg.num_envs,
        params.perturb_probability
    );
    if budgets.compare {
        println!(
            "\n| obstacles | planner | scenes | plan found | success | collision | same end | plans | plan s (median) | plan s (p99) | plan s (max) | CHOMP iterations (p99) | CHOMP iterations (max) |"
        );
        println!("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    } else {
        println!(
            "\n| obstacles | scenes | success | collision | no plan | other ends | plan s (mean) | plan s (p95) | steps (mean) |"
        );
        println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    }
    for &n in counts {
        let mut row_cfg = cfg.clone();
        row_cfg.env.min_obstacles = n;
        row_cfg.env.max_obstacles = n;
        let seeds: Vec<u64> = (0..scenes as u64)
            .map(|k| seed + 1000 * n as u64 + k)
            .collect();
        let mut first: Option<Vec<Outcome>> = None;
        for (name, planner) in &planners {
            let started = Instant::now();
            let rollout = RolloutParams {
                planner: planner.clone(),
                ..params.clone()
            };
            let out = run_scenes(&row_cfg, &seeds, &rollout)?;
            if budgets.compare {
                compare_row(n, name, &out, first.as_deref());
            } else {
                table_row(n, &out);
            }
            report(n, name, &out, started, verbose);
            first.get_or_insert(out);
        }
    }
    Ok(())
}

/// The fraction of outcomes `f` holds for.
fn share(out: &[Outcome], f: impl Fn(&Outcome) -> bool) -> f64 {
    out.iter().filter(|o| f(o)).count() as f64 / out.len().max(1) as f64
}

/// The value at quantile `q` of sorted `values` (0 when empty).
fn quantile<T: Copy + Default>(sorted: &[T], q: f64) -> T {
    sorted
        .get(((sorted.len() as f64 * q) as usize).min(sorted.len().saturating_sub(1)))
        .copied()
        .unwrap_or_default()
}

/// The expert's table row for `n` obstacles.
fn table_row(n: usize, out: &[Outcome]) {
    let success = share(out, |o| o.termination == Some(Termination::Success));
    let collision = share(out, |o| o.termination == Some(Termination::Collision));
    let no_plan = share(out, |o| o.failure.is_some());
    let other = 1.0 - success - collision - no_plan;
    let mut times: Vec<f64> = out
        .iter()
        .filter(|o| o.failure.is_none())
        .map(|o| o.plan_s)
        .collect();
    times.sort_by(f64::total_cmp);
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    let p95 = quantile(&times, 0.95);
    let steps = out.iter().map(|o| o.steps as f64).sum::<f64>() / out.len().max(1) as f64;
    println!(
        "| {n} | {} | {success:.3} | {collision:.3} | {no_plan:.3} | {other:.3} | {mean:.3} | {p95:.3} | {steps:.1} |",
        out.len()
    );
}

/// A planner's comparison row for `n` obstacles: per plan (first plans and replans), the
/// wall-clock time and the CHOMP iterations; `same end` against the first planner's row.
fn compare_row(n: usize, name: &str, out: &[Outcome], first: Option<&[Outcome]>) {
    let found = share(out, |o| o.failure.is_none());
    let success = share(out, |o| o.termination == Some(Termination::Success));
    let collision = share(out, |o| o.termination == Some(Termination::Collision));
    let same = first.map_or("-".to_string(), |f| {
        let same = f
            .iter()
            .zip(out)
            .filter(|(a, b)| {
                a.termination == b.termination && a.failure.is_some() == b.failure.is_some()
            })
            .count();
        format!("{:.3}", same as f64 / out.len().max(1) as f64)
    });
    let plans: Vec<PlanCost> = out.iter().flat_map(|o| o.plans.iter().copied()).collect();
    let mut times: Vec<f64> = plans.iter().map(|p| p.time_s).collect();
    times.sort_by(f64::total_cmp);
    let mut iterations: Vec<usize> = plans.iter().map(|p| p.chomp_iterations).collect();
    iterations.sort_unstable();
    println!(
        "| {n} | {name} | {} | {found:.3} | {success:.3} | {collision:.3} | {same} | {} | {:.3} | {:.3} | {:.3} | {} | {} |",
        out.len(),
        plans.len(),
        quantile(&times, 0.5),
        quantile(&times, 0.99),
        times.last().copied().unwrap_or(0.0),
        quantile(&iterations, 0.99),
        iterations.last().copied().unwrap_or(0),
    );
}

/// Ends by reason on stderr (with `verbose`, one line per scene).
fn report(n: usize, name: &str, out: &[Outcome], started: Instant, verbose: bool) {
    let mut reasons: std::collections::BTreeMap<String, usize> = Default::default();
    for o in out {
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
        "obstacles {n}, {name}: {reasons:?}, {replans} replans, in {:.1} s",
        started.elapsed().as_secs_f64()
    );
}
