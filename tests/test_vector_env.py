"""The gymnasium vector env against the real server: spaces, shapes, determinism, autoreset,
the stream versus unary paths, and pictures."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

import hcg
from hcg.v1 import sim_pb2 as pb


def random_actions(rng: np.random.Generator, n: int) -> np.ndarray:
    # Small moves, mostly toward the fingers, so episodes run several steps.
    a = rng.uniform(-1, 1, size=(n, 6)).astype(np.float32)
    a[:, :3] *= 0.02
    a[:, 2] = np.abs(a[:, 2])
    a[:, 3:] *= 0.1
    return a


def test_info_reports_the_obstacles_each_scene_holds(server):
    env = hcg.make_vec(server.address, 3, seed=11, min_obstacles=4, max_obstacles=4)
    mixed = hcg.make_vec(server.address, 4, seed=12, min_obstacles=0, max_obstacles=3)
    try:
        _, info = env.reset()
        assert info["num_obstacles"].tolist() == [4, 4, 4] and info["_num_obstacles"].all()
        _, _, _, _, info = env.step(np.zeros((3, 6), np.float32))
        assert info["num_obstacles"].tolist() == [4, 4, 4]
        # Drawn counts differ per scene and stay within the asked range.
        counts = [mixed.reset(seed=s)[1]["num_obstacles"] for s in (12, 40)]
        counts = np.concatenate(counts)
        assert counts.min() >= 0 and counts.max() <= 3 and len(set(counts.tolist())) > 1
    finally:
        env.close()
        mixed.close()


def test_reset_and_step_shapes_dtypes_and_spaces(server):
    env = hcg.make_vec(server.address, 3, seed=1, max_obstacles=3, num_points=1024)
    try:
        obs, info = env.reset()
        assert obs["points"].shape == (3, 1024, 4) and obs["points"].dtype == np.float32
        assert obs["joints"].shape == (3, 9) and obs["joints"].dtype == np.float32
        assert obs["remaining"].shape == (3, 1) and obs["remaining"].dtype == np.uint32
        assert env.observation_space.contains(obs)
        assert env.single_action_space.shape == (6,)
        assert np.isclose(env.single_action_space.high[0], 0.1)
        assert set(np.unique(obs["points"][..., 3])) <= {0.0, 1.0}
        # At most a quarter of the points are on the target (the default share).
        assert ((obs["points"][..., 3] == 0).sum(axis=1) <= 256).all()
        # A fresh episode: nothing has ended, every env was just reset.
        assert (info["episode_number"] == 1).all() and (info["step"] == 0).all()
        assert not info["success"].any() and (info["termination_name"] == "").all()
        assert info["was_reset"].all()
        obs, reward, terminated, truncated, info = env.step(
            random_actions(np.random.default_rng(0), 3)
        )
        assert reward.shape == (3,) and reward.dtype == np.float32
        assert terminated.dtype == bool and truncated.dtype == bool
        assert (info["step"] == 1).all() and (obs["remaining"] == 49).all()
        assert env.observation_space.contains(obs)
        assert not obs["points"].flags.writeable  # a view of the reply, not a copy
    finally:
        env.close()


def rollout(address: str, seed: int, steps: int, transport: str = "stream"):
    env = hcg.make_vec(address, 2, seed=seed, max_obstacles=3, transport=transport)
    rng = np.random.default_rng(123)
    out = []
    try:
        obs, _ = env.reset()
        out.append(obs["points"].copy())
        for _ in range(steps):
            obs, reward, term, trunc, info = env.step(random_actions(rng, 2))
            out.append(np.concatenate([obs["points"].ravel(), obs["joints"].ravel(), reward]))
    finally:
        env.close()
    return out


def test_same_seed_gives_bit_identical_rollouts_on_either_transport(server):
    a = rollout(server.address, seed=11, steps=6, transport="stream")
    b = rollout(server.address, seed=11, steps=6, transport="unary")
    for x, y in zip(a, b, strict=True):
        assert x.tobytes() == y.tobytes()
    c = rollout(server.address, seed=12, steps=0)
    assert c[0].tobytes() != a[0].tobytes()


def test_reset_seeds_choose_scenes_whatever_the_env(server):
    env = hcg.make_vec(server.address, 2, seed=0, max_obstacles=2)
    try:
        obs, info = env.reset(seed=[77, 77])
        assert (info["scene_seed"] == 77).all()
        assert obs["points"][0].tobytes() == obs["points"][1].tobytes()
        obs, info = env.reset(seed=5)
        assert info["scene_seed"].tolist() == [5, 6]
        _, info = env.reset(options={"reset_mask": np.array([False, True])})
        assert info["was_reset"].tolist() == [False, True]
    finally:
        env.close()


def test_episode_info_agrees_with_the_endings(server):
    """success, collision and done follow each env's termination, step by step, through
    episodes that end in different ways."""
    env = hcg.make_vec(server.address, 3, seed=8, max_obstacles=3, horizon=6)
    rng = np.random.default_rng(2)
    ended = set()
    try:
        env.reset()
        for t in range(14):
            grasp = np.array([t % 5 == 2, False, False])
            _, reward, term, trunc, info = env.step(random_actions(rng, 3), grasp=grasp)
            names = info["termination_name"]
            np.testing.assert_array_equal(info["success"], names == "success")
            np.testing.assert_array_equal(info["collision"], names == "collision")
            np.testing.assert_array_equal(term | trunc, names != "")
            np.testing.assert_array_equal(trunc, np.isin(names, ["timeout", "unstable"]))
            np.testing.assert_array_equal(reward, info["success"] * 1.0 - info["collision"])
            ended |= set(names[names != ""].tolist())
        # Env 0's early grasp fails; the others run into the 6-step horizon.
        assert {"failed_grasp", "timeout"} <= ended, ended
    finally:
        env.close()


def test_next_step_autoreset(server):
    env = hcg.make_vec(server.address, 2, seed=4, horizon=3, max_obstacles=2)
    try:
        env.reset()
        zeros = np.zeros((2, 6), np.float32)
        for _ in range(2):
            _, _, term, trunc, info = env.step(zeros)
            assert not (term | trunc).any()
        _, reward, term, trunc, info = env.step(zeros)
        assert trunc.all() and not term.any()
        assert info["termination_name"].tolist() == ["timeout", "timeout"]
        # The step after the end resets the env and ignores its action, even a huge one.
        obs, reward, term, trunc, info = env.step(np.full((2, 6), 5.0, np.float32))
        assert info["was_reset"].all() and (info["episode_number"] == 2).all()
        assert (info["step"] == 0).all() and (obs["remaining"] == 3).all()
        assert not (term | trunc).any() and (reward == 0).all()
        _, _, _, _, info = env.step(zeros)
        assert not info["was_reset"].any() and (info["step"] == 1).all()
    finally:
        env.close()


def test_pipelined_stream_matches_one_by_one_steps(server, client):
    pool = client.create_pool(2, seed=9, max_obstacles=2)
    other = client.create_pool(2, seed=9, max_obstacles=2)
    try:
        client.reset(pool.pool_id)
        client.reset(other.pool_id)
        rng = np.random.default_rng(5)
        actions = [random_actions(rng, 2) for _ in range(4)]
        stream = client.stream()
        for a in actions:  # all four in flight before the first reply is read
            stream.send(pool.pool_id, a)
        piped = [stream.recv() for _ in actions]
        stream.close()
        single = [client.step(other.pool_id, a) for a in actions]
        for p, s in zip(piped, single, strict=True):
            assert p.points.tobytes() == s.points.tobytes()
            assert p.info["step"].tolist() == s.info["step"].tolist()
    finally:
        client.close_pool(pool.pool_id)
        client.close_pool(other.pool_id)


def test_render_returns_pictures_that_agree_with_the_observation(server):
    env = hcg.make_vec(server.address, 2, seed=2, max_obstacles=3, image_size=96)
    try:
        env.reset()
        frames = env.render()  # one frame per env, as gymnasium's vector RecordVideo wants
        assert isinstance(frames, list) and len(frames) == 2
        rgb = np.stack(frames)
        assert rgb.shape == (2, 96, 96, 3) and rgb.dtype == np.uint8 and rgb.std() > 5
        assert rgb.tobytes() == env.render_images(("rgb",))["rgb"].tobytes()
        images = env.render_images(("depth", "labels", "overview"), env_ids=[1])
        depth, labels = images["depth"], images["labels"]
        assert depth.shape == (1, 96, 96) and depth.dtype == np.float32
        assert labels.shape == (1, 96, 96) and labels.dtype == np.uint8
        assert images["overview"].shape == (1, 96, 96, 3)
        target = labels[0] == 0
        assert target.sum() >= 5  # scenes are kept only when the target is in view
        assert (depth[0][target] > 0).all() and (depth[0][target] < 2).all()
    finally:
        env.close()


def test_grasp_on_request_and_info_fields(server):
    env = hcg.make_vec(server.address, 2, seed=6, max_obstacles=1, auto_reset=True)
    try:
        env.reset()
        _, _, term, trunc, info = env.step(
            np.zeros((2, 6), np.float32), grasp=np.array([True, False])
        )
        assert info["grasp_attempted"].tolist() == [True, False]
        # A grasp from the start pose, far above the target, cannot lift it.
        assert term[0] and info["termination_name"][0] == "failed_grasp"
        assert info["termination"][0] == pb.TERMINATION_FAILED_GRASP
    finally:
        env.close()


def test_cli_info(server):
    out = subprocess.run(
        [sys.executable, "-m", "hcg", "info", server.address],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "3.17.0" in out.stdout and "hcg.v1" in out.stdout
    # The joint ranges of assets/mjcf/panda.xml as the server compiled them, and the period.
    assert "0.15 s per step" in out.stdout
    assert "-3.0718..-0.0698" in out.stdout and "fingers 0..0.04, 0..0.04 m" in out.stdout
    assert "open of at most 256" in out.stdout  # sessions (--max-sessions)


def test_cli_render_writes_pngs(server, tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "hcg",
        "render",
        server.address,
        "--envs",
        "1",
        "--out",
        str(tmp_path),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["env0_depth.png", "env0_labels.png", "env0_overview.png", "env0_rgb.png"]
    assert all((tmp_path / p).read_bytes().startswith(b"\x89PNG") for p in pngs)


def test_cli_reports_an_absent_server():
    out = subprocess.run(
        [sys.executable, "-m", "hcg", "info", "127.0.0.1:1", "--timeout", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 1 and "no HCG server answered" in out.stderr


def test_images_with_every_observation(server):
    env = hcg.make_vec(
        server.address, 2, seed=3, max_obstacles=2, image_size=64, images=("depth", "labels", "rgb")
    )
    try:
        obs, info = env.reset()
        assert env.observation_space.contains(obs)
        assert obs["depth"].shape == (2, 64, 64) and obs["labels"].dtype == np.uint8
        assert obs["rgb"].shape == (2, 64, 64, 3)
        # The labels are the frame the cloud came from: its target pixels are the info's count.
        assert ((obs["labels"] == 0).sum(axis=(1, 2)) == info["target_pixels"]).all()
        obs, *_ = env.step(np.zeros((2, 6), np.float32))
        rendered = env.render_images(("depth", "rgb"))
        assert rendered["depth"].tobytes() == obs["depth"].tobytes()
        assert rendered["rgb"].tobytes() == obs["rgb"].tobytes()
    finally:
        env.close()


def test_render_draws_whole_frames_for_a_pool_that_streams_no_images(server):
    """A pool without depth or labels images leaves the table and floor out of its frames
    (they only feed the cloud); ``render`` still gives whole frames: the same depth bits and
    labels a pool streaming them observes on the same scenes, table included, and the same
    clouds."""
    kw = dict(seed=3, max_obstacles=2, image_size=64)
    streaming = hcg.make_vec(server.address, 2, images=("depth", "labels"), **kw)
    plain = hcg.make_vec(server.address, 2, **kw)
    try:
        for env in (streaming, plain):
            env.reset()
        action = np.full((2, 6), 0.01, np.float32)
        want, *_ = streaming.step(action)
        obs, *_ = plain.step(action)
        got = plain.render_images(("depth", "labels"))
        assert got["depth"].tobytes() == want["depth"].tobytes()
        assert got["labels"].tobytes() == want["labels"].tobytes()
        assert (got["labels"] == 3).any() and (got["depth"][got["labels"] == 3] > 0).any()
        assert obs["points"].tobytes() == want["points"].tobytes()
    finally:
        streaming.close()
        plain.close()


def test_env_client_needs_no_extra(server):
    """The light install path: `import hcg`, the vector env, the single env and gymnasium's
    registry with torch, h5py and imageio unimportable (as in a venv without the extras)."""
    code = f"""
import sys
for name in ("torch", "h5py", "imageio", "moviepy", "matplotlib"):
    sys.modules[name] = None  # any import of them raises ImportError
import gymnasium as gym
import numpy as np
import hcg
env = hcg.make_vec({server.address!r}, 2, seed=0, max_obstacles=1, num_points=64)
obs, info = env.reset(seed=3)
obs, *_ = env.step(np.zeros((2, 6), np.float32))
assert len(env.render()) == 2
env.close()
one = gym.make("hcg/PandaClutter-v0", address={server.address!r}, num_points=64)
one.reset(seed=3)
one.close()
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
