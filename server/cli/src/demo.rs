//! `hcg-server demo`: the main job on the embedded default. Runs seeded episodes with the
//! scripted top-down policy on a pool of envs, writes a picture per episode, prints a summary.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use hcg_core::pool::{EnvPool, PoolConfig};
use hcg_core::scripted::TopDownGrasp;

use crate::images::write_png_rgb;

pub fn run(mut cfg: PoolConfig, episodes: usize, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    cfg.auto_reset = false;
    cfg.env.visual_meshes = true;
    let size = cfg.env.image_size;
    let started = Instant::now();
    let mut pool = EnvPool::new(cfg.clone(), &hcg_core::deps_dir())?;
    println!(
        "pool of {} envs on {} threads, seed {}",
        pool.len(),
        pool.num_threads(),
        cfg.seed
    );
    println!(
        "{:>7} {:>20} {:>9} {:>14} {:>5} {:>13} {:>6} {:>8}",
        "episode", "scene seed", "obstacles", "target", "steps", "termination", "reward", "lifted"
    );
    let mut counts: BTreeMap<&'static str, usize> = BTreeMap::new();
    let mut done_episodes = 0;
    let mut total_steps = 0u64;
    let mut rgb = Vec::new();
    while done_episodes < episodes {
        pool.reset(&[], None)?;
        let n = pool.len().min(episodes - done_episodes);
        let mut policies: Vec<TopDownGrasp> =
            (0..pool.len()).map(|_| TopDownGrasp::new(0)).collect();
        let mut finished = vec![false; pool.len()];
        for i in 0..n {
            let env = pool.env_mut(i).expect("env");
            env.render_overview(&mut rgb)?;
            write_png_rgb(
                &out.join(format!("episode{:03}_start.png", done_episodes + i)),
                size,
                &rgb,
            )?;
        }
        while !finished.iter().take(n).all(|f| *f) {
            let mut actions = vec![[0.0f32; 6]; pool.len()];
            let mut grasp = vec![false; pool.len()];
            for i in 0..pool.len() {
                if !finished[i] {
                    (actions[i], grasp[i]) = policies[i].act(pool.env(i).expect("env"));
                }
            }
            // Finished envs wait for the others; only the live ones are stepped (in parallel).
            let batch = step_live(&mut pool, &actions, &grasp, &finished)?;
            total_steps += batch.iter().filter(|x| x.is_some()).count() as u64;
            for (i, info) in batch.into_iter().enumerate() {
                let Some(info) = info else { continue };
                if info.done && !finished[i] {
                    finished[i] = true;
                    if i < n {
                        let env = pool.env_mut(i).expect("env");
                        env.render_overview(&mut rgb)?;
                        write_png_rgb(
                            &out.join(format!("episode{:03}_end.png", done_episodes + i)),
                            size,
                            &rgb,
                        )?;
                        let objects = env.objects();
                        let why = info.termination.map(|t| t.as_str()).unwrap_or("-");
                        *counts.entry(why).or_default() += 1;
                        println!(
                            "{:>7} {:>20} {:>9} {:>14} {:>5} {:>13} {:>6} {:>8.3}",
                            done_episodes + i,
                            info.scene_seed,
                            objects.len() - 1,
                            objects[0].name,
                            info.step,
                            why,
                            info.reward,
                            info.lifted_m
                        );
                    }
                }
            }
        }
        done_episodes += n;
    }
    let secs = started.elapsed().as_secs_f64();
    let summary: Vec<String> = counts.iter().map(|(k, v)| format!("{k} {v}")).collect();
    println!(
        "\n{episodes} episodes, {total_steps} env steps in {secs:.1} s: {}",
        summary.join(", ")
    );
    println!(
        "success rate {:.2}; pictures in {}",
        *counts.get("success").unwrap_or(&0) as f64 / episodes as f64,
        out.display()
    );
    Ok(())
}

/// Steps the envs that are still running, in parallel on the pool's threads.
fn step_live(
    pool: &mut EnvPool,
    actions: &[[f32; 6]],
    grasp: &[bool],
    finished: &[bool],
) -> Result<Vec<Option<hcg_core::StepInfo>>> {
    let mut out = Vec::with_capacity(pool.len());
    let live: Vec<usize> = (0..pool.len()).filter(|&i| !finished[i]).collect();
    let infos = pool.step_some(&live, actions, grasp)?;
    let mut k = 0;
    for &done in finished.iter().take(pool.len()) {
        if done {
            out.push(None);
        } else {
            out.push(Some(infos[k]));
            k += 1;
        }
    }
    Ok(out)
}
