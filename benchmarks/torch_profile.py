"""Where the torch side's time goes: ``torch.profiler``'s top operators (self CPU time) for
one preset's offline policy step (Algorithm 1 at the preset's batch, groups from the cache as
training reads them) and for the agent's acting step (HCG with replanning, on synthetic
observations of the preset's cloud size). Prints Markdown tables; run it in two checkouts to
compare (``PYTHONPATH=../before/client-py``).

    .venv/bin/python benchmarks/torch_profile.py --preset cpu-small --top 8
"""

from __future__ import annotations

import argparse

import network_speed  # a sibling script: this folder is on the path when run as one
import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from hcg import config as train_config
from hcg.agent.agent import Agent
from hcg.models.networks import seeded_networks
from hcg.models.pointnet2 import pack_groups
from hcg.train.offline import make_optimizer, policy_loss


def policy_step(config):
    """Algorithm 1's step as a closure, on a synthetic batch at the preset's batch size."""
    model = config.model_config()
    nets = seeded_networks(model, 0)
    x = network_speed.synthetic_batch(model, config.offline.batch_size)
    batch = network_speed.policy_batch(x, pack_groups(nets.policy.encoder.groups(x["points"])))
    optimizer = make_optimizer([nets.plan_encoder, nets.policy, nets.sampler], config)

    def step() -> None:
        loss = policy_loss(nets, batch, config)[0]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


def acting_step(config, envs: int):
    """The HCG agent's ``act`` on ``envs`` synthetic observations, replanning every
    ``online.replan_every`` calls as it does in an episode."""
    model = config.model_config()
    nets = seeded_networks(model, 0).eval()
    x = network_speed.synthetic_batch(model, envs)
    obs = {
        "points": x["points"].numpy(),
        "joints": x["joints"].numpy(),
        "remaining": x["remaining"].numpy(),
    }
    info = {"world_from_ee": np.tile(np.eye(4), (envs, 1, 1))}
    agent = Agent(nets, "hcg", config, envs, torch.device("cpu"), 0)
    agent.reset(np.ones(envs, bool))

    def step() -> None:
        agent.act(obs, info, None)

    return step


def top_table(fn, repeats: int, top: int) -> str:
    for _ in range(3):
        fn()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            fn()
    rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in rows)
    lines = ["| operator | self CPU ms per call of the step | share |", "|---|---:|---:|"]
    for e in rows[:top]:
        ms = e.self_cpu_time_total / 1000 / repeats
        lines.append(f"| `{e.key}` | {ms:.2f} | {e.self_cpu_time_total / total:.0%} |")
    lines.append(f"| all | {total / 1000 / repeats:.2f} | 100% |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu-small")
    parser.add_argument("--top", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--envs", type=int, default=0, help="acting batch (0: eval.envs)")
    args = parser.parse_args()
    config = train_config.load(args.preset)
    torch.set_num_threads(max(1, config.threads))
    envs = args.envs or config.eval.envs
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), {args.preset}\n")
    print(f"Algorithm 1's step at B = {config.offline.batch_size}:\n")
    print(top_table(policy_step(config), args.repeats, args.top))
    print(f"\nHCG acting at B = {envs} (a replan every {config.online.replan_every} calls):\n")
    print(top_table(acting_step(config, envs), args.repeats * 4, args.top))


if __name__ == "__main__":
    main()
