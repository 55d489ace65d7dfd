"""Expert collection on Ray beside a local collect of the same seeds, and the cost of a node lost
half-way. Starts its own nodes with ``python -m hcg node start`` (each its own hcg-server and
Ray temp dir, on this machine) and prints a table:

    .venv/bin/python benchmarks/ray_collect.py --scenes 128 --envs 4

Rows: ``local`` (``hcg.data.collect.collect`` against one server: one rollout of ``--envs``
envs); ``ray, 1 node, 1 call in flight`` (the same concurrency through Ray); ``ray, 1 node``
(two calls in flight per actor, the default); ``ray, 2 nodes``; ``ray, 2 nodes, one killed``
(the whole second node, supervisor, raylet and server, ``--kill-after`` s after the start).
All nodes of one machine share its cores: the 2-node rows measure what the distribution costs,
not what a second machine would add."""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

OPTIONS = {
    "object_set": "procedural",
    "split": "train",
    "min_obstacles": 3,
    "max_obstacles": 5,
    "num_points": 512,
    "max_target_points": 128,
}
# The server's default, iteration-bounded expert: the same episodes on every node.
ROLLOUT = {"perturb_probability": 0.2, "noise_seed": 0}
RAY_ENV = {
    "RAY_health_check_period_ms": "500",
    "RAY_health_check_timeout_ms": "500",
    "RAY_health_check_failure_threshold": "4",
    "RAY_AUTH_MODE": "token",
    "RAY_AUTH_TOKEN": secrets.token_hex(16),
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def hcg(*args: str, env: dict) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "hcg", *args], env=env, capture_output=True, text=True, timeout=300
    )
    if done.returncode != 0:
        raise SystemExit(done.stdout + done.stderr)
    return done.stdout


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenes", type=int, default=64)
    p.add_argument("--envs", type=int, default=4, help="envs per rollout (local and per call)")
    p.add_argument("--seeds-per-call", type=int, default=8)
    p.add_argument("--kill-after", type=float, default=4.0, help="s into the kill run")
    args = p.parse_args()
    os.environ.update(RAY_ENV)  # before ray is imported
    from hcg.data.collect import collect
    from hcg.distributed.collect import collect_on_ray

    root = Path(tempfile.mkdtemp(prefix="hcg-bench-", dir="/tmp"))
    env = dict(os.environ)
    ray_port = free_port()
    address = f"127.0.0.1:{ray_port}"
    dirs = [root / "n1", root / "n2"]

    def node(i: int) -> dict:
        where = ["--address", address]
        if i == 0:
            where = ["--head", "--ray-port", str(ray_port)]
            where += [f"--ray-arg=--ray-client-server-port={free_port()}"]
            where += [f"--ray-arg=--dashboard-port={free_port()}"]
        hcg(
            "node", "start", *where, "--dir", str(dirs[i]), "--temp-dir", str(dirs[i] / "ray"),
            "--server-port", "0", "--ray-arg=--object-store-memory=200000000", env=env,
        )  # fmt: skip
        return json.loads((dirs[i] / "node.json").read_text())

    kw = dict(scenes=args.scenes, seed=0, options=OPTIONS, rollout=ROLLOUT, envs=args.envs)
    ray_kw = dict(kw, seeds_per_call=args.seeds_per_call, progress=False)
    rows = []
    try:
        first = node(0)
        started = time.perf_counter()
        collect(first["server_address"], root / "local", progress=False, **kw)
        rows.append(("local (one server)", time.perf_counter() - started, None))
        w = collect_on_ray(address, root / "ray1a", **ray_kw, inflight=1)
        rows.append(("ray, 1 node, 1 call in flight", w.stats.wall_s, w.stats))
        w = collect_on_ray(address, root / "ray1", **ray_kw)
        rows.append(("ray, 1 node", w.stats.wall_s, w.stats))
        node(1)
        w = collect_on_ray(address, root / "ray2", **ray_kw)
        rows.append(("ray, 2 nodes", w.stats.wall_s, w.stats))
        killed: dict = {}

        def kill() -> None:
            time.sleep(args.kill_after)
            s = json.loads((dirs[1] / "node.json").read_text())
            os.kill(s["pid"], signal.SIGKILL)
            os.killpg(s["ray_pid"], signal.SIGKILL)
            os.killpg(s["server_pid"], signal.SIGKILL)
            killed["t"] = time.monotonic()

        t0 = time.monotonic()
        threading.Thread(target=kill, daemon=True).start()
        w = collect_on_ray(address, root / "ray2k", **ray_kw)
        rows.append(("ray, 2 nodes, one killed", w.stats.wall_s, w.stats))
        offset = time.monotonic() - t0 - w.stats.wall_s  # connect and probe before the loop
        kill_t = killed["t"] - t0 - offset
        reissue = [t for t, e in w.stats.events if e.startswith("re-issuing")]
        lost = [t for t, e in w.stats.events if e.startswith("actor lost")]
        seeds = sorted(e["scene_seed"] for e in json_lines(root / "ray2k" / "episodes.jsonl"))
        assert seeds == list(range(args.scenes)), "a seed missing or twice"
    finally:
        import ray

        ray.shutdown()
        for d in reversed(dirs):
            subprocess.run(
                [sys.executable, "-m", "hcg", "node", "stop", "--dir", str(d)],
                env=env,
                capture_output=True,
            )
        shutil.rmtree(root, ignore_errors=True)
    base = rows[0][1]
    print(
        f"\n{args.scenes} expert episodes, {args.envs} envs per rollout, 512 points, 3-5 obstacles"
    )
    print("| run | s | episodes/s | vs local | calls re-issued |")
    print("|---|---:|---:|---:|---:|")
    for name, wall, stats in rows:
        re = "-" if stats is None else str(stats.reissued)
        print(f"| {name} | {wall:.1f} | {args.scenes / wall:.2f} | {wall / base:.2f} | {re} |")
    print(
        f"\nkill at {kill_t:.2f} s into the run: first re-issue "
        f"{(reissue[0] - kill_t) if reissue else float('nan'):.2f} s after it, actor declared "
        f"lost {(lost[0] - kill_t) if lost else float('nan'):.2f} s after it; the run took "
        f"{rows[-1][1] - rows[-2][1]:+.1f} s more than without the kill"
    )


def json_lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


if __name__ == "__main__":
    main()
