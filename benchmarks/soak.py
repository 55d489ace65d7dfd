"""A mixed soak: the story's traffic mix from several client processes against one server for
`--minutes`, clients killed at random and replaced, with the server's memory, threads and pools
sampled throughout.

Each client process loops over a random mix of what a story sends: a pool made, reset and
stepped (unary Step and a StepStream), Render, Plan, SaveState/RestoreState, ProbeGrasp, a small
expert Rollout, and the pool closed (pool churn). Every `--kill-every` seconds one client is
killed with SIGKILL mid-call (an injected fault: its connection drops with its pools open) and a
new one started. The server is started here on a free loopback port with `--threads` threads.

It prints one row per sample (calls per second, errors, the server's RSS and thread count,
pools and envs the server holds) and a verdict: PASS when no call failed that was not injected
(a killed client's calls are not counted), the RSS after warm-up stayed flat (fitted on the envs
alive at each sample and the time, since a pool's memory comes and goes with it: what grows
with time at equal load, projected over the run, within 10% of the idle RSS), and after every
client stopped the server held no pool and no more
threads than it ran during warm-up (connections are torn down and their pools freed). Warm-up
is `--warmup` of the run: make it longer than a client's start and first pools on a slow host.

    .venv/bin/python benchmarks/soak.py --minutes 30 --clients 4        # the full soak
    .venv/bin/python benchmarks/soak.py --minutes 3 --clients 3 --kill-every 20   # a short one
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import random
import signal
import time
from collections import Counter
from pathlib import Path

import numpy as np

import hcg
from hcg import launcher

BINARY = os.environ.get("HCG_SERVER_BIN", str(launcher.CHECKOUT_BINARY))
OPTIONS = {"min_obstacles": 1, "max_obstacles": 3, "num_points": 256, "max_target_points": 64}
OPS = ("steps", "stream", "render", "plan", "branch", "probe", "rollout")


def client_loop(address: str, index: int, report: mp.Queue, stop: mp.Event) -> None:
    """One client: random operations until ``stop``; each call's (op, ok, error) to ``report``."""
    rng = random.Random(index)
    with hcg.Client(address, timeout_s=30.0) as client:
        while not stop.is_set():
            op = rng.choice(OPS)
            try:
                run_op(client, op, rng)
                report.put((index, op, True, ""))
            except Exception as e:  # every failure is reported; the soak judges them
                report.put((index, op, False, f"{type(e).__name__}: {e}"[:300]))


def run_op(client: hcg.Client, op: str, rng: random.Random) -> None:
    if op == "rollout":
        seeds = [rng.randrange(10**6) for _ in range(2)]
        for _ in client.rollout(seeds, num_envs=2, planning_iterations=40, **OPTIONS):
            pass
        return
    n = rng.choice((1, 2, 3))
    pool = client.create_pool(n, seed=rng.randrange(10**6), **OPTIONS).pool_id
    try:
        client.reset(pool)
        actions = np.zeros((n, 6), np.float32)
        actions[:, 2] = -0.01
        if op == "steps":
            for _ in range(rng.randint(3, 15)):
                client.step(pool, actions)
        elif op == "stream":
            stream = client.stream()
            try:
                for _ in range(rng.randint(3, 15)):
                    stream.step(pool, actions)
            finally:
                stream.close()
        elif op == "render":
            client.render(pool, kinds=("rgb", "depth"))
        elif op == "plan":
            client.plan(pool, planning_iterations=40)
        elif op == "branch":
            states = client.save_state(pool)
            client.step(pool, actions)
            client.restore_state(pool, states)
        elif op == "probe":
            client.probe_grasp(pool)
    finally:
        client.close_pool(pool)


def rss_trend(rows: list) -> tuple[float, float, float]:
    """Least squares of the samples' RSS (kB) on the envs alive and the time: RSS = idle +
    per_env * envs + drift * minutes. A pool's memory comes and goes with it, so a leak is
    what grows with time at equal load: (idle, per_env, drift per minute)."""
    if len(rows) < 3:
        return (float(rows[0][3]) if rows else 0.0), 0.0, 0.0
    t = np.array([r[0] / 60.0 for r in rows])
    envs = np.array([float(r[6]) for r in rows])
    rss = np.array([float(r[3]) for r in rows])
    design = np.c_[np.ones(len(rows)), envs, t - t[0]]
    (idle, per_env, drift), *_ = np.linalg.lstsq(design, rss, rcond=None)
    return float(idle), float(per_env), float(drift)


def rss_kb(pid: int) -> tuple[int, int]:
    """The process's resident memory (kB) and thread count, from /proc."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        fields[key] = value.split()
    return int(fields["VmRSS"][0]), int(fields["Threads"][0])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--kill-every", type=float, default=60.0, help="seconds between kills")
    p.add_argument("--sample-every", type=float, default=15.0)
    p.add_argument(
        "--warmup", type=float, default=0.2, help="share of the run before RSS is judged"
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    ctx = mp.get_context("spawn")
    rng = random.Random(args.seed)
    rows, errors, calls, killed_calls = [], Counter(), Counter(), 0
    with launcher.Server("--threads", str(args.threads), binary=BINARY) as server:
        probe = hcg.Client(server.address)
        rss0, threads0 = rss_kb(server.pid)
        report, stop = ctx.Queue(), ctx.Event()
        procs: dict[int, mp.Process] = {}
        next_index = 0

        def start_client() -> None:
            nonlocal next_index
            proc = ctx.Process(
                target=client_loop, args=(server.address, next_index, report, stop), daemon=True
            )
            proc.start()
            procs[next_index] = proc
            next_index += 1

        for _ in range(args.clients):
            start_client()
        started = time.monotonic()
        end = started + 60.0 * args.minutes
        warmup_s = args.warmup * 60.0 * args.minutes
        next_kill = started + args.kill_every
        next_sample = started + args.sample_every
        window = Counter()
        killed: set[int] = set()
        while time.monotonic() < end:
            while not report.empty():
                index, op, ok, why = report.get()
                if index in killed:
                    killed_calls += 1
                    continue
                calls[op] += 1
                window["calls"] += 1
                if not ok:
                    errors[why] += 1
                    window["errors"] += 1
            now = time.monotonic()
            if now >= next_kill:
                victim = rng.choice(list(procs))
                os.kill(procs[victim].pid, signal.SIGKILL)
                procs.pop(victim).join()
                killed.add(victim)
                start_client()
                next_kill += args.kill_every
            if now >= next_sample:
                rss, threads = rss_kb(server.pid)
                info = probe.info()
                rows.append(
                    (
                        now - started,
                        window["calls"] / args.sample_every,
                        window["errors"],
                        rss,
                        threads,
                        info.pools_open,
                        info.envs_in_use,
                    )
                )
                window = Counter()
                next_sample += args.sample_every
            time.sleep(0.05)
        stop.set()
        for proc in procs.values():
            proc.join(timeout=120)
        while not report.empty():
            index, op, ok, why = report.get()
            if index not in killed:
                calls[op] += 1
                if not ok:
                    errors[why] += 1
        # Connections of stopped and killed clients are torn down; their pools go with them,
        # and the runtime's idle blocking threads exit after 10 s.
        warm_threads = max((r[4] for r in rows if r[0] < warmup_s), default=threads0)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            after = probe.info()
            rss_end, threads_end = rss_kb(server.pid)
            if after.pools_open == 0 and threads_end <= warm_threads:
                break
            time.sleep(0.5)
        probe.close()
    print(
        f"host: {platform.node()}, {os.cpu_count()} CPUs; server threads {args.threads}; "
        f"{args.clients} clients for {args.minutes} min, one killed every {args.kill_every} s"
    )
    print("\n| t (s) | calls/s | errors | server RSS (MB) | threads | pools | envs |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for t, rate, err, rss, threads, pools, envs in rows:
        print(f"| {t:.0f} | {rate:.1f} | {err} | {rss / 1024:.0f} | {threads} | {pools} | {envs} |")
    print("\ncalls by kind: " + ", ".join(f"{k} {v}" for k, v in sorted(calls.items())))
    print(f"clients killed: {len(killed)}; their calls not counted: {killed_calls}")
    base, per_env, drift = rss_trend([r for r in rows if r[0] >= warmup_s])
    minutes_after = args.minutes * (1.0 - args.warmup)
    flat = drift * minutes_after <= 0.1 * base
    clean = not errors
    freed = after.pools_open == 0 and after.envs_in_use == 0 and threads_end <= warm_threads
    print(
        f"RSS: {rss0 / 1024:.0f} MB idle before; after warm-up {base / 1024:.0f} MB + "
        f"{per_env / 1024:.1f} MB per live env, drift {drift / 1024:+.2f} MB/min: "
        f"{drift * minutes_after / 1024:+.1f} MB over the {minutes_after:.0f} min after warm-up "
        f"({'flat' if flat else 'GREW'}: within 10% of the idle {base / 1024:.0f} MB is flat)"
    )
    print(
        f"after the soak: {after.pools_open} pools, {after.envs_in_use} envs, threads "
        f"{threads_end} (idle before: {threads0}, most during warm-up: {warm_threads}), RSS "
        f"{rss_end / 1024:.0f} MB"
    )
    for why, n in errors.most_common(10):
        print(f"error x{n}: {why}")
    print("verdict:", "PASS" if flat and clean and freed else "FAIL")


if __name__ == "__main__":
    main()
