"""Resident memory of a pool per env, by image size and by the images sent with every step.

For each image size and image set it starts a fresh server, opens a one-env pool first (so the
server's one-time costs, such as the object catalogue and the GL library, are paid before the
measurement), then a pool of ``--envs`` envs, resets it and steps it a few times, and reads
the server's VmRSS and VmHWM from /proc. "MB per env" is the growth from the second pool divided
by its envs; "peak MB per env" the same for VmHWM (the reply buffers included). Prints a
Markdown table; the server's `--max-memory-mb` budget uses these numbers
(server/cli/src/service/budget.rs).

    .venv/bin/python benchmarks/pool_memory.py --sizes 224,512,1024 --envs 4
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

import hcg
from hcg import launcher

# $HCG_SERVER_BIN, else this checkout's build (not one on PATH: the figures are this code's).
BINARY = os.environ.get("HCG_SERVER_BIN", str(launcher.CHECKOUT_BINARY))


def start_server(*flags: str) -> launcher.Server:
    """`hcg-server serve FLAGS` on a free loopback port (hcg.launcher)."""
    return launcher.Server(*flags, binary=BINARY)


ALL_IMAGES = ("rgb", "depth", "labels", "overview")


def status_mb(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM of a process, in MB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024
    return out


def measure(size: int, images: tuple[str, ...], envs: int, steps: int) -> dict[str, float]:
    server = start_server("--threads", "2", "--max-memory-mb", "16384", "--max-reply-mb", "1024")
    pid = server.proc.pid
    try:
        with hcg.Client(server.address) as client:
            options = {"image_size": size, "max_obstacles": 3, "images": images}
            warm = client.create_pool(1, seed=1, **options).pool_id
            client.reset(warm)
            client.step(warm, np.zeros((1, 6), np.float32))
            before = status_mb(pid)
            pool = client.create_pool(envs, seed=2, **options).pool_id
            client.reset(pool)
            for _ in range(steps):
                client.step(pool, np.zeros((envs, 6), np.float32))
            after = status_mb(pid)
            client.close_pool(pool)
            client.close_pool(warm)
    finally:
        server.stop()
    return {
        "rss_per_env": (after["VmRSS"] - before["VmRSS"]) / envs,
        "peak_per_env": (after["VmHWM"] - before["VmHWM"]) / envs,
        "rss_total": after["VmRSS"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="224,512,1024", help="image sides in pixels")
    parser.add_argument("--envs", type=int, default=4, help="envs of the measured pool")
    parser.add_argument("--steps", type=int, default=3, help="steps after the reset")
    args = parser.parse_args()
    rows = []
    for size in [int(s) for s in args.sizes.split(",")]:
        for images in ((), ALL_IMAGES):
            m = measure(size, images, args.envs, args.steps)
            rows.append((size, "+".join(images) or "none", m))
            print(f"# {size} px, images {rows[-1][1]}: {m}", file=sys.stderr, flush=True)
    print(f"Pool of {args.envs} envs, reset and {args.steps} steps, 3 obstacles:\n")
    print("| image px | images per step | MB per env | peak MB per env | server RSS MB |")
    print("|---:|---|---:|---:|---:|")
    for size, images, m in rows:
        print(
            f"| {size} | {images} | {m['rss_per_env']:.1f} | {m['peak_per_env']:.1f} | "
            f"{m['rss_total']:.0f} |"
        )


if __name__ == "__main__":
    main()
