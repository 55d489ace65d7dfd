//! `hcg-server bench`: what one env step costs, part by part, and how a pool scales with
//! threads; with `--async-batch B`, how it scales stepped synchronously and asynchronously
//! (`AsyncPool`: every env in flight, handed back B at a time). Every number comes from real
//! episodes driven by the scripted policy.

use std::time::Instant;

use anyhow::Result;
use hcg_core::AsyncPool;
use hcg_core::env::StepTimings;
use hcg_core::grouping::{GroupScratch, GroupingSpec, group_cloud};
use hcg_core::pool::{EnvPool, PoolConfig};
use hcg_core::scripted::TopDownGrasp;

/// Pool steps taken before timing starts: llvmpipe compiles its shaders on a context's first
/// frames (each render slot its own), which would otherwise weigh on the first row.
const WARMUP_STEPS: usize = 5;

struct Run {
    threads: usize,
    env_steps: u64,
    wall_s: f64,
    resets: u64,
    reset_s: f64,
    timings: StepTimings,
    /// Cloud-only frames in the timed steps, and those drawn whole after a depth tie.
    cloud_only: (u64, u64),
    /// With the config's `grouping`: one env's grouping alone, ms (`grouping_ms`).
    grouping_ms: Option<f64>,
}

fn run_pool(cfg: &PoolConfig, threads: usize, steps: usize) -> Result<Run> {
    let cfg = PoolConfig {
        threads,
        auto_reset: false,
        ..cfg.clone()
    };
    let mut pool = EnvPool::new(cfg, &hcg_core::deps_dir())?;
    pool.reset(&[], None)?;
    let mut policies: Vec<TopDownGrasp> = (0..pool.len()).map(|_| TopDownGrasp::new(0)).collect();
    let (mut wall_s, mut reset_s) = (0.0, 0.0);
    let (mut env_steps, mut resets) = (0u64, 0u64);
    let mut untimed_frames = (0, 0);
    for step in 0..WARMUP_STEPS + steps {
        let timed = step >= WARMUP_STEPS;
        if step == WARMUP_STEPS {
            // The step timings restart here; the cloud-only counts live in the renderers.
            for i in 0..pool.len() {
                pool.env_mut(i).expect("env").timings = StepTimings::default();
            }
            untimed_frames = cloud_only_frames(&pool);
        }
        let mut actions = vec![[0.0f32; 6]; pool.len()];
        let mut grasp = vec![false; pool.len()];
        for i in 0..pool.len() {
            (actions[i], grasp[i]) = policies[i].act(pool.env(i).expect("env"));
        }
        let t = Instant::now();
        pool.step(&actions, Some(&grasp))?;
        if timed {
            wall_s += t.elapsed().as_secs_f64();
            env_steps += pool.len() as u64;
        }
        let done: Vec<usize> = (0..pool.len())
            .filter(|&i| pool.env(i).is_some_and(|e| e.is_done()))
            .collect();
        if !done.is_empty() {
            let t = Instant::now();
            pool.reset(&done, None)?;
            if timed {
                reset_s += t.elapsed().as_secs_f64();
                resets += done.len() as u64;
            }
            for i in done {
                policies[i] = TopDownGrasp::new(0);
            }
        }
    }
    let timings = pool_timings(&pool);
    let frames = cloud_only_frames(&pool);
    let grouping_ms = pool
        .config()
        .env
        .grouping
        .as_ref()
        .map(|g| grouping_ms(&pool, g));
    Ok(Run {
        grouping_ms,
        cloud_only: (frames.0 - untimed_frames.0, frames.1 - untimed_frames.1),
        threads: pool.num_threads(),
        env_steps,
        wall_s,
        resets,
        reset_s,
        timings,
    })
}

/// Milliseconds of one env's grouping alone (what the pool's step adds per env, on one
/// thread): the median over passes of grouping every env's last cloud again.
fn grouping_ms(pool: &EnvPool, spec: &GroupingSpec) -> f64 {
    const PASSES: usize = 21;
    let mut scratch = GroupScratch::default();
    let mut out = vec![0u16; spec.indices_per_env()];
    let mut times: Vec<f64> = (0..PASSES)
        .map(|_| {
            let t = Instant::now();
            for i in 0..pool.len() {
                group_cloud(spec, pool.batch.points_of(i), &mut scratch, &mut out);
            }
            t.elapsed().as_secs_f64() / pool.len() as f64
        })
        .collect();
    times.sort_by(f64::total_cmp);
    1e3 * times[PASSES / 2]
}

/// Cloud-only frames so far, and those drawn whole after a tie, summed over the pool's envs.
fn cloud_only_frames(pool: &EnvPool) -> (u64, u64) {
    (0..pool.len())
        .map(|i| pool.env(i).expect("env").cloud_only_counts())
        .fold((0, 0), |(f, w), c| (f + c.frames, w + c.drawn_whole))
}

/// The pool's step timings so far, summed over its envs.
fn pool_timings(pool: &EnvPool) -> StepTimings {
    let mut sum = StepTimings::default();
    for i in 0..pool.len() {
        let t = pool.env(i).expect("env").timings;
        sum.steps += t.steps;
        sum.ik_s += t.ik_s;
        sum.physics_s += t.physics_s;
        sum.grasp_s += t.grasp_s;
        sum.render_s += t.render_s;
        sum.cloud_s += t.cloud_s;
        sum.total_s += t.total_s;
        sum.resets += t.resets;
        sum.reset_s += t.reset_s;
    }
    sum
}

/// One run of an agent's loop over an auto-resetting pool, resets inside the wall time.
struct LoopRun {
    threads: usize,
    env_steps: u64,
    resets: u64,
    wall_s: f64,
    /// Seconds inside env steps and resets, all threads together.
    work_s: f64,
}

/// A fresh auto-resetting pool after `WARMUP_STEPS` untimed synchronous steps, its timings
/// cleared, with one scripted policy per env.
fn warm_pool(cfg: &PoolConfig, threads: usize) -> Result<(EnvPool, Vec<TopDownGrasp>)> {
    let cfg = PoolConfig {
        threads,
        auto_reset: true,
        ..cfg.clone()
    };
    let mut pool = EnvPool::new(cfg, &hcg_core::deps_dir())?;
    let mut policies: Vec<TopDownGrasp> = (0..pool.len()).map(|_| TopDownGrasp::new(0)).collect();
    for _ in 0..WARMUP_STEPS {
        let ids: Vec<usize> = (0..pool.len()).collect();
        let (actions, grasp) = act_all(&pool, &mut policies, &ids);
        pool.step(&actions, Some(&grasp))?;
    }
    for i in 0..pool.len() {
        pool.env_mut(i).expect("env").timings = StepTimings::default();
    }
    Ok((pool, policies))
}

/// The scripted actions of envs `ids` (an env whose episode ended gets a fresh policy; its
/// action is ignored, the step resets it).
fn act_all(
    envs: &EnvPool,
    policies: &mut [TopDownGrasp],
    ids: &[usize],
) -> (Vec<[f32; 6]>, Vec<bool>) {
    ids.iter()
        .map(|&i| act_one(envs.env(i).expect("env"), &mut policies[i]))
        .unzip()
}

fn act_one(env: &hcg_core::Env, policy: &mut TopDownGrasp) -> ([f32; 6], bool) {
    if env.is_done() {
        *policy = TopDownGrasp::new(0);
    }
    policy.act(env)
}

fn loop_run(pool: &EnvPool, threads: usize, wall_s: f64) -> LoopRun {
    let t = pool_timings(pool);
    LoopRun {
        threads,
        env_steps: t.steps,
        resets: t.resets,
        wall_s,
        work_s: t.total_s + t.reset_s,
    }
}

/// Whole-pool steps until `steps` pool steps' worth of env steps are done.
fn run_sync_loop(cfg: &PoolConfig, threads: usize, steps: usize) -> Result<LoopRun> {
    let (mut pool, mut policies) = warm_pool(cfg, threads)?;
    let ids: Vec<usize> = (0..pool.len()).collect();
    let t = Instant::now();
    for _ in 0..steps {
        let (actions, grasp) = act_all(&pool, &mut policies, &ids);
        pool.step(&actions, Some(&grasp))?;
    }
    let wall_s = t.elapsed().as_secs_f64();
    let n = pool.num_threads();
    Ok(loop_run(&pool, n, wall_s))
}

/// Every env in flight, received `batch` at a time and sent again at once, until as many env
/// operations (steps and resets) as `steps` whole-pool steps hold have come back. Each op's
/// work is read from its env's timings when it comes back.
fn run_async_loop(cfg: &PoolConfig, threads: usize, steps: usize, batch: usize) -> Result<LoopRun> {
    let (pool, mut policies) = warm_pool(cfg, threads)?;
    let n = pool.len();
    let num_threads = pool.num_threads();
    let mut pool = AsyncPool::new(pool, batch)?;
    let work_of = |env: &hcg_core::Env| env.timings.total_s + env.timings.reset_s;
    let mut run = LoopRun {
        threads: num_threads,
        env_steps: 0,
        resets: 0,
        wall_s: 0.0,
        work_s: 0.0,
    };
    let mut last_work = vec![0.0; n];
    let mut ids: Vec<usize> = (0..n).collect();
    let t = Instant::now();
    while run.env_steps + run.resets < (steps * n) as u64 {
        let (actions, grasp): (Vec<_>, Vec<_>) = ids
            .iter()
            .map(|&i| act_one(pool.env(i).expect("home"), &mut policies[i]))
            .unzip();
        pool.send(&ids, &actions, Some(&grasp))?;
        ids = pool.recv()?.to_vec();
        for &i in &ids {
            // An env's timings grow by exactly the op it came back from.
            let work = work_of(pool.env(i).expect("received"));
            run.work_s += work - std::mem::replace(&mut last_work[i], work);
            match pool.batch().was_reset[i] {
                true => run.resets += 1,
                false => run.env_steps += 1,
            }
        }
    }
    run.wall_s = t.elapsed().as_secs_f64();
    // The envs still out are not counted; the drop waits for them.
    Ok(run)
}

/// Prints the synchronous and asynchronous loops' throughput side by side, per thread count.
pub fn run_async(
    cfg: PoolConfig,
    thread_counts: &[usize],
    steps: usize,
    batch: usize,
) -> Result<()> {
    println!(
        "HCG simulation core benchmark, asynchronous: {} envs, {} pool steps' worth of env steps each run, {} points, {}x{} camera; async hands back {batch} envs at a time",
        cfg.num_envs, steps, cfg.env.num_points, cfg.env.image_size, cfg.env.image_size,
    );
    let mut sync = Vec::new();
    let mut asynchronous = Vec::new();
    for &t in thread_counts {
        sync.push(run_sync_loop(&cfg, t, steps)?);
        asynchronous.push(run_async_loop(&cfg, t, steps, batch)?);
    }
    println!(
        "\nPool throughput with auto-reset, as an agent's loop runs it (env steps per second of wall"
    );
    println!(
        "time, resets inside it; busy: the share of the threads' wall time inside env steps and"
    );
    println!("resets; speed-up over the first row of the same mode):");
    println!("| mode | threads | env steps | resets | wall s | steps/s | speed-up | busy |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for (mode, runs) in [
        ("sync".to_string(), &sync),
        (format!("async, batch {batch}"), &asynchronous),
    ] {
        let base = runs
            .first()
            .map(|r| r.env_steps as f64 / r.wall_s)
            .unwrap_or(1.0);
        for r in runs {
            let sps = r.env_steps as f64 / r.wall_s;
            println!(
                "| {mode} | {} | {} | {} | {:.2} | {:.0} | {:.2}x | {:.0}% |",
                r.threads,
                r.env_steps,
                r.resets,
                r.wall_s,
                sps,
                sps / base,
                100.0 * r.work_s / (r.threads as f64 * r.wall_s)
            );
        }
    }
    Ok(())
}

pub fn run(cfg: PoolConfig, thread_counts: &[usize], steps: usize) -> Result<()> {
    println!(
        "HCG simulation core benchmark: {} envs, {} pool steps each run, {} points, {}x{} camera, dt {} s x {} substeps",
        cfg.num_envs,
        steps,
        cfg.env.num_points,
        cfg.env.image_size,
        cfg.env.image_size,
        cfg.env.timestep_s,
        cfg.env.substeps()
    );
    if let Some(g) = &cfg.env.grouping {
        let levels: Vec<String> = g
            .levels
            .iter()
            .map(|l| {
                format!(
                    "{} centres, {} m, {} neighbours",
                    l.npoint, l.radius_m, l.nsample
                )
            })
            .collect();
        println!(
            "PointNet++ grouping computed with every step (the config's `grouping`): {}; {} indices per env",
            levels.join(" / "),
            g.indices_per_env()
        );
    }
    let runs: Vec<Run> = thread_counts
        .iter()
        .map(|&t| run_pool(&cfg, t, steps))
        .collect::<Result<_>>()?;
    println!(
        "\nPer env step, one core's work (ms, mean over all steps of the run; physics and IK are"
    );
    println!(
        "the arm's control step, grasp an episode's close and lift spread over its steps, other"
    );
    println!("the rest of the step: the trigger's check, bookkeeping):");
    println!(
        "| threads | physics | IK | grasp | render | cloud | other | whole step | reset (per episode) |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in &runs {
        let n = r.timings.steps.max(1) as f64;
        let t = &r.timings;
        let other = t.total_s - t.physics_s - t.ik_s - t.grasp_s - t.render_s - t.cloud_s;
        // Resets inside the timed steps only (none in a very short run).
        let reset = match r.resets {
            0 => "-".to_string(),
            k => format!("{:.1}", 1e3 * r.reset_s / k as f64 * r.threads as f64),
        };
        println!(
            "| {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {} |",
            r.threads,
            1e3 * t.physics_s / n,
            1e3 * t.ik_s / n,
            1e3 * t.grasp_s / n,
            1e3 * t.render_s / n,
            1e3 * t.cloud_s / n,
            1e3 * other / n,
            1e3 * t.total_s / n,
            reset,
        );
    }
    if let Some(ms) = runs.iter().find_map(|r| r.grouping_ms) {
        println!(
            "\nGrouping alone: {ms:.3} ms per env (one thread, each env's last cloud grouped again, median of 21 passes)"
        );
    }
    let (frames, whole) = runs
        .iter()
        .fold((0, 0), |(f, w), r| (f + r.cloud_only.0, w + r.cloud_only.1));
    if frames > 0 {
        println!(
            "\nCloud-only frames (no table or floor) drawn whole again after a depth tie: {whole} of {frames} ({:.1}%)",
            100.0 * whole as f64 / frames as f64
        );
    }
    println!(
        "\nPool throughput (env steps per second of stepping wall time; resets excluded; busy: the"
    );
    println!(
        "share of the threads' wall time inside env steps, the rest is waiting for a pool step's"
    );
    println!("slowest env, most often one that grasps):");
    println!("| threads | env steps | wall s | steps/s | speed-up | busy |");
    println!("|---:|---:|---:|---:|---:|---:|");
    let base = runs
        .first()
        .map(|r| r.env_steps as f64 / r.wall_s)
        .unwrap_or(1.0);
    for r in &runs {
        let sps = r.env_steps as f64 / r.wall_s;
        let busy = r.timings.total_s / (r.threads as f64 * r.wall_s);
        println!(
            "| {} | {} | {:.2} | {:.0} | {:.2}x | {:.0}% |",
            r.threads,
            r.env_steps,
            r.wall_s,
            sps,
            sps / base,
            100.0 * busy
        );
    }
    Ok(())
}
