"""The evaluation protocol: a fixed, seeded set of test scenes (held-out objects by default),
``runs`` scene sets per obstacle count, every row on exactly the same scenes. Writes
``results.json``, ``results.md`` (overall table, success by obstacle count, network time),
``episodes.jsonl`` (one line per episode: a rerun skips what is there), ``eval_bars.png`` and
``latent_plans.png``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

import hcg
from hcg.train.agent import MODE_NAMES, MODES, Agent, imagine_latent_plans
from hcg.train.config import TrainConfig
from hcg.train.networks import Networks, load_networks, seeded_networks
from hcg.train.progress import progress_bar

METRICS = ("success", "collision", "reward")


def scene_seeds(config: TrainConfig, obstacles: int, run: int) -> list[int]:
    e = config.eval
    return [e.seed + 1000 * run + 100 * obstacles + i for i in range(e.scenes_per_count)]


def eval_env(address: str, config: TrainConfig, obstacles: int):
    e, c = config.eval, config.collect
    envs = min(e.envs, e.scenes_per_count)
    return hcg.make_vec(
        address,
        envs,
        seed=e.seed,
        object_set=e.object_set,
        split=e.split,
        min_obstacles=obstacles,
        max_obstacles=obstacles,
        num_points=c.num_points,
        max_target_points=c.max_target_points,
    )


def run_episodes(env, agent: Agent, seeds: list[int]) -> list[dict]:
    """One episode per seed (at most ``env.num_envs`` seeds): each env's first episode after
    the seeded reset, acted by ``agent``."""
    b = env.num_envs
    tracked = np.arange(b) < len(seeds)
    padded = list(seeds) + [seeds[-1] + 10_000 + i for i in range(b - len(seeds))]
    obs, info = env.reset(seed=padded)
    agent.begin(np.ones(b, bool))
    active = tracked.copy()
    total = np.zeros(b)
    results: list[dict | None] = [None] * b
    horizon = int(env.pool_options.horizon)
    for _ in range(horizon + 2):
        if not active.any():
            break
        actions, grasp = agent.act(obs, info, env, active)
        obs, reward, term, trunc, info = env.step(actions, grasp=grasp)
        total[active] += reward[active]
        for i in np.flatnonzero(active & (term | trunc)):
            results[i] = {
                "seed": int(padded[i]),
                "success": float(info["success"][i]),
                "collision": float(info["collision"][i]),
                "reward": float(total[i]),
                "steps": int(info["step"][i]),
                "termination": str(info["termination_name"][i]),
            }
            active[i] = False
    if active.any():
        raise RuntimeError(f"episodes of seeds {np.asarray(padded)[active]} did not end")
    return [r for r in results if r is not None]


def evaluate(
    address: str,
    run_dir: str | Path,
    config: TrainConfig,
    device: torch.device,
    rows: list[str] | None = None,
    out_dir: str | Path | None = None,
    progress: bool = True,
) -> dict:
    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir else run_dir / "eval"
    out.mkdir(parents=True, exist_ok=True)
    rows = list(rows or config.eval.rows)
    unknown = [r for r in rows if r not in MODES]
    if unknown:
        raise ValueError(f"unknown eval rows {unknown}; choose from {list(MODES)}")
    model_config = config.model_config()
    nets, trained = load_networks(model_config, run_dir / "models.pt", device)
    untrained = seeded_networks(model_config, config.seed + 1).to(device)
    nets.eval()
    untrained.eval()
    done = read_episodes(out / "episodes.jsonl")
    e = config.eval
    jobs = [(k, r, m) for k in e.obstacle_counts for r in range(e.runs) for m in rows]
    total = len(jobs) * e.scenes_per_count
    bar = progress_bar(progress, total=total, desc="eval", unit="episode")
    with open(out / "episodes.jsonl", "a") as log:
        for k in e.obstacle_counts:
            env = eval_env(address, config, k)
            try:
                for run in range(e.runs):
                    seeds = scene_seeds(config, k, run)
                    for mode in rows:
                        todo = [s for s in seeds if (mode, s) not in done]
                        bar.update(len(seeds) - len(todo))
                        for start in range(0, len(todo), env.num_envs):
                            chunk = todo[start : start + env.num_envs]
                            agent = make_agent(mode, nets, untrained, config, env, device, run)
                            episodes = run_episodes(env, agent, chunk)
                            ms = (
                                1000 * agent.network_s / agent.network_calls
                                if agent.network_calls
                                else None
                            )
                            for ep in episodes:
                                ep.update(mode=mode, obstacles=k, run=run, network_ms=ms)
                                log.write(json.dumps(ep) + "\n")
                                done[(mode, ep["seed"])] = ep
                                bar.update(1)
                            log.flush()
                if k == e.obstacle_counts[0] and "hcg" in rows:
                    draw_latent_plans(env, nets, config, device, out, k)
            finally:
                env.close()
    bar.close()
    results = summarise(done, rows, config, trained, device)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "results.md").write_text(markdown(results))
    from hcg.train.plots import eval_bars

    eval_bars(results, out / "eval_bars.png")
    return results


def make_agent(mode, nets, untrained, config, env, device, run) -> Agent:
    networks = untrained if mode == "untrained" else nets
    return Agent(
        networks,
        "hcg" if mode == "untrained" else mode,
        config,
        env.num_envs,
        device,
        seed=config.eval.seed + run,
    )


def read_episodes(path: Path) -> dict[tuple[str, int], dict]:
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                ep = json.loads(line)
                done[(ep["mode"], ep["seed"])] = ep
    return done


def summarise(done, rows, config, trained, device) -> dict:
    """Per row: mean and std over runs of each run's rates; success and collision by obstacle
    count (mean over runs); network milliseconds per batched step."""
    e = config.eval
    out_rows = []
    for mode in rows:
        per_run = {m: [] for m in METRICS}
        by_obstacles = {}
        for k in e.obstacle_counts:
            per_k = {m: [] for m in METRICS}
            for run in range(e.runs):
                eps = [done[(mode, s)] for s in scene_seeds(config, k, run) if (mode, s) in done]
                for m in METRICS:
                    per_k[m].extend(ep[m] for ep in eps)
            by_obstacles[str(k)] = {
                f"{m}_mean": float(np.mean(v)) if v else float("nan") for m, v in per_k.items()
            }
        for run in range(e.runs):
            eps = [
                done[(mode, s)]
                for k in e.obstacle_counts
                for s in scene_seeds(config, k, run)
                if (mode, s) in done
            ]
            for m in METRICS:
                per_run[m].append(float(np.mean([ep[m] for ep in eps])) if eps else float("nan"))
        row = {"key": mode, "name": MODE_NAMES[mode], "by_obstacles": by_obstacles}
        for m, v in per_run.items():
            row[f"{m}_mean"] = float(np.mean(v))
            row[f"{m}_std"] = float(np.std(v))
        eps = [
            done[(mode, s)]
            for k in e.obstacle_counts
            for r in range(e.runs)
            for s in scene_seeds(config, k, r)
            if (mode, s) in done
        ]
        ms = [ep["network_ms"] for ep in eps if ep.get("network_ms") is not None]
        row["network_ms_per_step"] = float(np.mean(ms)) if ms else None
        row["episodes"] = len(eps)
        out_rows.append(row)
    return {
        "title": f"{e.object_set}/{e.split}, obstacles {list(e.obstacle_counts)}, "
        f"{e.scenes_per_count} scenes x {e.runs} runs per count",
        "protocol": {
            "object_set": e.object_set,
            "split": e.split,
            "obstacle_counts": list(e.obstacle_counts),
            "scenes_per_count": e.scenes_per_count,
            "runs": e.runs,
            "seed": e.seed,
            "horizon_steps": None,
        },
        "preset": config.preset,
        "device": str(device),
        "trained": trained,
        "rows": out_rows,
    }


def markdown(results: dict) -> str:
    lines = [
        f"# Evaluation: {results['title']}",
        "",
        f"Preset `{results['preset']}`, networks on `{results['device']}`. "
        "Mean ± std over runs (each run: every obstacle count, its own scene set).",
        "",
        "| policy | success | collision | reward | episodes | network ms / step |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in results["rows"]:
        ms = r["network_ms_per_step"]
        lines.append(
            f"| {r['name']} | {r['success_mean']:.3f} ± {r['success_std']:.3f} "
            f"| {r['collision_mean']:.3f} ± {r['collision_std']:.3f} "
            f"| {r['reward_mean']:.3f} ± {r['reward_std']:.3f} | {r['episodes']} "
            f"| {'-' if ms is None else f'{ms:.1f}'} |"
        )
    counts = results["protocol"]["obstacle_counts"]
    lines += [
        "",
        "Success (collision) by obstacle count:",
        "",
        "| policy | " + " | ".join(str(k) for k in counts) + " |",
        "|---|" + "---:|" * len(counts),
    ]
    for r in results["rows"]:
        cells = [
            f"{r['by_obstacles'][str(k)]['success_mean']:.2f} "
            f"({r['by_obstacles'][str(k)]['collision_mean']:.2f})"
            for k in counts
        ]
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Network ms / step: forward passes for one batched step of all envs "
        "(sampler and critic included on replanning steps), on the device above.",
    ]
    return "\n".join(lines) + "\n"


def draw_latent_plans(env, nets: Networks, config, device, out: Path, obstacles: int) -> None:
    """Sampled latent plans of the first test scene, drawn over its cloud in the world frame."""
    from hcg.train.plots import latent_plans

    obs, info = env.reset(seed=scene_seeds(config, obstacles, 0)[0])
    agent = Agent(nets, "hcg", config, env.num_envs, device, seed=config.eval.seed)
    world_from_ee = info["world_from_ee"][0]
    paths, goals, q, chosen = imagine_latent_plans(agent, obs, world_from_ee, 0)
    pts = obs["points"][0]
    xyz = pts[:, :3] @ world_from_ee[:3, :3].T + world_from_ee[:3, 3]
    cloud = np.concatenate([xyz, pts[:, 3:]], axis=1)
    latent_plans(
        cloud,
        world_from_ee,
        paths,
        goals,
        q,
        chosen,
        out / "latent_plans.png",
        title=f"scene seed {scene_seeds(config, obstacles, 0)[0]} ({obstacles} obstacles)",
    )
