"""PointNet++ grouping in torch versus computed by the server with the observation.

From one run on this machine it prints:
  1. torch: milliseconds of `sample_groups(config, xyz)` (FPS + ball query, every level) on
     real observations at batch B, on `--torch-threads` threads (median of repeats);
  2. server: the grouping of B envs' clouds alone on one thread (`hcg-server bench`'s
     "Grouping alone" line times B x one env's), and the milliseconds a pool step of B envs
     costs with the `grouping` option and without it, two ways: `server_time_s` of each Step
     through the service (median over steps; two pools of the same seeds stepped in turn with
     the same actions; the server on `--server-threads` threads), and `hcg-server bench` (its
     scripted episodes, one thread) at B envs, run with and without the config's `grouping`.
     The step differences are within the steps' own noise when the grouping is this cheap;
  3. with `--agreement N`: on N real observations, how many indices the direct-distance
     ball query (today's) gives differently from the matmul expansion a^2 + b^2 - 2ab it
     replaced, and how far from the radius the points whose in-ball test flipped lie.

    .venv/bin/python benchmarks/grouping_speed.py --presets cpu_small --batch 6,32 --agreement 200
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import tempfile
import time

import numpy as np
import torch

import hcg
from hcg import launcher
from hcg.models.pointnet2 import (
    direct_square_distance,
    gather_points,
    grouping_levels,
    sample_groups,
    square_distance,
)
from hcg.models.sizes import HCGConfig

# $HCG_SERVER_BIN, else this checkout's build (not one on PATH: the figures are this code's).
BINARY = os.environ.get("HCG_SERVER_BIN", str(launcher.CHECKOUT_BINARY))


def small_moves(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.uniform(-1, 1, size=(n, 6)).astype(np.float32)
    a[:, :3] *= 0.02
    a[:, 2] = np.abs(a[:, 2])
    a[:, 3:] *= 0.1
    return a


def observations(address: str, b: int, num_points: int, steps: int, seed: int) -> np.ndarray:
    """(steps + 1, B, P, 3) xyz of real observations: a reset, then small random moves."""
    env = hcg.make_vec(address, b, seed=seed, num_points=num_points)
    try:
        rng = np.random.default_rng(seed)
        obs, _ = env.reset()
        out = [obs["points"][..., :3].copy()]
        for _ in range(steps):
            obs, *_ = env.step(small_moves(rng, b))
            out.append(obs["points"][..., :3].copy())
        return np.stack(out)
    finally:
        env.close()


def torch_ms(config, xyz: np.ndarray, repeats: int) -> float:
    times = []
    for r in range(repeats):
        x = torch.from_numpy(xyz[r % len(xyz)])
        t = time.perf_counter()
        sample_groups(config, x)
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def server_step_ms(address: str, b: int, num_points: int, levels, steps: int) -> tuple:
    """Median server_time_s of a Step (stream) without grouping and with `levels`: two pools
    of the same seeds stepped with the same actions in turn, so that both see the same load."""
    envs = [
        hcg.make_vec(address, b, seed=3, num_points=num_points),
        hcg.make_vec(address, b, seed=3, num_points=num_points, grouping=levels),
    ]
    try:
        rng = np.random.default_rng(3)
        for env in envs:
            env.reset()
        times = ([], [])
        for t in range(steps + 3):
            actions = small_moves(rng, b)
            for env, out in zip(envs, times, strict=True):
                env.step(actions)
                if t >= 3:
                    out.append(env.server_time_s)
        return tuple(1e3 * float(np.median(ts)) for ts in times)
    finally:
        for env in envs:
            env.close()


def bench_step_ms(b: int, num_points: int, levels, steps: int) -> tuple[float, float | None]:
    """`hcg-server bench` at B envs, one thread: ms per pool step (stepping wall time), and
    with `levels` the ms of one env's grouping alone (its "Grouping alone" line)."""
    config = {"num_points": num_points, "max_target_points": max(1, num_points // 4)}
    if levels is not None:
        config["grouping"] = {
            "levels": [{"npoint": s, "radius_m": r, "nsample": k} for s, r, k in levels]
        }
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(config, f)
    try:
        cmd = [BINARY, "--config", f.name, "bench", "--envs", str(b), "--steps", str(steps)]
        out = subprocess.run(
            cmd + ["--threads", "1"], capture_output=True, text=True, check=True, timeout=3600
        ).stdout
    finally:
        os.unlink(f.name)
    # The throughput table's row: | threads | env steps | wall s | steps/s | speed-up | busy |
    rows = re.findall(r"^\| 1 \| (\d+) \| ([\d.]+) \| (\d+) \|", out, re.M)
    env_steps, wall_s, _ = rows[-1]
    alone = re.search(r"^Grouping alone: ([\d.]+) ms per env", out, re.M)
    return 1e3 * float(wall_s) / (int(env_steps) / b), alone and float(alone.group(1))


def old_ball_query(radius_m, nsample, xyz, centres):
    """The ball query before the direct distances: `square_distance`'s matmul expansion."""
    n = xyz.shape[1]
    d2 = square_distance(centres, xyz)
    order = torch.arange(n).expand_as(d2)
    key = torch.where(d2 <= radius_m * radius_m, order, n)
    idx = key.topk(min(nsample, n), dim=-1, largest=False, sorted=True).values
    first = idx[..., :1]
    first = torch.where(first == n, d2.argmin(-1, keepdim=True), first)
    idx = torch.where(idx == n, first, idx)
    if idx.shape[-1] < nsample:
        idx = torch.cat([idx, first.expand(*first.shape[:-1], nsample - idx.shape[-1])], -1)
    return idx


def agreement(config, xyz: np.ndarray) -> dict:
    """Old versus new ball query on the same FPS centres, level by level, over clouds `xyz`
    (M, P, 3): indices that differ, and the (centre, point) pairs whose in-ball test flipped
    between the matmul distance and the direct one, with the largest |d2 - radius^2| among
    them (by the direct distance) in float32 ulps of radius^2 and as a distance from the
    radius."""
    x = torch.from_numpy(xyz)
    groups = sample_groups(config, x)
    clouds_differing, indices, differing, flipped, worst_ulps, worst_um = set(), 0, 0, 0, 0.0, 0.0
    for level, (centre_idx, new) in zip(config.levels, groups, strict=True):
        centres = gather_points(x, centre_idx)
        old = old_ball_query(level.radius_m, level.nsample, x, centres)
        diff = old != new
        indices += new.numel()
        differing += int(diff.sum())
        clouds_differing |= set(torch.nonzero(diff.flatten(1).any(1)).flatten().tolist())
        r2 = level.radius_m * level.radius_m
        d2_new = direct_square_distance(centres, x)
        flips = (square_distance(centres, x) <= r2) != (d2_new <= r2)
        flipped += int(flips.sum())
        if flips.any():
            r2_32 = np.float32(r2)
            gap = (d2_new[flips].double() - float(r2_32)).abs().max().item()
            worst_ulps = max(worst_ulps, gap / float(np.spacing(r2_32)))
            off_m = (d2_new[flips].double().sqrt() - level.radius_m).abs().max().item()
            worst_um = max(worst_um, 1e6 * off_m)
        x = centres
    return {
        "clouds": len(xyz),
        "clouds_differing": len(clouds_differing),
        "indices": indices,
        "differing": differing,
        "flipped": flipped,
        "worst_ulps": worst_ulps,
        "worst_um": worst_um,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", default="cpu_small", help="comma-separated HCGConfig presets")
    p.add_argument("--batch", default="6,32", help="comma-separated batch sizes")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--steps", type=int, default=40, help="timed Steps per server measurement")
    p.add_argument("--bench-steps", type=int, default=60)
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--server-threads", type=int, default=1)
    p.add_argument("--agreement", type=int, default=0, help="real observations to compare on")
    args = p.parse_args()
    torch.set_num_threads(args.torch_threads)
    batches = [int(b) for b in args.batch.split(",")]
    host = platform.processor() or platform.machine()
    print(
        f"# PointNet++ grouping: torch vs the server ({host}, "
        f"{os.cpu_count()} cores, torch {torch.__version__} on {args.torch_threads} thread(s), "
        f"server on {args.server_threads})\n"
    )
    rows, checks = [], []
    with launcher.Server("--threads", str(args.server_threads), binary=BINARY) as server:
        for name in args.presets.split(","):
            preset = HCGConfig.preset(name)
            config, n = preset.encoder, preset.num_points
            levels = grouping_levels(config, n)
            for b in batches:
                xyz = observations(server.address, b, n, 5, seed=b)
                t_torch = torch_ms(config, xyz, args.repeats)
                off, on = server_step_ms(server.address, b, n, levels, args.steps)
                bench_off, _ = bench_step_ms(b, n, None, args.bench_steps)
                bench_on, alone = bench_step_ms(b, n, levels, args.bench_steps)
                rows.append((name, n, b, t_torch, b * alone, off, on, bench_off, bench_on))
            if args.agreement:
                # 4 seeds of 8 envs, a reset and small random moves each.
                steps = -(-args.agreement // 32)
                clouds = [
                    observations(server.address, 8, n, steps, seed=100 + s).reshape(-1, n, 3)
                    for s in range(4)
                ]
                xyz = np.concatenate(clouds)[: args.agreement]
                checks.append((name, agreement(config, np.ascontiguousarray(xyz))))
    print(
        "| preset | points | B | torch sample_groups ms | server grouping ms (B envs, 1 thread) "
        "| server Step ms off | on | added | bench step ms off | on | added |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, n, b, t, alone, off, on, boff, bon in rows:
        print(
            f"| {name} | {n} | {b} | {t:.2f} | {alone:.3f} | {off:.2f} | {on:.2f} | "
            f"{on - off:+.2f} | {boff:.2f} | {bon:.2f} | {bon - boff:+.2f} |"
        )
    for name, a in checks:
        print(
            f"\n{name}: direct-distance vs matmul ball query on {a['clouds']} real observations: "
            f"{a['differing']} of {a['indices']} indices differ, in {a['clouds_differing']} "
            f"observations; (centre, point) pairs whose in-ball test flipped: {a['flipped']}, "
            f"the farthest of them {a['worst_ulps']:.1f} float32 ulps of radius^2 from it "
            f"({a['worst_um']:.2f} um from the radius)"
        )


if __name__ == "__main__":
    main()
