"""What branching costs: saving an env's state and restoring it (into the env it came from, and
into an env of another pool, which rebuilds the scene first) against replaying the k-step prefix
that reached it (a reset to the same scene and the same k actions), and the blob's size, at the
server's default options.

Each row is the median wall time over `--repeats` of one env's call as the client sees it.
A server is started here on a free loopback port with one simulation thread.

    .venv/bin/python benchmarks/env_state.py --steps 5,20,40 --repeats 5
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

import hcg
from hcg import launcher

BINARY = os.environ.get("HCG_SERVER_BIN", str(launcher.CHECKOUT_BINARY))
SEED = 2


def action(t: int) -> np.ndarray:
    """A small fixed action for step ``t`` (an episode that does not end early)."""
    rng = np.random.default_rng(t)
    a = rng.uniform(-0.005, 0.005, (1, 6)).astype(np.float32)
    a[0, 2] = 0.002
    return a


def median_s(call, repeats: int) -> float:
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        call()
        walls.append(time.perf_counter() - t)
    return float(np.median(walls))


def restore_elsewhere_s(client: hcg.Client, pool: str, state: bytes, repeats: int) -> float:
    """Median seconds of a RestoreState into an env just reset to another scene (so the
    restore rebuilds the saved one first); the reset is not timed."""
    walls = []
    for _ in range(repeats):
        client.reset(pool)
        t = time.perf_counter()
        client.restore_state(pool, [state])
        walls.append(time.perf_counter() - t)
    return float(np.median(walls))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", default="5,20,40", help="prefix lengths k")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    ks = [int(k) for k in args.steps.split(",")]
    rows = []
    with launcher.Server("--threads", "1", binary=BINARY) as server:
        client = hcg.Client(server.address)
        pool = client.create_pool(1, seed=SEED).pool_id
        other = client.create_pool(1, seed=SEED + 1).pool_id
        client.reset(other)
        scene = int(client.reset(pool).info["scene_seed"][0])

        def replay(k: int) -> None:
            client.reset(pool, seeds=[scene])
            for t in range(k):
                client.step(pool, action(t))

        for k in ks:
            replay(k)
            (state,) = client.save_state(pool)
            saved = median_s(lambda: client.save_state(pool), args.repeats)
            same = median_s(lambda s=state: client.restore_state(pool, [s]), args.repeats)
            rebuilt = restore_elsewhere_s(client, other, state, args.repeats)
            replayed = median_s(lambda k=k: replay(k), args.repeats)
            rows.append((k, len(state), saved, same, rebuilt, replayed))
        client.close_pool(pool)
        client.close_pool(other)
        client.close()
    print(
        f"Branching one env at the default options, median of {args.repeats}, one simulation "
        f"thread, {platform.processor() or platform.machine()}:\n"
    )
    print(
        "| prefix k | blob (KiB) | SaveState (ms) | RestoreState, same scene (ms) | "
        "RestoreState, scene rebuilt (ms) | replay: Reset + k Steps (ms) |"
    )
    print("|---:|---:|---:|---:|---:|---:|")
    for k, size, saved, same, rebuilt, replayed in rows:
        print(
            f"| {k} | {size / 1024:.1f} | {1e3 * saved:.2f} | {1e3 * same:.2f} | "
            f"{1e3 * rebuilt:.1f} | {1e3 * replayed:.0f} |"
        )


if __name__ == "__main__":
    main()
