"""Limits in bytes: a reply's size and a pool's memory are estimated from the request's options
and refused before any work (the server's peak memory does not move), repeated image kinds and
seeds are refused, and the memory of closed pools goes back to the OS."""

from __future__ import annotations

import time
from pathlib import Path

import grpc
import numpy as np
import pytest

import hcg

ALL = ("rgb", "depth", "labels", "overview")


def status_mb(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM (the peak) of a process, in MB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024
    return out


def refusal(call) -> hcg.HcgError:
    with pytest.raises(hcg.HcgError) as e:
        call()
    return e.value


def test_over_budget_requests_are_refused_before_memory_grows(start_server):
    server = start_server("--threads", "2", "--max-reply-mb", "4", "--max-memory-mb", "400")
    pid = server.proc.pid
    with hcg.Client(server.address) as client:
        pool = client.create_pool(2, seed=1, max_obstacles=1, image_size=512).pool_id
        client.reset(pool)
        small = client.render(pool, kinds=("labels",))  # 2 x 512 x 512 bytes: within budget
        assert small["labels"].shape == (2, 512, 512)
        peak = status_mb(pid)["VmHWM"]
        # 2 envs x 512 px x (3 + 4 + 1 + 3) bytes = 5.5 MB: past the 4 MB reply limit.
        e = refusal(lambda: client.render(pool, kinds=ALL))
        assert e.code == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "--max-reply-mb" in e.message and "5.5 MB" in e.message, e.message
        # 128 envs at 1024 px: gigabytes, past the 400 MB memory budget (few points keep the
        # replies small).
        e = refusal(lambda: client.create_pool(128, image_size=1024, num_points=256))
        assert e.code == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "--max-memory-mb" in e.message and "of its 400 MB" in e.message, e.message
        # Depth with every step of 8 envs at 512 px: each reply 8 MB, past --max-reply-mb.
        e = refusal(lambda: client.create_pool(8, image_size=512, images=("depth",)))
        assert e.code == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "each Reset and Step reply" in e.message and "--max-reply-mb" in e.message
        after = status_mb(pid)["VmHWM"]
        assert after - peak < 8, (peak, after)  # the refused work would have taken gigabytes
        info = client.info()
        assert (info.max_reply_mb, info.max_memory_mb, info.pools_open) == (4, 400, 1)
        client.close_pool(pool)


def test_repeated_kinds_and_seeds_are_refused(client):
    pool = client.create_pool(1, seed=2, max_obstacles=1, image_size=64).pool_id
    client.reset(pool)
    e = refusal(lambda: client.render(pool, kinds=("depth", "rgb", "depth")))
    assert e.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "kinds" in e.message and "IMAGE_KIND_DEPTH is listed twice" in e.message
    e = refusal(lambda: list(client.rollout([4, 5, 4], num_envs=1, max_obstacles=0)))
    assert e.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "scene_seeds" in e.message and "seed 4 is listed twice" in e.message
    client.close_pool(pool)


def test_closed_pools_give_their_memory_back(start_server):
    server = start_server("--threads", "2")
    pid = server.proc.pid
    fresh = status_mb(pid)["VmRSS"]
    with hcg.Client(server.address) as client:
        for cycle in range(3):
            pools = [
                client.create_pool(8, seed=10 * cycle + k, image_size=512, images=ALL).pool_id
                for k in range(2)
            ]
            for p in pools:
                client.reset(p)
                client.step(p, np.zeros((8, 6), np.float32))
            full = status_mb(pid)["VmRSS"]
            for p in pools:
                client.close_pool(p)
        # Teardown runs on the simulation threads after ClosePool returns.
        deadline = time.monotonic() + 20
        while status_mb(pid)["VmRSS"] > 2 * fresh and time.monotonic() < deadline:
            time.sleep(0.2)
    idle = status_mb(pid)["VmRSS"]
    assert full > 4 * fresh, (fresh, full)  # the cycles did fill the server
    assert idle < 2 * fresh, f"idle {idle:.0f} MB after the cycles, {fresh:.0f} MB fresh"


def test_an_over_size_request_is_resource_exhausted(start_server):
    server = start_server("--max-request-mb", "1")
    with hcg.Client(server.address) as client:
        # 2.4 MB of actions: past the 1 MB request limit before anything reads them.
        e = refusal(lambda: client.step("pool-x", np.zeros((100_000, 6), np.float32)))
        assert e.code == grpc.StatusCode.RESOURCE_EXHAUSTED, e
        assert "too large" in e.message, e.message
        stream = client.stream()
        e = refusal(lambda: stream.step("pool-x", np.zeros((100_000, 6), np.float32)))
        assert e.code == grpc.StatusCode.RESOURCE_EXHAUSTED, e
        assert client.info().pools_open == 0
