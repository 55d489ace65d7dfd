"""MP4 videos of episodes: frames with a caption banner, written with imageio's ffmpeg plugin
(the ``video`` extra: ``imageio`` and ``imageio-ffmpeg``, which ships an ffmpeg binary, so
nothing else needs installing). ``record_episodes`` drives any policy on a vector env and keeps
each env's first episode; ``episode_frames`` lays one out: a frame per observation, the
outcome written on the last one and held for a second.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Banner colours: the task's outcomes, then anything else (timeouts, simulator failures).
OUTCOME_COLOURS = {
    "success": (40, 160, 70),
    "collision": (200, 50, 40),
    "failed_grasp": (210, 130, 20),
    "dropped": (210, 130, 20),
}
OTHER_COLOUR = (90, 90, 90)
RUNNING_COLOUR = (30, 30, 30)
BANNER_PX = 30  # two lines of text


@dataclass
class Episode:
    """One recorded episode: a frame per observation (the reset's and one per step)."""

    seed: int
    frames: list[np.ndarray] = field(default_factory=list)
    termination: str = ""
    reward: float = 0.0
    steps: int = 0


def record_episodes(
    env,
    act: Callable[[dict, dict, np.ndarray], tuple[np.ndarray, np.ndarray | None]],
    seeds: Sequence[int],
    begin: Callable[[np.ndarray], None] | None = None,
    max_steps: int | None = None,
) -> list[Episode]:
    """Env i of the vector ``env`` plays the scene ``seeds[i]`` to its end, its ``render()``
    frame kept after the reset and after every step. ``act(obs, info, active)`` gives
    (actions, grasp or None); ``begin(mask)`` is called on the reset (an agent's start)."""
    n = env.num_envs
    if len(seeds) != n:
        raise ValueError(f"{len(seeds)} seeds for {n} envs")
    horizon = max_steps or int(env.pool_options.horizon) + 1
    episodes = [Episode(int(s)) for s in seeds]
    obs, info = env.reset(seed=[int(s) for s in seeds])
    if begin is not None:
        begin(np.ones(n, bool))
    active = np.ones(n, bool)
    for i, frame in enumerate(env.render()):
        episodes[i].frames.append(frame)
    for _ in range(horizon):
        actions, grasp = act(obs, info, active)
        obs, reward, term, trunc, info = env.step(actions, grasp=grasp)
        frames = env.render()
        for i in np.flatnonzero(active):
            ep = episodes[i]
            ep.frames.append(frames[i])
            ep.reward += float(reward[i])
            ep.steps += 1
            if term[i] or trunc[i]:
                ep.termination = str(info["termination_name"][i])
                active[i] = False
        if not active.any():
            return episodes
    raise RuntimeError(
        f"episodes of seeds {[e.seed for e in episodes if not e.termination]} ran on"
    )


def caption(frame: np.ndarray, title: str, status: str, colour=RUNNING_COLOUR) -> np.ndarray:
    """``frame`` under a banner of ``BANNER_PX`` rows: ``title`` above ``status``."""
    from PIL import Image, ImageDraw, ImageFont

    w = frame.shape[1]
    banner = Image.new("RGB", (w, BANNER_PX), colour)
    draw = ImageDraw.Draw(banner)
    font = ImageFont.load_default(size=12)
    draw.text((4, 1), title, fill=(255, 255, 255), font=font)
    draw.text((4, 15), status, fill=(255, 255, 255), font=font)
    return np.concatenate([np.asarray(banner), np.asarray(frame, np.uint8)], axis=0)


def episode_frames(ep: Episode, title: str, fps: int) -> list[np.ndarray]:
    """The episode's frames captioned with ``title`` and the step; the last one with the
    outcome, held for ``fps`` frames (a second)."""
    out = [caption(f, title, f"scene {ep.seed}, step {t}") for t, f in enumerate(ep.frames)]
    end = f"scene {ep.seed}: {ep.termination or 'not ended'} after {ep.steps} steps"
    colour = OUTCOME_COLOURS.get(ep.termination, OTHER_COLOUR)
    last = caption(ep.frames[-1], title, end, colour)
    out[-1] = last
    return out + [last] * (fps - 1)


def write_mp4(path: str | Path, frames: Sequence[np.ndarray], fps: int) -> int:
    """Writes uint8 (H, W, 3) frames (even H and W) as H.264; returns the frame count. The file
    appears only when complete (written to a temporary name, then renamed)."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("no frames to write")
    h, w = frames[0].shape[:2]
    if h % 2 or w % 2:
        raise ValueError(f"frames must have even sides for H.264 (yuv420p), got {h} x {w}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.mp4")
    writer = imageio.get_writer(
        tmp,
        format="FFMPEG",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        macro_block_size=2,
        ffmpeg_log_level="error",
        quality=None,
        output_params=["-crf", "28", "-preset", "veryfast"],
    )
    try:
        for frame in frames:
            writer.append_data(np.ascontiguousarray(frame, dtype=np.uint8))
    finally:
        writer.close()
    os.replace(tmp, path)
    return len(frames)


def read_frames(path: str | Path) -> list[np.ndarray]:
    """Every decoded frame of a video file."""
    import imageio.v2 as imageio

    reader = imageio.get_reader(str(path), format="FFMPEG")
    try:
        return [frame for frame in reader]  # the reader's len() is inf: iterate, not list()
    finally:
        reader.close()
