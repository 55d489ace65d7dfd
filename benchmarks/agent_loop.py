"""The loop a user waits for, in one table from one run on this machine: env steps per second
acted by each evaluation row's agent (HCG with replanning, the policy given the expert's plan,
BC) at several batch sizes through a real server, beside what the server steps alone at the
same size (``hcg-server bench``); the HCG row as ``hcg eval`` runs it (the preset's
``eval.envs``, start-up included); updates per second of each training phase at the preset's
batch (Algorithm 1's policy step, BC, the single-object policy, the online critic and
classifier); and DAgger's labelled states per second.

The networks are the preset's, freshly initialised (acting costs the same trained or not; an
untrained agent's episodes run longer, which only adds steps). ``--baseline DIR`` also runs this
script against another checkout (its ``client-py`` and ``target/release/hcg-server``) in a
subprocess, one after the other on the same machine, and prints both tables side by side with
their ratios: before/after from one run.

    .venv/bin/python benchmarks/agent_loop.py --preset cpu-small --batches 8,32,64
    .venv/bin/python benchmarks/agent_loop.py --baseline ../before   # before/after
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import os
import platform
import re
import subprocess
import sys
import time
from contextlib import closing
from pathlib import Path

import network_speed  # a sibling script: this folder is on the path when run as one
import numpy as np
import torch

import hcg
from hcg import config as train_config
from hcg.agent.agent import Agent
from hcg.eval.runner import run_rows
from hcg.eval.sets import set_plan
from hcg.launcher import Server, find_binary
from hcg.models.networks import seeded_networks
from hcg.runtime import torch_threads

ROWS = ("hcg", "expert_plan", "bc")


def bench_steps_per_s(binary: str, config, envs: int, threads: int, steps: int) -> float:
    """``hcg-server bench``'s pool throughput for ``envs`` envs of the preset's scenes."""
    scene = config.scene_options()
    keys = ("num_points", "max_target_points", "grasp_trigger_points", "min_obstacles")
    fields = {k: scene[k] for k in (*keys, "max_obstacles") if scene[k] is not None}
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"agent-loop-env-{os.getpid()}.json"
    path.write_text(json.dumps(fields))
    try:
        out = subprocess.run(
            [binary, "bench", "--config", str(path), "--envs", str(envs)]
            + ["--threads", str(threads), "--steps", str(steps)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    finally:
        path.unlink(missing_ok=True)
    # The pool throughput table's row: | threads | env steps | wall s | steps/s | ...
    rows = re.findall(rf"^\| {threads} \| \d+ \| [\d.]+ \| (\d+) \|", out, re.M)
    if not rows:
        raise RuntimeError(f"no pool throughput row in hcg-server bench's output:\n{out}")
    return float(rows[-1])


def acting_options(config, k: int, plan) -> dict:
    """The evaluation pool's options, with the server's grouping where this checkout asks
    for it (``eval_env``'s; older checkouts sample in torch)."""
    scene = (k, k), plan.spec.object_set, plan.spec.split
    if "grouping" in inspect.signature(config.scene_options).parameters:
        return config.scene_options(*scene, grouping=True)
    return config.scene_options(*scene)


def groups_kwargs(groups: int) -> dict | None:
    """``run_rows``' keyword for ``groups`` env groups, {} for 1, None where this checkout's
    ``run_rows`` cannot step in groups."""
    if groups == 1:
        return {}
    return {"groups": groups} if "groups" in inspect.signature(run_rows).parameters else None


def acting_rate(
    address: str, config, row: str, envs: int, nets, episodes: int, groups: int = 1
) -> dict | None:
    """Env steps per second of ``row``'s agent on a pool of ``envs`` envs playing ``episodes``
    test scenes as the evaluation does (refilling an env as its episode ends), stepped in
    ``groups`` env groups (None where this checkout has no such loop)."""
    extra = groups_kwargs(groups)
    if extra is None:
        return None
    plan = set_plan(config, "test", [row])
    k = plan.obstacle_counts[len(plan.obstacle_counts) // 2]
    plan = dataclasses.replace(plan, scenes_per_count=episodes, runs=1)
    options = acting_options(config, k, plan)
    device = torch.device("cpu")
    steps, net_s = [], []
    with closing(hcg.make_vec(address, envs, seed=plan.seed, **options)) as env:
        started = time.perf_counter()

        def make(name: str, num_envs: int, seed: int) -> Agent:
            agent = Agent(nets, name, config, num_envs, device, seed)
            net_s.append(agent)
            return agent

        run_rows(env, plan, k, [row], make, lambda ep: steps.append(ep["steps"]), **extra)
        wall = time.perf_counter() - started
    network_s = sum(a.network_s for a in net_s)
    return {"steps_per_s": sum(steps) / wall, "network_share": network_s / wall}


def eval_like_rate(binary: str, config, episodes: int, groups: int = 1) -> float | None:
    """HCG's env steps per second as ``hcg eval`` acts it: the preset's ``eval.envs``, from
    starting the server and building the networks to the last episode's end."""
    extra = groups_kwargs(groups)
    if extra is None:
        return None
    started = time.perf_counter()
    with Server(binary=binary) as server:
        nets = seeded_networks(config.model_config(), config.seed)
        nets.eval()
        plan = set_plan(config, "test", ["hcg"])
        k = plan.obstacle_counts[len(plan.obstacle_counts) // 2]
        plan = dataclasses.replace(plan, scenes_per_count=episodes, runs=1)
        options = acting_options(config, k, plan)
        steps = []
        envs = max(1, min(config.eval.envs, episodes))
        with closing(hcg.make_vec(server.address, envs, seed=plan.seed, **options)) as env:

            def make(name: str, num_envs: int, seed: int) -> Agent:
                return Agent(nets, name, config, num_envs, torch.device("cpu"), seed)

            run_rows(env, plan, k, ["hcg"], make, lambda ep: steps.append(ep["steps"]), **extra)
    return sum(steps) / (time.perf_counter() - started)


def update_rates(config, repeats: int) -> dict[str, float]:
    """Updates per second of each training phase's step at the preset's batch sizes, on
    synthetic batches of the preset's cloud size."""
    from hcg.models.pointnet2 import pack_groups  # noqa: PLC0415
    from hcg.train.offline import bc_loss, make_optimizer, policy_loss  # noqa: PLC0415

    model = config.model_config()
    nets = seeded_networks(model, 0)
    x = network_speed.synthetic_batch(model, config.offline.batch_size)
    batch = network_speed.policy_batch(x, pack_groups(nets.policy.encoder.groups(x["points"])))
    rates = {}
    for name, modules, loss in (
        ("Alg. 1 policy step", [nets.plan_encoder, nets.policy, nets.sampler], policy_loss),
        ("BC step", [nets.bc_policy], bc_loss),
    ):
        optimizer = make_optimizer(modules, config)

        def step(loss=loss, optimizer=optimizer) -> None:
            total = loss(nets, batch, config)[0]
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            optimizer.step()

        rates[name] = 1000.0 / network_speed.timed(step, repeats)
    rates["online update (critic + classifier)"] = online_update_rate(config, nets, repeats)
    return rates


def online_update_rate(config, nets, repeats: int) -> float:
    """The online learner's updates per second (critic and classifier, ``Learner.update``) on
    a replay of synthetic episodes of the preset's cloud size, as ``train online`` feeds it."""
    import tempfile  # noqa: PLC0415

    from hcg.models.networks import save_networks  # noqa: PLC0415
    from hcg.train.online import OnlineLearning, finish_episode  # noqa: PLC0415

    rng = np.random.default_rng(0)
    p, z_dim = config.collect.num_points, config.model_config().z_dim
    with tempfile.TemporaryDirectory() as run_dir:
        save_networks(nets, Path(run_dir) / "models.pt", {})
        learning = OnlineLearning(run_dir, config, torch.device("cpu"), progress=False)
        for e in range(8):
            steps = []
            for t in range(30):
                cloud = rng.normal(0.0, 0.1, (2, p, 4)).astype(np.float32)
                cloud[..., 3] = rng.random((2, p)) < 0.7
                steps.append(
                    {
                        "points": cloud[0],
                        "joints": rng.normal(size=9).astype(np.float32),
                        "remaining": 50 - t,
                        "z": rng.normal(size=z_dim).astype(np.float32),
                        "reward": float(t == 29 and e % 2),
                        "done": float(t == 29),
                        "next_points": cloud[1],
                        "next_joints": rng.normal(size=9).astype(np.float32),
                        "next_remaining": 49 - t,
                        "switched": t >= 26,
                    }
                )
            learning.add_episode(finish_episode(steps, bool(e % 2), 0.99), bool(e % 2), False)
        learner, replay = learning.learner, learning.replay
        ms = network_speed.timed(lambda: learner.update(replay, rng), repeats)
        learning.close()
    return 1000.0 / ms


def dagger_rate(address: str, config, nets, episodes: int) -> float:
    """DAgger's labelled states per second: the policy acts, the expert plans from every state
    it visits (``run_labelled`` as a DAgger round runs it, on ``dagger.envs`` envs)."""
    from hcg.train.dagger import labeller_corridor, round_seeds, run_labelled  # noqa: PLC0415

    seeds = round_seeds(config, "clutter", 1)[:episodes]
    envs = max(1, min(config.dagger.envs, len(seeds)))
    options = config.scene_options()
    agent = Agent(nets, "hcg", config, envs, torch.device("cpu"), 0)
    labelled = 0
    with closing(hcg.make_vec(address, envs, seed=seeds[0], **options)) as env:
        started = time.perf_counter()
        for at in range(0, len(seeds), envs):
            chunk = seeds[at : at + envs]
            rng = np.random.default_rng(at)
            out = run_labelled(env, agent, chunk, 0.0, rng, labeller_corridor(config))
            labelled += sum(e["steps"] for e in out)
        wall = time.perf_counter() - started
    return labelled / wall


def measure(args) -> dict:
    config = train_config.load(args.preset)
    binary = find_binary()
    out: dict = {"host": platform.processor() or platform.machine(), "acting": {}, "bench": {}}
    batches = [int(v) for v in args.batches.split(",")]
    with torch_threads(config.threads):
        out["torch_threads"] = torch.get_num_threads()
        nets = seeded_networks(config.model_config(), config.seed)
        nets.eval()
        with Server(binary=binary) as server:
            for b in batches:
                out["bench"][str(b)] = bench_steps_per_s(binary, config, b, 2, args.bench_steps)
                episodes = max(b, args.episodes)
                for row, groups in [(row, 1) for row in ROWS] + [("hcg", 2)]:
                    key = f"{row}@{b}" if groups == 1 else f"{row} in {groups} groups@{b}"
                    out["acting"][key] = acting_rate(
                        server.address, config, row, b, nets, episodes, groups
                    )
                    print(f"  {key}: {out['acting'][key]}", file=sys.stderr)
            out["dagger"] = dagger_rate(server.address, config, nets, args.dagger_episodes)
        envs = config.eval.envs
        if str(envs) not in out["bench"]:
            out["bench"][str(envs)] = bench_steps_per_s(binary, config, envs, 2, args.bench_steps)
        out["eval_like"] = eval_like_rate(binary, config, args.episodes)
        out["eval_like_groups"] = eval_like_rate(binary, config, args.episodes, groups=2)
        out["updates"] = update_rates(config, args.repeats)
    out["eval_envs"] = envs
    return out


def table(results: list[tuple[str, dict]]) -> str:
    """One Markdown table: a column per result (and the ratio of the last to the first)."""
    names = [name for name, _ in results]
    ratio = len(results) == 2
    head = "| what | B | unit | " + " | ".join(names) + (" | after / before |" if ratio else " |")
    lines = [head, "|---|---:|---|" + "---:|" * (len(names) + ratio)]

    def line(what, b, unit, values, fmt="{:.1f}"):
        cells = [fmt.format(v) if v is not None else "-" for v in values]
        r = ""
        if ratio:
            r = f" {values[1] / values[0]:.2f}x |" if None not in values and values[0] else " - |"
        lines.append(f"| {what} | {b} | {unit} | " + " | ".join(cells) + " |" + r)

    first = results[0][1]
    keys = list(dict.fromkeys(k for _, r in results for k in r["acting"]))
    for key in keys:
        row, b = key.split("@")
        got = [r["acting"].get(key) or {} for _, r in results]
        line(f"acting: {row}", b, "env steps/s", [g.get("steps_per_s") for g in got])
        shares = [g.get("network_share") for g in got]
        line(f"acting: {row}, torch's share of wall time", b, "", shares, "{:.0%}")
    for b in sorted(first["bench"], key=int):
        vals = [r["bench"].get(b) for _, r in results]
        line("server alone: `hcg-server bench --threads 2`", b, "env steps/s", vals, "{:.0f}")
        hv = [(r["acting"].get(f"hcg@{b}") or {}).get("steps_per_s") for _, r in results]
        if None not in hv:
            ratios = [h / s for h, s in zip(hv, vals, strict=True)]
            line("HCG acting / server alone", b, "", ratios, "{:.2f}")
    e = str(first["eval_envs"])
    vals = [r["eval_like"] for _, r in results]
    line("HCG as `hcg eval` acts it, start-up included", e, "env steps/s", vals)
    bench = [r["bench"].get(e) for _, r in results]
    ratios = [v / s for v, s in zip(vals, bench, strict=True)]
    line("... / server alone at the same envs", e, "", ratios, "{:.2f}")
    grouped = [r.get("eval_like_groups") for _, r in results]
    line("... in 2 env groups, overlapped (`eval.groups=2`)", e, "env steps/s", grouped)
    line("DAgger labelling", "-", "states/s", [r["dagger"] for _, r in results])
    for key in first["updates"]:
        line(key, "-", "updates/s", [r["updates"].get(key) for _, r in results])
    return "\n".join(lines)


def run_baseline(args) -> dict:
    """This script's measurement against the checkout at ``args.baseline``, in a subprocess."""
    root = Path(args.baseline).resolve()
    env = dict(os.environ, PYTHONPATH=str(root / "client-py"))
    env["HCG_SERVER_BIN"] = str(root / "target" / "release" / "hcg-server")
    cmd = [sys.executable, __file__, "--json", "--preset", args.preset, "--batches", args.batches]
    cmd += ["--episodes", str(args.episodes), "--repeats", str(args.repeats)]
    cmd += ["--bench-steps", str(args.bench_steps), "--dagger-episodes", str(args.dagger_episodes)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"the baseline's run failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu-small")
    parser.add_argument("--batches", default="8,32,64", help="pool sizes, comma-separated")
    parser.add_argument("--episodes", type=int, default=12, help="episodes per acting row (>= B)")
    parser.add_argument("--dagger-episodes", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=10, help="timed updates per phase")
    parser.add_argument("--bench-steps", type=int, default=30)
    parser.add_argument("--baseline", help="another checkout to measure first, for before/after")
    parser.add_argument("--json", action="store_true", help="print the raw results as JSON")
    args = parser.parse_args()
    results = []
    if args.baseline:
        results.append(("before", run_baseline(args)))
    mine = measure(args)
    if args.json:
        print(json.dumps(mine))
        return
    results.append(("after" if args.baseline else "this checkout", mine))
    print(
        f"{mine['host']}, torch {torch.__version__}, {mine['torch_threads']} torch thread(s), "
        f"preset {args.preset}, {os.cpu_count()} CPUs\n"
    )
    print(table(results))


if __name__ == "__main__":
    main()
