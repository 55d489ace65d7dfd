//! `hcg-server throughput`: env steps per second of a pool stepped in-process, with a fixed
//! action pattern. `benchmarks/service_throughput.py` runs the same pattern through gRPC, so the
//! service's overhead is a ratio measured side by side.

use std::time::Instant;

use anyhow::Result;
use hcg_core::pool::{EnvPool, PoolConfig};

/// The benchmark's action for env `env` at step `t`: small moves around a square with a yaw
/// wiggle, so arms move every step and episodes do not end early. Every value is exact in f32.
/// Keep in step with `pattern_actions` in benchmarks/service_throughput.py.
pub fn pattern_action(t: usize, env: usize) -> [f32; 6] {
    let s = 0.015625; // 2^-6 m
    let r = 0.0625; // 2^-4 rad
    match (t + env) % 4 {
        0 => [s, 0.0, 0.0, 0.0, 0.0, r],
        1 => [0.0, s, 0.0, 0.0, 0.0, -r],
        2 => [-s, 0.0, 0.0, 0.0, 0.0, r],
        _ => [0.0, -s, 0.0, 0.0, 0.0, -r],
    }
}

/// Resets, takes `warmup` untimed steps (first frames of a new GL context are slow), then times
/// `steps` more.
pub fn run(cfg: PoolConfig, warmup: usize, steps: usize, json: bool) -> Result<()> {
    let mut pool = EnvPool::new(cfg, &hcg_core::deps_dir())?;
    let t_reset = Instant::now();
    pool.reset(&[], None)?;
    let reset_s = t_reset.elapsed().as_secs_f64();
    let mut started = Instant::now();
    for t in 0..warmup + steps {
        if t == warmup {
            started = Instant::now();
        }
        let actions: Vec<[f32; 6]> = (0..pool.len()).map(|i| pattern_action(t, i)).collect();
        pool.step(&actions, None)?;
    }
    let wall_s = started.elapsed().as_secs_f64();
    let env_steps = steps * pool.len();
    if json {
        println!(
            "{{\"envs\": {}, \"threads\": {}, \"steps\": {steps}, \"wall_s\": {wall_s}, \"reset_s\": {reset_s}, \"env_steps_per_s\": {}}}",
            pool.len(),
            pool.num_threads(),
            env_steps as f64 / wall_s
        );
    } else {
        println!(
            "{} envs on {} threads: {steps} pool steps in {wall_s:.2} s = {:.1} env steps/s (reset {reset_s:.2} s)",
            pool.len(),
            pool.num_threads(),
            env_steps as f64 / wall_s
        );
    }
    Ok(())
}
