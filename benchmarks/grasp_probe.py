"""What hindsight grasp labels cost: expert rollouts with and without a grasp probe at every
step (``RolloutRequest.probe_grasps``), and one ProbeGrasp call against one Step, at the
cpu-small preset's scene options (512 points, 3-7 obstacles, the env's trigger).

Rollouts: wall seconds for the same scenes both ways (the expert's iteration-bounded planner, so
the episodes are the same), and the labels they give (positives per episode). Calls: the median
wall time of one call over a pool of `--envs` envs as the client sees it. A server is started
here on a free loopback port with `--threads` simulation threads.

    .venv/bin/python benchmarks/grasp_probe.py --scenes 8 --envs 2 --threads 2
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from env_state import median_s  # the one timing helper of the branching benchmarks

import hcg
from hcg import launcher

BINARY = os.environ.get("HCG_SERVER_BIN", str(launcher.CHECKOUT_BINARY))
OPTIONS = {"min_obstacles": 3, "max_obstacles": 7, "num_points": 512, "max_target_points": 128}


def rollouts(client: hcg.Client, scenes: int, envs: int, probe: bool) -> tuple[float, list]:
    started = time.perf_counter()
    eps = list(
        client.rollout(
            range(scenes), num_envs=envs, perturb_probability=0.2, probe_grasps=probe, **OPTIONS
        )
    )
    return time.perf_counter() - started, eps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--envs", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=9)
    args = p.parse_args()
    with launcher.Server("--threads", str(args.threads), binary=BINARY) as server:
        with hcg.Client(server.address) as client:
            plain_s, plain = rollouts(client, args.scenes, args.envs, probe=False)
            probed_s, probed = rollouts(client, args.scenes, args.envs, probe=True)
            steps = sum(e["steps"] for e in probed)
            same = sorted((e["scene_seed"], e["termination"], e["steps"]) for e in plain) == sorted(
                (e["scene_seed"], e["termination"], e["steps"]) for e in probed
            )
            stored = [e for e in probed if e["steps"] > 0]
            positives = [int(e["closure_success"].sum()) for e in stored]
            pool = client.create_pool(args.envs, seed=1, **OPTIONS).pool_id
            client.reset(pool)
            still = np.zeros((args.envs, 6), np.float32)
            step_s = median_s(lambda: client.step(pool, still), args.repeats)
            probe_s = median_s(lambda: client.probe_grasp(pool), args.repeats)
            # The same pool with the hands moved onto the targets: probes that simulate.
            for _ in range(12):
                client.step(pool, np.tile([0, 0, 0.04, 0, 0, 0], (args.envs, 1)).astype(np.float32))
            tried = client.probe_grasp(pool)["tried"]
            near_s = median_s(lambda: client.probe_grasp(pool), args.repeats)
    print(f"host: {platform.node()}, {os.cpu_count()} CPUs; server threads {args.threads}")
    print(f"\n{args.scenes} expert rollouts, {args.envs} envs, {steps} steps\n")
    print("| rollouts | wall s | s per step |")
    print("|---|---:|---:|")
    print(f"| plain | {plain_s:.1f} | {plain_s / max(steps, 1):.3f} |")
    print(f"| probed at every step | {probed_s:.1f} | {probed_s / max(steps, 1):.3f} |")
    print(
        f"\nsame episodes both ways: {same}; closing succeeds on {sum(positives)} of {steps} "
        f"steps, per stored episode {positives}"
    )
    print(f"\n| call over {args.envs} envs | median ms |")
    print("|---|---:|")
    print(f"| Step (no move) | {1000 * step_s:.1f} |")
    print(f"| ProbeGrasp, targets out of reach (start poses) | {1000 * probe_s:.1f} |")
    print(
        f"| ProbeGrasp, hands moved toward the targets ({int(tried.sum())} tried) | "
        f"{1000 * near_s:.1f} |"
    )


if __name__ == "__main__":
    main()
