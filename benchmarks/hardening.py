"""The server against a hostile or careless local user: one row per defect of issue 11, each
measured on the binary in $HCG_SERVER_BIN (default: this checkout's) and the `hcg` client that
Python imports (it starts servers through `hcg.launcher`, so an older client-py needs that one
file copied in), so the same command gives the before and after figures:

    HCG_SERVER_BIN=old/hcg-server PYTHONPATH=old/client-py .venv/bin/python benchmarks/hardening.py
    .venv/bin/python benchmarks/hardening.py

Only flags every version has are used. Rows: another connection stepping and closing a pool;
the peak memory one small Render request costs; exits after SIGTERM right after ClosePool;
a new client beside 1100 silent sockets at the usual soft limit of 1024 open files, and the
server's CPU meanwhile; idle memory after fill/close cycles; how long a call and a rollout
wait on a frozen (SIGSTOPped) server.
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np

import hcg
from hcg import launcher

# $HCG_SERVER_BIN, else this checkout's build (not one on PATH: the figures are this code's).
BINARY = os.environ.get("HCG_SERVER_BIN", str(launcher.CHECKOUT_BINARY))


def start_server(*flags: str) -> launcher.Server:
    """`hcg-server serve FLAGS` on a free loopback port (hcg.launcher)."""
    return launcher.Server(*flags, binary=BINARY)


ZERO = np.zeros((1, 6), np.float32)


def status_mb(pid: int, key: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(key)


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def outcome(call) -> str:
    try:
        call()
        return "served"
    except hcg.HcgError as e:
        return e.code.name


def hijack() -> str:
    server = start_server("--threads", "2")
    try:
        owner, other = hcg.Client(server.address), hcg.Client(server.address)
        pool = owner.create_pool(1, seed=1, max_obstacles=1, image_size=64).pool_id
        owner.reset(pool)
        step = outcome(lambda: other.step(pool, ZERO))
        close = outcome(lambda: other.close_pool(pool))
        return f"id {pool[:16]}...: another connection's Step {step}, ClosePool {close}"
    finally:
        server.stop()


def render_peak(repeats: int) -> str:
    server = start_server("--threads", "2")
    try:
        with hcg.Client(server.address) as client:
            pool = client.create_pool(1, seed=1, max_obstacles=1, image_size=1024).pool_id
            client.reset(pool)
            before = status_mb(server.proc.pid, "VmHWM")
            result = outcome(lambda: client.render(pool, kinds=["depth"] * repeats))
            grew = status_mb(server.proc.pid, "VmHWM") - before
        return f"depth x {repeats} at 1024 px: {result}, peak memory +{grew:.0f} MB"
    finally:
        server.stop()


def sigterm_exits(trials: int) -> str:
    codes = []
    for trial in range(trials):
        server = start_server("--threads", "2")
        with hcg.Client(server.address) as client:
            pools = [client.create_pool(2, seed=trial, image_size=96).pool_id for _ in range(2)]
            for p in pools:
                client.reset(p)
                client.step(p, np.zeros((2, 6), np.float32))
            for p in pools:
                client.close_pool(p)
            codes.append(server.stop(timeout_s=30))
    bad = [c for c in codes if c != 0]
    return f"{len(bad)} of {trials} exits non-zero {sorted(set(bad)) or ''}".strip()


def silent_sockets(sockets: int) -> str:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    # The server starts with the usual soft limit; this process needs more for its sockets.
    resource.setrlimit(resource.RLIMIT_NOFILE, (1024, hard))
    server = start_server("--threads", "2")
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, sockets + 512), hard))
    host, port = server.address.rsplit(":", 1)
    socks = []
    try:
        for _ in range(sockets):
            socks.append(socket.create_connection((host, int(port)), timeout=5))
        time.sleep(1)
        before = cpu_s(server.proc.pid)
        started = time.monotonic()
        try:
            with hcg.Client(server.address, timeout_s=10) as client:
                client.info()
            joined = f"a new client served after {time.monotonic() - started:.1f} s"
        except hcg.HcgError:
            joined = "a new client locked out (10 s)"
        time.sleep(max(0.0, 3 - (time.monotonic() - started)))
        busy = (cpu_s(server.proc.pid) - before) / (time.monotonic() - started)
        return f"{sockets} silent sockets: {joined}; server CPU {100 * busy:.0f}%"
    finally:
        for s in socks:
            s.close()
        server.stop()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


def idle_memory(cycles: int) -> str:
    server = start_server("--threads", "2")
    pid = server.proc.pid
    try:
        fresh = status_mb(pid, "VmRSS")
        kinds = ("rgb", "depth", "labels", "overview")
        with hcg.Client(server.address) as client:
            for cycle in range(cycles):
                pools = [
                    client.create_pool(8, seed=10 * cycle + k, image_size=512, images=kinds)
                    for k in range(2)
                ]
                for p in pools:
                    client.reset(p.pool_id)
                    client.step(p.pool_id, np.zeros((8, 6), np.float32))
                for p in pools:
                    client.close_pool(p.pool_id)
        time.sleep(3)
        idle = status_mb(pid, "VmRSS")
        return f"fresh {fresh:.0f} MB, idle after {cycles} cycles {idle:.0f} MB"
    finally:
        server.stop()


def frozen_wait(cap_s: float) -> str:
    server = start_server("--threads", "2")
    waits = {}
    try:
        client = hcg.Client(server.address)
        client.info()

        def unary():
            started = time.monotonic()
            waits["info"] = f"{outcome(client.info)} after"
            waits["info"] += f" {time.monotonic() - started:.0f} s"

        def rollout():
            started = time.monotonic()
            result = outcome(lambda: list(client.rollout(range(200), num_envs=1)))
            waits["rollout"] = f"{result} after {time.monotonic() - started:.0f} s"

        threads = [threading.Thread(target=f, daemon=True) for f in (rollout, unary)]
        threads[0].start()
        time.sleep(2)
        os.kill(server.proc.pid, signal.SIGSTOP)
        time.sleep(0.5)
        threads[1].start()
        for t in threads:
            t.join(timeout=cap_s)
        for key in ("info", "rollout"):
            waits.setdefault(key, f"still waiting after {cap_s:.0f} s")
        return f"GetServerInfo {waits['info']}; Rollout {waits['rollout']}"
    finally:
        os.kill(server.proc.pid, signal.SIGCONT)
        server.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=40, help="SIGTERM trials")
    parser.add_argument("--repeats", type=int, default=100, help="depth kinds in one Render")
    parser.add_argument("--sockets", type=int, default=1100)
    parser.add_argument("--cycles", type=int, default=3)
    parser.add_argument("--frozen-cap-s", type=float, default=60.0)
    args = parser.parse_args()
    rows = [
        ("1 pool ownership", hijack),
        ("2 byte budgets", lambda: render_peak(args.repeats)),
        ("3 SIGTERM after ClosePool", lambda: sigterm_exits(args.trials)),
        ("4 silent connections", lambda: silent_sockets(args.sockets)),
        ("5 memory of closed pools", lambda: idle_memory(args.cycles)),
        ("5 frozen server (client)", lambda: frozen_wait(args.frozen_cap_s)),
    ]
    print(f"server {BINARY}, client {hcg.__file__}\n")
    print("| defect | measured |")
    print("|---|---|")
    for name, measure in rows:
        print(f"| {name} | {measure()} |", flush=True)


if __name__ == "__main__":
    main()
