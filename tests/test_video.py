"""Videos of episodes on the real server (``hcg.video``): a frame per observation, the outcome
held at the end, an MP4 that decodes to exactly those frames and pictures."""

from __future__ import annotations

import imageio_ffmpeg  # noqa: F401  (the video extra; setup.sh installs it)
import numpy as np
import pytest

import hcg
from hcg.envs.vector import RENDER_FPS  # noqa: E402
from hcg.video import BANNER_PX, episode_frames, read_frames, record_episodes, write_mp4  # noqa: E402

FORWARD = np.array([0, 0, 0.1, 0, 0, 0], np.float32)


def small_env(server):
    """Two small envs (3 obstacles at most, 64 px) with wrist and overview pictures."""
    return hcg.make_vec(
        server.address,
        2,
        seed=0,
        max_obstacles=3,
        num_points=256,
        image_size=64,
        render_kinds=("rgb", "overview"),
    )


def test_recorded_episodes_decode_to_their_frames(server, tmp_path):
    env = small_env(server)
    try:
        episodes = record_episodes(
            env, lambda obs, info, active: (np.tile(FORWARD, (2, 1)), None), [12, 13]
        )
    finally:
        env.close()
    for ep in episodes:
        assert ep.termination in ("success", "collision", "failed_grasp", "timeout")
        assert len(ep.frames) == ep.steps + 1  # the reset's frame and one per step
        assert ep.frames[0].shape == (64, 128, 3)
    assert {ep.reward for ep in episodes} == {1.0, -1.0}  # seed 12 succeeds, 13 collides
    frames = [f for ep in episodes for f in episode_frames(ep, "forward", RENDER_FPS)]
    assert len(frames) == sum(ep.steps + RENDER_FPS for ep in episodes)
    path = tmp_path / "forward.mp4"
    assert write_mp4(path, frames, RENDER_FPS) == len(frames)
    decoded = read_frames(path)
    assert len(decoded) == len(frames)
    assert decoded[0].shape == (64 + BANNER_PX, 128, 3)
    # H.264 is lossy: the pictures agree on average, the banner's colour says the outcome.
    error = np.mean(
        [np.abs(a.astype(int) - b).mean() for a, b in zip(decoded, frames, strict=True)]
    )
    assert error < 6, error
    last_banner = decoded[episodes[0].steps + RENDER_FPS - 1][2 : BANNER_PX - 2, -8:].mean(
        axis=(0, 1)
    )
    want = (40, 160, 70) if episodes[0].termination == "success" else (200, 50, 40)
    assert np.abs(last_banner - want).max() < 25, last_banner
    assert not list(tmp_path.glob("*.tmp.mp4"))


def test_write_refuses_odd_sides(tmp_path):
    with pytest.raises(ValueError, match="even"):
        write_mp4(tmp_path / "x.mp4", [np.zeros((5, 8, 3), np.uint8)], RENDER_FPS)
    assert not (tmp_path / "x.mp4").exists()


def test_videos_written_beside_an_open_stream_leave_it_working(server, tmp_path):
    """``eval`` writes each row's MP4 (ffmpeg, a subprocess) while that row's vector env still
    streams. With grpcio's fork handlers on, its default, the stream's epoll descriptor and
    ffmpeg's pipe broke within a few dozen such writes (EBADF, then a broken pipe);
    ``import hcg`` turns the handlers off, as gRPC advises for fork + exec."""
    env = small_env(server)
    still = [np.zeros((16, 16, 3), np.uint8)] * 4
    try:
        env.reset(seed=[12, 13])
        for k in range(40):
            env.render()
            assert write_mp4(tmp_path / f"clip{k % 2}.mp4", still, RENDER_FPS) == 4
            obs, reward, term, trunc, info = env.step(np.zeros((2, 6), np.float32))
            assert np.isfinite(obs["points"]).all()
            if (term | trunc).any():
                env.reset(seed=[12, 13])
    finally:
        env.close()
