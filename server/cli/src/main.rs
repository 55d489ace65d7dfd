//! `hcg-server`: the command line of HCG's server. `serve` (the gRPC service), `demo` (seeded
//! scripted episodes), `snapshot` (pictures of one scene) and `bench` (cost tables).

mod bench;
mod demo;
mod expert_eval;
mod images;
mod plan_drawing;
mod serve;
mod service;
mod snapshot;
mod throughput;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use hcg_core::EnvConfig;
use hcg_core::objects::{ObjectSet, Split};
use hcg_core::pool::PoolConfig;

#[derive(Parser)]
#[command(
    name = "hcg-server",
    version,
    about = "Panda clutter-grasping simulation server (MuJoCo + OSMesa)"
)]
struct Cli {
    /// JSON file with an EnvConfig (fields not given keep their defaults).
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Object set: procedural or household.
    #[arg(long, global = true, value_parser = parse_set)]
    objects: Option<ObjectSet>,
    /// Split of the object set: train, test or all.
    #[arg(long, global = true, value_parser = parse_split)]
    split: Option<Split>,
    /// Obstacle count range, e.g. 3-7 or 5.
    #[arg(long, global = true)]
    obstacles: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the gRPC API (hcg.v1) on a loopback address; the embedded default config needs no files.
    Serve(serve::ServeFlags),
    /// Run seeded episodes with the scripted grasp policy; write pictures and print a summary.
    Demo {
        #[arg(long, default_value_t = 8)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 4)]
        envs: usize,
        /// Worker threads (0: one per core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
    },
    /// Write rgb.png, depth.png, labels.png, overview.png, cloud.ply and scene.json of one scene
    /// (with --plan also plan_rgb.png and plan_overview.png).
    Snapshot {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Scripted steps toward the target before the pictures are taken.
        #[arg(long, default_value_t = 0)]
        steps: u32,
        /// Also plan with the expert and draw the plan (plan_rgb.png, plan_overview.png).
        #[arg(long)]
        plan: bool,
    },
    /// Env steps per second of one pool stepped in-process with a fixed action pattern (the
    /// baseline of benchmarks/service_throughput.py).
    Throughput {
        #[arg(long, default_value_t = 8)]
        envs: usize,
        /// Untimed pool steps after the reset.
        #[arg(long, default_value_t = 5)]
        warmup: usize,
        /// Timed pool steps after those.
        #[arg(long, default_value_t = 30)]
        steps: usize,
        /// Worker threads (0: one per core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object instead of a sentence.
        #[arg(long)]
        json: bool,
    },
    /// The expert planner's success / collision / planning-time table over seeded scenes,
    /// one row per obstacle count.
    Expert {
        #[arg(long, default_value_t = 20)]
        scenes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Obstacle counts, one row each, e.g. 0,3,5,7.
        #[arg(long, default_value = "0,3,5,7", value_delimiter = ',')]
        counts: Vec<usize>,
        /// Envs planned and stepped in parallel.
        #[arg(long, default_value_t = 2)]
        envs: usize,
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Wall-clock budget of one plan, seconds (alone: the wall-clock planner; with
        /// --planning-iterations, both bound the plan). Default: neither, the count.
        #[arg(long)]
        budget_s: Option<f64>,
        /// CHOMP iterations one plan may spend, summed over its goals (default: the server's
        /// default budget, the iteration-bounded planner).
        #[arg(long)]
        planning_iterations: Option<usize>,
        /// Play every row with the wall-clock planner (--budget-s, default 1 s) and with the
        /// iteration-bounded one (--planning-iterations, default the default) on the same
        /// scenes, and print them side by side: plan found, success, plan time per plan.
        #[arg(long)]
        compare: bool,
        /// DART perturbation chance per step (0: the expert alone); perturbed steps replan.
        #[arg(long, default_value_t = 0.0)]
        perturb: f64,
        /// One line per scene on stderr: its seed, end, steps and lift.
        #[arg(long)]
        verbose: bool,
    },
    /// Print the cost of physics, IK, grasps, rendering, clouds and whole steps, and pool scaling.
    Bench {
        #[arg(long, default_value_t = 4)]
        envs: usize,
        /// Timed pool steps per run (after 5 untimed warm-up steps).
        #[arg(long, default_value_t = 60)]
        steps: usize,
        /// Thread counts to compare, e.g. 1,2.
        #[arg(long, default_value = "1,2", value_delimiter = ',')]
        threads: Vec<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Draw every pixel of each frame, as a pool that streams depth or labels images does
        /// (by default the frames only feed the cloud, as for every other pool).
        #[arg(long)]
        full_frames: bool,
        /// Also step asynchronously: every env in flight, handed back this many at a time
        /// (1..=envs), beside the synchronous loop, both with resets inside the wall time.
        #[arg(long)]
        async_batch: Option<usize>,
    },
}

fn parse_set(s: &str) -> Result<ObjectSet, String> {
    match s {
        "procedural" => Ok(ObjectSet::Procedural),
        "household" => Ok(ObjectSet::Household),
        _ => Err(format!("unknown object set {s:?} (procedural, household)")),
    }
}

fn parse_split(s: &str) -> Result<Split, String> {
    match s {
        "train" => Ok(Split::Train),
        "test" => Ok(Split::Test),
        "all" => Ok(Split::All),
        "validation" => Ok(Split::Validation),
        "fit" => Ok(Split::Fit),
        _ => Err(format!(
            "unknown split {s:?} (train, test, all, validation, fit)"
        )),
    }
}

/// Defaults, then the config file, then flags.
fn env_config(cli: &Cli) -> Result<EnvConfig> {
    let mut cfg = match &cli.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
        }
        None => EnvConfig::default(),
    };
    if let Some(set) = cli.objects {
        cfg.object_set = set;
    }
    if let Some(split) = cli.split {
        cfg.split = split;
    }
    if let Some(range) = &cli.obstacles {
        let (lo, hi) = match range.split_once('-') {
            Some((a, b)) => (a.trim().parse()?, b.trim().parse()?),
            None => {
                let n = range.trim().parse()?;
                (n, n)
            }
        };
        cfg.min_obstacles = lo;
        cfg.max_obstacles = hi;
    }
    cfg.validate()?;
    Ok(cfg)
}

fn main() -> Result<()> {
    // SAFETY: first thing in main, before any thread (tokio, rayon, log drains) is spawned.
    unsafe { hcg_core::render::prefer_rasterizing_in_place() };
    let cli = Cli::parse();
    let env = env_config(&cli)?;
    match cli.command {
        Command::Serve(flags) => serve::run(env, flags.check()?),
        Command::Demo {
            episodes,
            seed,
            envs,
            threads,
            ref out,
        } => demo::run(
            PoolConfig {
                num_envs: envs,
                threads,
                seed,
                auto_reset: false,
                env,
            },
            episodes,
            out,
        ),
        Command::Snapshot {
            seed,
            ref out,
            steps,
            plan,
        } => snapshot::run(env, seed, steps, plan, out),
        Command::Throughput {
            envs,
            warmup,
            steps,
            threads,
            seed,
            json,
        } => throughput::run(
            PoolConfig {
                num_envs: envs,
                threads,
                seed,
                auto_reset: true,
                env,
            },
            warmup,
            steps,
            json,
        ),
        Command::Expert {
            scenes,
            seed,
            ref counts,
            envs,
            threads,
            budget_s,
            planning_iterations,
            compare,
            perturb,
            verbose,
        } => expert_eval::run(
            PoolConfig {
                num_envs: envs,
                threads,
                seed,
                auto_reset: false,
                env,
            },
            scenes,
            seed,
            counts,
            hcg_core::expert::rollout::RolloutParams {
                perturb_probability: perturb,
                ..Default::default()
            },
            expert_eval::Budgets {
                time_s: budget_s,
                iterations: planning_iterations,
                compare,
            },
            verbose,
        ),
        Command::Bench {
            envs,
            steps,
            ref threads,
            seed,
            full_frames,
            async_batch,
        } => {
            let cfg = PoolConfig {
                num_envs: envs,
                threads: 1,
                seed,
                auto_reset: false,
                env: EnvConfig { full_frames, ..env },
            };
            match async_batch {
                Some(batch) => bench::run_async(cfg, threads, steps, batch),
                None => bench::run(cfg, threads, steps),
            }
        }
    }
}
