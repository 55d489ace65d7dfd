"""The iteration-bounded expert is load-independent: the same scenes planned on an idle server
and on one squeezed onto a single core (every thread of it pinned to core 0, as
`taskset -c 0` would) beside busy loops pinned there too give identical plans, found flags and
action arrays bit for bit, and identical DART rollouts (whose replans start from perturbed
states). The wall-clock budget is what this replaces: where it binds, a loaded machine plans
less. The server's default budget is a count (GetServerInfo says which)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import hcg

SEEDS = list(range(40, 48))
SCENES = {"min_obstacles": 5, "max_obstacles": 7, "num_points": 256, "max_target_points": 64}
ROLLOUT_SEEDS = [60, 61, 62]
BUSY_LOOPS = 2


def plans_of(address: str) -> list[dict]:
    """The default planner's plans for every env of an 8-env pool on SEEDS."""
    with hcg.Client(address) as client:
        pool = client.create_pool(len(SEEDS), seed=0, auto_reset=False, **SCENES).pool_id
        try:
            client.reset(pool, seeds=SEEDS)
            return client.plan(pool)
        finally:
            client.close_pool(pool)


def rollouts_of(address: str) -> dict[int, dict]:
    """Perturbed expert episodes (replanned after every perturbed step) by scene seed."""
    with hcg.Client(address) as client:
        episodes = client.rollout(
            ROLLOUT_SEEDS, num_envs=3, perturb_probability=0.4, noise_seed=5, **SCENES
        )
        return {int(e["scene_seed"]): e for e in episodes}


def pin_to_core_0(pid: int) -> None:
    """Every thread of process ``pid`` onto core 0 (threads it starts later inherit it)."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        os.sched_setaffinity(int(tid), {0})


def busy_loops() -> list[subprocess.Popen]:
    """BUSY_LOOPS processes spinning on core 0 (``taskset -c 0`` where it is installed)."""
    loop = [sys.executable, "-c", "while True: pass"]
    prefix = ["taskset", "-c", "0"] if Path("/usr/bin/taskset").exists() else []
    procs = [subprocess.Popen(prefix + loop) for _ in range(BUSY_LOOPS)]
    for p in procs:
        os.sched_setaffinity(p.pid, {0})
    return procs


def same_plans(a: list[dict], b: list[dict]) -> None:
    assert [p["found"] for p in a] == [p["found"] for p in b]
    assert [p["failure"] for p in a] == [p["failure"] for p in b]
    for i, (p, q) in enumerate(zip(a, b, strict=True)):
        if p["found"]:
            for name in ("actions", "world_from_hand", "joint_path", "world_from_grasp"):
                np.testing.assert_array_equal(p[name], q[name], err_msg=f"env {i} {name}")


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs Linux CPU affinity")
def test_plans_are_the_same_alone_and_under_load_on_one_core(start_server):
    server = start_server("--threads", "2")
    with hcg.Client(server.address) as client:
        assert "planning_iterations" in client.capabilities()
        assert client.planner_budget() == {"planner": "iterations", "planning_iterations": 240}
        assert client.info().planning_iterations == 240
    alone = plans_of(server.address)
    assert sum(p["found"] for p in alone) >= 6, [p["failure"] for p in alone]
    alone_rollouts = rollouts_of(server.address)
    replans = sum(int(e["replans"]) for e in alone_rollouts.values())
    assert replans > 0, "no perturbed step was replanned"

    pin_to_core_0(server.pid)
    loops = busy_loops()
    try:
        assert os.sched_getaffinity(server.pid) == {0}
        loaded = plans_of(server.address)
        loaded_rollouts = rollouts_of(server.address)
    finally:
        for p in loops:
            p.kill()
        for p in loops:
            p.wait(timeout=10)
    same_plans(alone, loaded)
    assert sorted(loaded_rollouts) == ROLLOUT_SEEDS
    for seed, e in alone_rollouts.items():
        f = loaded_rollouts[seed]
        assert (e["failure"], e["termination"], e["replans"]) == (
            f["failure"],
            f["termination"],
            f["replans"],
        ), seed
        for name in ("expert_action", "executed_action", "expert_grasp", "ee_from_plan"):
            np.testing.assert_array_equal(e[name], f[name], err_msg=f"seed {seed} {name}")
