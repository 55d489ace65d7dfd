"""Hindsight grasp labels (ProbeGrasp, RolloutRequest.probe_grasps; capability ``grasp_probe``)
against the real server: a probe says what a grasp asked at that step ends in, and the env goes
on as if never probed; a probed expert rollout's label at its grasp step is the episode's own
ending; DAgger's probed rounds store the labels in the dataset. See
docs/server.md#grasp-probes."""

from __future__ import annotations

import numpy as np
import pytest

import hcg

OPTIONS = {
    "max_obstacles": 2,
    "num_points": 512,
    "max_target_points": 128,
    "grasp_trigger_points": 0,
}


def toward_target(obs: dict) -> np.ndarray:
    """Steps toward the target cloud's centroid in the hand frame (what descend_policy does)."""
    pts = obs["points"]
    out = np.zeros((len(pts), 6), np.float32)
    for i, p in enumerate(pts):
        target = p[p[:, 3] > 0.5, :3]
        if len(target):
            out[i, :3] = np.clip(target.mean(0) - [0.0, 0.0, 0.1], -0.04, 0.04)
    return out


def test_a_probe_is_the_asked_grasp_and_changes_nothing(server):
    probed = hcg.make_vec(server.address, 2, seed=11, **OPTIONS)
    plain = hcg.make_vec(server.address, 2, seed=11, **OPTIONS)
    asked = hcg.make_vec(server.address, 1, seed=11, **OPTIONS)
    try:
        assert "grasp_probe" in probed.client.capabilities()
        obs, _ = probed.reset(seed=[11, 12])
        plain.reset(seed=[11, 12])
        asked.reset(seed=[11])
        outcomes = []
        for _ in range(12):
            probe = probed.probe_grasp()
            assert probe["env_ids"].tolist() == [0, 1]
            # The same state, grasped for real in another env.
            asked.restore_state(probed.save_state(env_ids=[0]))
            _, reward, term, _, info = asked.step(np.zeros((1, 6), np.float32), grasp=[True])
            assert term[0] and info["grasp_attempted"][0]
            assert bool(probe["success"][0]) == bool(info["success"][0])
            assert probe["termination"][0] == info["termination_name"][0]
            assert np.float32(probe["lifted_m"][0]) == np.float32(info["lifted_m"][0])
            outcomes.append(str(probe["termination"][0]))
            actions = toward_target(obs)
            obs, _, term_p, trunc_p, _ = probed.step(actions)
            obs_plain, _, _, _, _ = plain.step(actions)
            for key in ("points", "joints"):
                assert np.array_equal(obs[key], obs_plain[key]), f"probing changed {key}"
            if (term_p | trunc_p).any():
                break
        assert set(outcomes) <= {"success", "failed_grasp", "unstable"}
    finally:
        for env in (probed, plain, asked):
            env.close()


def test_a_probed_rollout_labels_its_grasp_step_with_its_ending(client):
    episodes = list(
        client.rollout([3, 4, 5], num_envs=3, probe_grasps=True, planning_iterations=60, **OPTIONS)
    )
    grasped = 0
    for ep in episodes:
        if ep["steps"] == 0:
            continue
        closure = ep["closure_success"]
        assert closure.shape == (ep["steps"],) and closure.dtype == bool
        at = np.flatnonzero(ep["expert_grasp"])
        if len(at):
            # The expert's grasp step is a grasp asked from that state: the probe's outcome.
            grasped += 1
            assert bool(closure[at[-1]]) == (ep["termination"] == "success"), ep["termination"]
    assert grasped > 0
    plain = next(iter(client.rollout([3], num_envs=1, planning_iterations=60, **OPTIONS)))
    assert "closure_success" not in plain


def test_an_ended_episode_is_refused_with_a_clear_status(client):
    pool = client.create_pool(1, seed=2, **OPTIONS).pool_id
    client.reset(pool)
    client.step(pool, np.zeros((1, 6), np.float32), np.array([True]))
    with pytest.raises(hcg.HcgError) as e:
        client.probe_grasp(pool)
    assert "episode" in str(e.value).lower(), str(e.value)
