"""The expert through the service: plans for envs of a pool, streamed rollouts with DART
perturbations, and `python -m hcg collect` writing (and resuming) a dataset."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import grpc
import numpy as np
import pytest

import hcg
from hcg.data import ExpertDataset
from hcg.poses import delta_between

# A wall-clock budget far beyond what one plan takes, where a test asks for the wall clock; the
# other plans use the server's default, iteration-bounded planner, whose plans do not depend
# on the machine's load.
BUDGET_S = 30.0


def test_plans_follow_to_a_grasp(server):
    env = hcg.make_vec(
        server.address, 2, seed=31, min_obstacles=2, max_obstacles=3, auto_reset=True
    )
    try:
        _, info = env.reset()
        plans = env.expert_plan()
        # The open-loop actions are the relative moves between consecutive plan poses.
        for p in plans:
            np.testing.assert_allclose(
                p["actions"][0],
                delta_between(
                    info["world_from_ee"][0 if p is plans[0] else 1], p["world_from_hand"][0]
                ),
                atol=1e-4,
            )
        assert [p["env_id"] for p in plans] == [0, 1]
        for p in plans:
            assert p["found"], p["failure"]
            k = p["actions"].shape[0]
            assert p["world_from_hand"].shape == (k, 4, 4) and p["actions"].dtype == np.float32
            assert p["joint_path"].shape[1] == 7
            np.testing.assert_allclose(p["world_from_hand"][-1], p["world_from_grasp"])
            # Wall time, so only its sign is certain (a found plan may overrun the budget by
            # the goal it was working on).
            assert np.isfinite(p["planning_time_s"]) and p["planning_time_s"] > 0
            assert p["goals"] >= 1
        # Closed loop: aim each step at the plan's next pose from where the hand really is,
        # then a grasp step.
        k = max(p["actions"].shape[0] for p in plans)
        ended = np.zeros(2, bool)
        success = np.zeros(2, bool)
        world_from_ee = info["world_from_ee"]
        for t in range(k + 1):
            actions = np.zeros((2, 6), np.float32)
            grasp = np.zeros(2, bool)
            for i, p in enumerate(plans):
                if t < p["actions"].shape[0]:
                    actions[i] = delta_between(world_from_ee[i], p["world_from_hand"][t])
                elif t == p["actions"].shape[0]:
                    grasp[i] = True
            _, _, term, trunc, info = env.step(actions, grasp=grasp)
            world_from_ee = info["world_from_ee"]
            newly = (term | trunc) & ~ended
            success |= newly & info["success"]
            assert not (newly & info["collision"]).any(), "the expert's plan collided"
            ended |= term | trunc
        assert ended.all() and success.any()
    finally:
        env.close()


def turned(world_from_hand: np.ndarray, axis: int, rad: float) -> np.ndarray:
    """The pose turned by ``rad`` about its own x, y or z axis (0, 1, 2)."""
    c, s = np.cos(rad), np.sin(rad)
    i, j = [k for k in range(3) if k != axis]
    turn = np.eye(4)
    turn[[i, i, j, j], [i, j, i, j]] = [c, -s, s, c]
    return world_from_hand @ turn


def test_plan_corridor_decides_straight_on_or_back(server):
    """A hand on the approach, two steps before the grasp, tilted 0.4 rad about its y axis
    (outside the default 0.25 rad corridor, inside a 0.6 rad one): the default expert backs
    off to the standoff, the widened one goes straight on to the grasp."""
    env = hcg.make_vec(server.address, 1, seed=5, min_obstacles=1, max_obstacles=2)
    try:
        _, info = env.reset(seed=[41])
        plan = env.expert_plan()[0]
        assert plan["found"], plan["failure"]
        poses, grasp = plan["world_from_hand"], plan["world_from_grasp"][:3, 3]
        assert len(poses) >= 4
        # Along the plan to two approach steps before the grasp, then tilted.
        for target in [*poses[:-2], turned(poses[-3], 1, 0.2), turned(poses[-3], 1, 0.4)]:
            _, _, term, trunc, info = env.step(
                delta_between(info["world_from_ee"][0], target)[None]
            )
            assert not (term | trunc).any()
        hand = info["world_from_ee"][0][:3, 3]
        back = env.expert_plan()[0]
        on = env.expert_plan(approach_rad=0.6)[0]
        assert back["found"] and on["found"]
        for p in (back, on):  # the same grasp: only the way there differs
            np.testing.assert_allclose(p["world_from_grasp"][:3, 3], grasp, atol=1e-3)
        # Back off: out to the standoff first (about 8 cm behind the grasp).
        out = [np.linalg.norm(p[:3, 3] - grasp) for p in back["world_from_hand"]]
        assert out[0] > np.linalg.norm(hand - grasp) and max(out) > 0.07
        # Straight on: every pose nearer the grasp than the one before, a few steps in all.
        on_way = [np.linalg.norm(hand - grasp)] + [
            np.linalg.norm(p[:3, 3] - grasp) for p in on["world_from_hand"]
        ]
        assert np.all(np.diff(on_way) < 0) and len(on_way) - 1 <= 4
    finally:
        env.close()


def test_plan_errors(client):
    with pytest.raises(hcg.HcgError) as e:
        client.plan("pool-0-nope")
    assert e.value.code == grpc.StatusCode.NOT_FOUND
    pool = client.create_pool(1, max_obstacles=1).pool_id
    try:
        with pytest.raises(hcg.HcgError) as e:
            client.plan(pool)
        assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION and "Reset" in e.value.message
        client.reset(pool)
        with pytest.raises(hcg.HcgError) as e:
            client.plan(pool, time_budget_s=-1)
        assert (
            e.value.code == grpc.StatusCode.INVALID_ARGUMENT and "time_budget_s" in e.value.message
        )
        for kwargs, field in [
            ({"approach_rad": -0.1}, "approach_rad"),
            ({"approach_rad": float("nan")}, "approach_rad"),
            ({"approach_lateral_m": 0.5}, "approach_lateral_m"),
            ({"planning_iterations": 0}, "planning_iterations"),
            ({"planning_iterations": 481}, "planning_iterations"),
            ({"planning_iterations": 2**32 - 1}, "planning_iterations"),
            ({"planning_iterations": 0, "time_budget_s": 1.0}, "planning_iterations"),
        ]:
            with pytest.raises(hcg.HcgError) as e:
                client.plan(pool, **kwargs)
            assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and field in e.value.message
        with pytest.raises(hcg.HcgError) as e:
            client.plan(pool, env_ids=[3])
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
        # Each budget alone, and both: the wall clock and a count of CHOMP iterations.
        assert client.plan(pool, time_budget_s=BUDGET_S)[0]["found"]
        assert client.plan(pool, planning_iterations=480)[0]["found"]
        assert client.plan(pool, planning_iterations=240, time_budget_s=BUDGET_S)[0]["found"]
    finally:
        client.close_pool(pool)


def test_rollouts_stream_labelled_perturbed_episodes(client):
    seeds = [11, 12, 13]
    episodes = list(
        client.rollout(
            seeds,
            num_envs=2,
            perturb_probability=0.4,
            noise_seed=3,
            max_obstacles=3,
            num_points=512,
        )
    )
    assert sorted(e["scene_seed"] for e in episodes) == seeds
    perturbed = 0
    for e in episodes:
        if e["failure"]:
            continue
        t = e["steps"]
        assert e["points"].shape == (t, 512, 4) and e["joints"].shape == (t, 9)
        for name in ("expert_action", "expert_goal", "executed_action"):
            assert e[name].shape == (t, 6)
        assert e["done"][-1] and not e["done"][:-1].any()
        assert e["ee_from_plan"].shape[:2] == (t, int(e["plan_length"].max()))
        diff = np.abs(e["executed_action"] - e["expert_action"]).max(axis=1) > 0
        assert (diff == e["perturbed"]).all()
        perturbed += int(e["perturbed"].sum())
        assert e["termination"] in {"success", "failed_grasp", "collision", "dropped", "timeout"}
    assert perturbed > 0


def test_rollout_errors(client):
    for kwargs, field in [
        ({"perturb_probability": 2.0}, "perturb_probability"),
        ({"perturb_translation_m": 0.5}, "perturb_translation_m"),
        ({"max_obstacles": 11}, "max_obstacles"),
        ({"planning_iterations": 0}, "planning_iterations"),
        ({"planning_iterations": 10_000}, "planning_iterations"),
        ({"time_budget_s": 0.0}, "time_budget_s"),
    ]:
        with pytest.raises(hcg.HcgError) as e:
            list(client.rollout([1], **kwargs))
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and field in e.value.message
    with pytest.raises(hcg.HcgError) as e:
        list(client.rollout([]))
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and "scene_seeds" in e.value.message


def collect(address, out, scenes, *extra):
    cmd = [
        sys.executable,
        "-m",
        "hcg",
        "collect",
        address,
        "--out",
        str(out),
        "--scenes",
        str(scenes),
    ]
    cmd += ["--envs", "2", "--obstacles", "2", "--num-points", "256", "--chunk", "1", *extra]
    return cmd


def test_collect_writes_resumes_and_never_duplicates(server, tmp_path):
    out = tmp_path / "data"
    first = subprocess.run(
        collect(server.address, out, 3, "--perturb", "0.2"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert first.returncode == 0, first.stderr
    # Interrupt a longer collection after its first new chunk, then resume it.
    proc = subprocess.Popen(
        collect(server.address, out, 8, "--perturb", "0.2"), stderr=subprocess.DEVNULL
    )
    index = out / "episodes.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(index.read_text().splitlines()) < 4:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    resumed = subprocess.run(
        collect(server.address, out, 8, "--perturb", "0.2"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr
    seeds = [json.loads(line)["scene_seed"] for line in index.read_text().splitlines()]
    assert sorted(seeds) == list(range(8)), seeds
    meta = json.loads((out / "meta.json").read_text())
    assert meta["format"] == "hcg-expert-v1" and meta["rollout"]["perturb_probability"] == 0.2
    # Collected by the server's default, iteration-bounded expert, and recorded so.
    assert meta["planner"] == {"planner": "iterations", "planning_iterations": 240}
    assert meta["mujoco_version"] == "3.17.0"
    data = ExpertDataset(out)
    assert len(data) >= 6
    ep = data.episode(0)
    assert ep["points"].shape[1:] == (256, 4) and ep["done"][-1]
    # Other settings in the same folder are refused, not mixed in.
    other = subprocess.run(
        collect(server.address, out, 8, "--perturb", "0.5"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert other.returncode == 1 and "other rollout" in other.stderr
    # More seeds planned by another planner (the wall clock) are refused too.
    clock = subprocess.run(
        collect(server.address, out, 9, "--perturb", "0.2", "--budget", "1"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert clock.returncode == 1 and "planned by" in clock.stderr, clock.stderr


def test_grasp_trigger_off_grasps_only_on_request(server):
    """With ``grasp_trigger_points=0`` the expert's plan followed to its grasp pose, without a
    grasp request, never closes the gripper; with the default trigger the same path grasps."""
    ends = {}
    for trigger in (None, 0):
        env = hcg.make_vec(
            server.address,
            2,
            seed=31,
            min_obstacles=2,
            max_obstacles=3,
            grasp_trigger_points=trigger,
        )
        try:
            assert env.pool_options.grasp_trigger_points == (30 if trigger is None else 0)
            _, info = env.reset()
            plans = env.expert_plan()
            assert all(p["found"] for p in plans)
            k = max(p["actions"].shape[0] for p in plans)
            names = [""] * 2
            for t in range(k + 3):  # to the grasp pose, then hold there
                actions = np.zeros((2, 6), np.float32)
                for i, p in enumerate(plans):
                    target = p["world_from_hand"][min(t, p["actions"].shape[0] - 1)]
                    actions[i] = delta_between(info["world_from_ee"][i], target)
                _, _, term, trunc, info = env.step(actions)
                for i in np.flatnonzero((term | trunc) & np.array([n == "" for n in names])):
                    names[i] = str(info["termination_name"][i])
            ends[trigger] = names
        finally:
            env.close()
    assert any(n in ("success", "failed_grasp") for n in ends[None]), ends
    assert not any(n in ("success", "failed_grasp") for n in ends[0]), ends
