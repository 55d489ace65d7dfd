"""gymnasium's own wrappers, registry and env checker on the real server: each wrapper runs
episodes to their end and reports what the env itself reported (returns, lengths, endings);
``gymnasium.make`` passes ``check_env``; RecordVideo writes an MP4 with a frame per step."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import vector as wrappers

import hcg
from hcg.client.connection import Batch
from hcg.envs.info import INFO_KEYS, ends
from hcg.v1 import sim_pb2 as pb

# Small, fast scenes. Pushing the hand toward its fingers ends seed 12 in a success and seed 13
# in a collision within 8 steps (the server is deterministic), so returns are +1 and -1.
OPTIONS = {"max_obstacles": 3, "num_points": 256}
SEEDS = [12, 13]
FORWARD = np.array([0, 0, 0.1, 0, 0, 0], np.float32)


def forward(num_envs: int) -> np.ndarray:
    return np.tile(FORWARD, (num_envs, 1))


def run_until_ended(env, episodes: int, max_steps: int = 120):
    """Steps ``env`` forward until every env has ended ``episodes`` episodes; returns per env
    the list of (own return, own length, step's info) at each end, computed from the raw
    step results, and every step's (terminated | truncated, info)."""
    n = env.num_envs
    own_return, own_length = np.zeros(n), np.zeros(n, int)
    was_done = np.zeros(n, bool)
    ended: list[list[tuple]] = [[] for _ in range(n)]
    steps = []
    for _ in range(max_steps):
        obs, reward, term, trunc, info = env.step(forward(n))
        # Next-step autoreset: the step after an end is the next episode's reset, not a step.
        own_return[was_done], own_length[was_done] = 0.0, 0
        own_return[~was_done] += reward[~was_done]
        own_length[~was_done] += 1
        done = term | trunc
        steps.append((done, info))
        for i in np.flatnonzero(done):
            ended[i].append((own_return[i], own_length[i], info))
        was_done = done
        if min(len(e) for e in ended) >= episodes:
            return ended, steps
    raise AssertionError(f"episodes did not end within {max_steps} steps: {ended}")


def test_record_episode_statistics_matches_the_env(server):
    env = wrappers.RecordEpisodeStatistics(hcg.make_vec(server.address, 2, seed=0, **OPTIONS))
    try:
        env.reset(seed=SEEDS)
        ended, steps = run_until_ended(env, episodes=2)
        for done, info in steps:
            assert ("episode" in info) == done.any()
            if done.any():
                np.testing.assert_array_equal(info["_episode"], done)
        returns = set()
        for i, per_env in enumerate(ended):
            for own_return, own_length, info in per_env:
                assert info["episode"]["r"][i] == own_return
                # The wrapper's length is the env's own step count of the episode.
                assert info["episode"]["l"][i] == own_length == info["step"][i]
                assert info["episode_number"][i] >= 1
                returns.add(float(own_return))
        assert {1.0, -1.0} <= returns, returns
        assert len(env.return_queue) == sum(len(e) for e in ended)
    finally:
        env.close()


def test_dict_info_to_list_gives_each_env_its_own_info(server):
    env = wrappers.DictInfoToList(
        wrappers.RecordEpisodeStatistics(hcg.make_vec(server.address, 2, seed=0, **OPTIONS))
    )
    try:
        _, infos = env.reset(seed=SEEDS)
        assert isinstance(infos, list) and len(infos) == 2
        assert [d["scene_seed"] for d in infos] == SEEDS
        assert all(set(d) == set(INFO_KEYS) for d in infos)
        ended, _ = run_until_ended(env, episodes=1)
        names = set()
        for i, per_env in enumerate(ended):
            own_return, own_length, infos = per_env[0]
            mine = infos[i]
            assert mine["episode"]["r"] == own_return and mine["episode"]["l"] == own_length
            assert mine["step"] == own_length
            assert mine["world_from_ee"].shape == (4, 4)
            names.add(str(mine["termination_name"]))
        assert names == {"success", "collision"}
    finally:
        env.close()


def test_normalize_observation_on_the_joints(server):
    """NormalizeObservation needs a Box: the joints, picked and flattened by gymnasium's own
    observation wrappers. It normalises by the running mean and variance of the raw joints,
    which a second, unwrapped env on the same scenes and actions gives."""

    def joints_of(env) -> list[np.ndarray]:
        obs, _ = env.reset(seed=SEEDS)
        seen = [obs["joints"].copy() if isinstance(obs, dict) else obs.copy()]
        for _ in range(3):
            obs, *_ = env.step(forward(2) * 0.2)
            seen.append(obs["joints"].copy() if isinstance(obs, dict) else obs.copy())
        env.close()
        return seen

    raw = joints_of(hcg.make_vec(server.address, 2, seed=0, **OPTIONS))
    picked = wrappers.FlattenObservation(
        wrappers.FilterObservation(hcg.make_vec(server.address, 2, seed=0, **OPTIONS), ["joints"])
    )
    env = wrappers.NormalizeObservation(picked)
    normed = joints_of(env)
    assert normed[-1].shape == (2, 9) and normed[-1].dtype == np.float32
    every = np.concatenate(raw)
    mean, var = every.mean(axis=0), every.var(axis=0)
    # gymnasium's running statistics start from a prior of weight 1e-4 (mean 0, variance 1).
    np.testing.assert_allclose(env.obs_rms.mean, mean, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(env.obs_rms.var, var, rtol=1e-2, atol=1e-4)
    want = (raw[-1] - env.obs_rms.mean) / np.sqrt(env.obs_rms.var + env.epsilon)
    np.testing.assert_allclose(normed[-1], want, rtol=1e-4, atol=1e-4)
    assert np.abs(normed[-1][:, :7]).max() > 0.5  # the arm joints moved: not all zeros


def test_record_video_writes_a_frame_per_step(server, tmp_path):
    from hcg.video import read_frames

    env = hcg.make_vec(
        server.address, 2, seed=0, image_size=64, render_kinds=("rgb", "overview"), **OPTIONS
    )
    assert env.metadata["render_fps"] > 0
    folder = tmp_path / "videos"
    env = wrappers.RecordVideo(env, str(folder), episode_trigger=lambda e: e == 0)
    try:
        env.reset(seed=SEEDS)
        ended, _ = run_until_ended(env, episodes=1)
        length = ended[0][0][1]
        env.step(forward(2))  # env 0's next episode begins: the first video is written
    finally:
        env.close()
    video = folder / "rl-video-episode-0.mp4"
    assert video.is_file()
    frames = read_frames(video)
    # The reset's frame and one per step; two envs of (64, 64 + 64) side by side.
    assert len(frames) == 1 + length
    assert frames[0].shape == (64, 256, 3)


def test_make_vec_by_id_in_every_vectorization_mode(server):
    got = {}
    for mode in ("vector_entry_point", "sync"):
        env = gym.make_vec(
            hcg.ENV_ID, num_envs=2, vectorization_mode=mode, address=server.address, **OPTIONS
        )
        try:
            assert env.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
            obs, info = env.reset(seed=SEEDS)
            assert env.observation_space.contains(obs)
            _, reward, term, trunc, info = env.step(forward(2))
            got[mode] = (obs["points"].copy(), reward, term, trunc, info["step"])
        finally:
            env.close()
    one, other = got["vector_entry_point"], got["sync"]
    # The same scenes either way: env i of reset(seed=s) gets scene s + i.
    assert one[0].tobytes() == other[0].tobytes()
    for a, b in zip(one[1:], other[1:], strict=True):
        np.testing.assert_array_equal(a, b)


def test_gymnasium_make_passes_the_env_checker(server):
    env = gym.make(hcg.ENV_ID, address=server.address, horizon=8, **OPTIONS)
    try:
        assert isinstance(env.unwrapped, hcg.HcgEnv)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
        # The only warnings: point coordinates are unbounded (hcg.envs.spaces says why); the
        # joints are bounded by the server's joint ranges.
        other = [str(w.message) for w in caught if "infinity" not in str(w.message)]
        assert not other, other
        obs, info = env.reset(seed=SEEDS[0])
        assert info["scene_seed"] == SEEDS[0] and "episode_number" not in info
        for _ in range(8):
            obs, reward, terminated, truncated, info = env.step(FORWARD)
            if terminated or truncated:
                break
        assert terminated and reward == 1.0 and info["termination_name"] == "success"
    finally:
        env.close()


def test_unstable_is_a_truncation_and_the_task_outcomes_terminate():
    codes = np.array(
        [
            pb.TERMINATION_UNSPECIFIED,
            pb.TERMINATION_SUCCESS,
            pb.TERMINATION_COLLISION,
            pb.TERMINATION_DROPPED,
            pb.TERMINATION_FAILED_GRASP,
            pb.TERMINATION_TIMEOUT,
            pb.TERMINATION_UNSTABLE,
        ],
        np.uint8,
    )
    done = codes != pb.TERMINATION_UNSPECIFIED
    batch = Batch(
        points=np.zeros((7, 1, 4), np.float32),
        joints=np.zeros((7, 9), np.float32),
        remaining=np.zeros(7, np.uint32),
        info={"done": done, "termination": codes},
        server_time_s=0.0,
        images={},
    )
    terminated, truncated = ends(batch)
    assert terminated.tolist() == [False, True, True, True, True, False, False]
    assert truncated.tolist() == [False, False, False, False, False, True, True]


def test_spaces_of_a_server_older_than_the_joint_ranges():
    """A 0.3.0 server sends no joint ranges and no control period: the joints are unbounded,
    with a warning that says so, and videos play at 8 fps; a server's period picks the power
    of two nearest its rate."""
    from hcg.envs import spaces

    old = pb.GetServerInfoResponse(server_version="0.3.0")
    with pytest.warns(UserWarning, match="no joint ranges"):
        joints = spaces.joints_space(old)
    assert not joints.is_bounded() and joints.shape == (9,)
    assert spaces.render_fps(old, 8) == 8
    periods = {0.15: 8, 0.1: 8, 0.05: 16, 0.25: 4, 1.0: 1, 5.0: 1}
    for period, fps in periods.items():
        assert spaces.render_fps(pb.GetServerInfoResponse(control_period_s=period), 8) == fps
    new = pb.GetServerInfoResponse(joint_lower=[-1.0] * 9, joint_upper=[1.0] * 9)
    bounded = spaces.joints_space(new)
    np.testing.assert_allclose(bounded.high, 1.0 + spaces.JOINT_SLACK, rtol=1e-6)
