"""Env steps per second through the gRPC service, beside the same work stepped in-process.

For each batch size B it runs, one after the other on this machine:
  in-process  `hcg-server throughput` (a pool stepped in Rust, no service),
  unary       one Step call per batch (hcg.Client.step),
  stream      the bidirectional stream (hcg.Client.stream),
  vector env  hcg.make_vec(...).step, the gymnasium wrapper over the stream,
each over the same seeded scenes and the same fixed action pattern (a reset and a few untimed
steps first: a new GL context's first frames are slow), and prints a Markdown table
with every path's ratio to in-process. The server is started here with the same thread count.

    .venv/bin/python benchmarks/service_throughput.py --envs 1,8,32 --steps 30 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

import hcg
from hcg import launcher

# $HCG_SERVER_BIN, else this checkout's build (not one on PATH: the figures are this code's).
BINARY = os.environ.get("HCG_SERVER_BIN", str(launcher.CHECKOUT_BINARY))


def start_server(*flags: str) -> launcher.Server:
    """`hcg-server serve FLAGS` on a free loopback port (hcg.launcher)."""
    return launcher.Server(*flags, binary=BINARY)


def pattern_actions(t: int, n: int) -> np.ndarray:
    """Same as `pattern_action` in server/cli/src/throughput.rs."""
    s, r = 0.015625, 0.0625
    table = np.array(
        [[s, 0, 0, 0, 0, r], [0, s, 0, 0, 0, -r], [-s, 0, 0, 0, 0, r], [0, -s, 0, 0, 0, -r]],
        dtype=np.float32,
    )
    return table[(t + np.arange(n)) % 4]


def in_process(b: int, args) -> float:
    cmd = [str(BINARY), "--obstacles", args.obstacles, "throughput", "--envs", str(b)]
    cmd += [
        "--warmup",
        str(args.warmup),
        "--steps",
        str(args.steps),
        "--threads",
        str(args.threads),
    ]
    cmd += ["--seed", str(args.seed), "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=3600)
    return json.loads(out.stdout.strip().splitlines()[-1])["env_steps_per_s"]


def obstacles(args) -> dict:
    lo, _, hi = args.obstacles.partition("-")
    return {"min_obstacles": int(lo), "max_obstacles": int(hi or lo)}


def through_client(address: str, b: int, args, streamed: bool) -> tuple[float, float]:
    """(env steps/s, mean server time per batch)."""
    with hcg.Client(address) as client:
        pool = client.create_pool(b, seed=args.seed, **obstacles(args)).pool_id
        client.reset(pool)
        stream = client.stream() if streamed else None
        server_s = 0.0
        for t in range(args.warmup + args.steps):
            if t == args.warmup:
                started, server_s = time.perf_counter(), 0.0
            a = pattern_actions(t, b)
            batch = stream.step(pool, a) if streamed else client.step(pool, a)
            server_s += batch.server_time_s
        wall = time.perf_counter() - started
        if stream:
            stream.close()
        client.close_pool(pool)
    return b * args.steps / wall, server_s / args.steps


def through_vector_env(address: str, b: int, args) -> float:
    env = hcg.make_vec(address, b, seed=args.seed, **obstacles(args))
    env.reset()
    for t in range(args.warmup + args.steps):
        if t == args.warmup:
            started = time.perf_counter()
        env.step(pattern_actions(t, b))
    wall = time.perf_counter() - started
    env.close()
    return b * args.steps / wall


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--envs", default="1,8,32", help="batch sizes, comma-separated")
    p.add_argument("--warmup", type=int, default=5, help="untimed pool steps after the reset")
    p.add_argument("--steps", type=int, default=30, help="timed pool steps per path after those")
    p.add_argument("--repeats", type=int, default=3, help="runs of every path; medians are shown")
    p.add_argument("--threads", type=int, default=2, help="simulation threads, both sides")
    p.add_argument("--obstacles", default="3", help="obstacle count or range, e.g. 3 or 0-7")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    sizes = [int(x) for x in args.envs.split(",")]
    server = start_server("--threads", str(args.threads), "--max-envs-per-pool", str(max(sizes)))
    rows = []
    try:
        for b in sizes:
            runs = []
            for r in range(args.repeats):
                base = in_process(b, args)
                unary, _ = through_client(server.address, b, args, streamed=False)
                stream, server_s = through_client(server.address, b, args, streamed=True)
                vec = through_vector_env(server.address, b, args)
                runs.append((base, unary, stream, vec, server_s))
                print(
                    f"B={b} repeat {r + 1}/{args.repeats}: in-process {base:.0f}, "
                    f"unary {unary:.0f}, stream {stream:.0f}, vector env {vec:.0f} env steps/s",
                    file=sys.stderr,
                )
            # Medians over repeats; each ratio is the median of the per-repeat ratios.
            cols = np.array(runs)
            ratios = np.median(cols[:, 1:4] / cols[:, :1], axis=0)
            rows.append((b, *np.median(cols, axis=0), *ratios))
    finally:
        server.stop()
    print(
        f"\nEnv steps/s over {args.steps} pool steps (after a reset and {args.warmup} untimed "
        f"steps), {args.obstacles} obstacles, {args.threads} simulation threads, "
        f"{platform.machine()} with {_cores()} cores; medians of {args.repeats} runs "
        f"(ratio to in-process in brackets)\n"
    )
    print(
        "| B | in-process (Rust) | gRPC unary | gRPC stream | vector env (stream) "
        "| server ms per batch | MB per reply |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for b, base, unary, stream, vec, server_s, r_unary, r_stream, r_vec in rows:
        mb = b * 4096 * 4 * 4 / 1e6
        print(
            f"| {b} | {base:.1f} | {unary:.1f} ({r_unary:.2f}) | {stream:.1f} ({r_stream:.2f}) "
            f"| {vec:.1f} ({r_vec:.2f}) | {1e3 * server_s:.1f} | {mb:.2f} |"
        )


def _cores() -> int:
    return len(os.sched_getaffinity(0))


if __name__ == "__main__":
    main()
