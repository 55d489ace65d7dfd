"""Milliseconds per call of the HCG networks on this machine, per preset, side by side: acting
(one batched forward of the plan-conditioned policy, and a replanning step: sampler + critic
over the latents), one training step of each offline phase and of the online critic, and the
offline policy phase's whole step (Algorithm 1: plan encoder, policy and sampler with their
losses and Adam) with the PointNet++ sampling done in the step and read from a cache
(``offline.cache_groups``). Prints a Markdown table. Inputs are synthetic clouds of the preset's
size; nothing is trained.

    .venv/bin/python benchmarks/network_speed.py --presets cpu_small,paper --batch 8,32 --repeats 5
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

from hcg import config as train_config
from hcg import runtime
from hcg.models.losses import pose_loss, vae_loss
from hcg.models.networks import seeded_networks
from hcg.models.observation import Observation
from hcg.models.pointnet2 import pack_groups
from hcg.models.sizes import HCGConfig
from hcg.train.offline import make_optimizer, policy_loss

TRAIN_PRESETS = {"cpu_small": "cpu-small", "paper": "paper"}  # model preset -> run config


# Plan lengths over one expert episode of 16 steps: the remaining plan, resampled to at most
# k = 12 poses, shortens to 1 at the grasp (so a batch holds padded plan steps, as real ones do).
EPISODE_STEPS = 16


def synthetic_batch(config: HCGConfig, b: int, k: int = 12) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    p = config.num_points
    points = torch.randn(b, p, 4, generator=g) * 0.1
    points[..., 2] += 0.3
    points[..., 3] = (torch.arange(p) >= p // 4).float()
    plan = torch.eye(4).expand(b, k, 4, 4).clone()
    plan[:, :, 2, 3] = torch.linspace(0, 0.3, k)
    return {
        "points": points,
        "joints": torch.randn(b, 9, generator=g),
        "remaining": torch.full((b,), 40),
        "plan": plan,
        "length": (EPISODE_STEPS - torch.arange(b) % EPISODE_STEPS).clamp(max=k),
        "target": torch.randn(b, 6, generator=g) * 0.01,
    }


def policy_batch(x: dict[str, torch.Tensor], groups: torch.Tensor | None = None) -> dict:
    """An offline policy step's batch from ``synthetic_batch``'s tensors: the expert's targets,
    the plan, the replanning step's state (the same step's here) and, if given, the packed
    groups of both clouds (the cache ``offline.cache_groups`` builds)."""
    b = len(x["points"])
    batch = {
        "points": x["points"],
        "joints": x["joints"],
        "remaining": x["remaining"],
        "action": x["target"],
        "goal": x["target"],
        "grasp": torch.zeros(b),
        "steps_to_go": torch.full((b,), 5.0),
        "ee_from_plan": x["plan"],
        "plan_length": x["length"],
        "plan_points": x["points"],
        "plan_joints": x["joints"],
        "plan_remaining": x["remaining"],
    }
    return batch if groups is None else {**batch, "groups": groups, "plan_groups": groups}


def timed(fn, repeats: int) -> float:
    fn()  # warm-up (allocator, lazy init)
    started = time.perf_counter()
    for _ in range(repeats):
        fn()
    return 1000 * (time.perf_counter() - started) / repeats


def measure(preset: str, b: int, repeats: int, num_latents: int = 8) -> dict[str, float]:
    config = HCGConfig.preset(preset)
    nets = seeded_networks(config, 0)
    x = synthetic_batch(config, b)
    pts = x["points"]
    obs = Observation.of(x)
    out = {}
    with torch.no_grad():
        z = nets.plan_encoder(pts, x["plan"], x["length"])
        out["act"] = timed(lambda: nets.policy(obs, z), repeats)

        def replan():
            zs = nets.sampler.sample(obs, num_latents)
            nets.critic(obs, zs)

        out["replan"] = timed(replan, repeats)

    def policy_step():
        zz = nets.plan_encoder(pts, x["plan"], x["length"])
        action, goal = nets.policy(obs, zz)[:2]
        (pose_loss(action, x["target"]) + pose_loss(goal, x["target"])).backward()

    def sampler_step():
        with torch.no_grad():
            zz = nets.plan_encoder(pts, x["plan"], x["length"])
        recon, mu, logvar = nets.sampler(obs, zz)
        vae_loss(recon, zz, mu, logvar)[0].backward()

    def critic_step():
        with torch.no_grad():
            zs = nets.sampler.sample(obs, num_latents)
            q1, q2 = nets.critic_target(obs, zs)
            y = torch.minimum(q1, q2).amax(1)
        q1, q2 = nets.critic(obs, z)
        ((q1 - y) ** 2 + (q2 - y) ** 2).mean().backward()

    out["train policy"] = timed(policy_step, repeats)
    out["train sampler"] = timed(sampler_step, repeats)
    out["train critic"] = timed(critic_step, repeats)
    out["Alg. 1 step"], out["Alg. 1 step, cached groups"] = algorithm1_steps(
        preset, nets, x, repeats
    )
    return out


def algorithm1_steps(preset: str, nets, x: dict, repeats: int) -> tuple[float, float]:
    """The offline policy phase's step, sampling in the step and from cached groups."""
    config = train_config.load(TRAIN_PRESETS[preset])
    batch = policy_batch(x)
    optimizer = make_optimizer([nets.plan_encoder, nets.policy, nets.sampler], config)

    def step(b: dict) -> None:
        loss = policy_loss(nets, b, config)[0]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    cached = policy_batch(x, pack_groups(nets.policy.encoder.groups(x["points"])))
    return timed(lambda: step(batch), repeats), timed(lambda: step(cached), repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="cpu_small,paper")
    parser.add_argument("--batch", default="8,32", help="batch sizes, comma-separated")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--fresh-pages",
        action="store_true",
        help="leave glibc's defaults (freed memory back to the system), as before 0.3.0",
    )
    args = parser.parse_args()
    if not args.fresh_pages:
        runtime.keep_freed_memory()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_default_device(args.device)
    where = platform.processor() or platform.machine()
    print(
        f"torch {torch.__version__} on {args.device} ({where}), {torch.get_num_threads()} "
        f"threads; ms per call, mean of {args.repeats}\n"
    )
    cols = [
        "act",
        "replan",
        "train policy",
        "train sampler",
        "train critic",
        "Alg. 1 step",
        "Alg. 1 step, cached groups",
    ]
    print("| preset | points | B | " + " | ".join(cols) + " |")
    print("|---|---:|---:|" + "---:|" * len(cols))
    for preset in args.presets.split(","):
        points = HCGConfig.preset(preset).num_points
        for b in (int(v) for v in args.batch.split(",")):
            row = measure(preset, b, args.repeats)
            print(
                f"| {preset} | {points} | {b} | "
                + " | ".join(f"{row[c]:.0f}" for c in cols)
                + " |",
                flush=True,
            )


if __name__ == "__main__":
    main()
