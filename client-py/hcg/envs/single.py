"""``HcgEnv``: one env as a ``gymnasium.Env`` (a pool of one on the server, no auto-reset), for
code written against single envs: ``gymnasium.make("hcg/PandaClutter-v0")``, gymnasium's
``check_env``, ``SyncVectorEnv``/``AsyncVectorEnv`` (``make_vec(...,
vectorization_mode="sync")``). For many envs ``HcgVectorEnv`` is faster: one call steps them
all.

Observation and action as one env of ``HcgVectorEnv`` (the same spaces, without the batch
dimension). Scenes follow gymnasium's seeding: ``reset(seed=s)`` gives scene ``s``; a reset
without a seed draws the scene's seed from ``np_random`` (seeded by the last seeded reset,
else by gymnasium from entropy), so the episodes after ``reset(seed=s)`` are the same every
time. ``info`` holds the episode's facts (``hcg.envs.info``) without the server's per-env
episode counter, which would make equal episodes look different.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from hcg.client.connection import Batch, Client
from hcg.envs import spaces
from hcg.envs.info import INFO_FIELDS, ends
from hcg.envs.vector import DEFAULT_ADDRESS, RENDER_FPS
from hcg.images import side_by_side

# Per-episode facts of a single env's info (the server's episode counter left out).
SINGLE_INFO = tuple(k for k in INFO_FIELDS if k != "episode_number")
SCENE_SEEDS = 2**63


class HcgEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(
        self,
        address: str = DEFAULT_ADDRESS,
        render_mode: str | None = None,
        render_kinds: tuple[str, ...] = ("rgb",),
        **options: Any,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if options.pop("auto_reset", False):
            raise ValueError("HcgEnv resets only when asked (reset()); use HcgVectorEnv")
        self.render_mode = render_mode
        self.render_kinds = tuple(render_kinds)
        self.client = Client(address)
        try:
            info = self.client.info()
            created = self.client.create_pool(1, auto_reset=False, **options)
        except BaseException:
            self.client.close()
            raise
        self.pool_id = created.pool_id
        self.pool_options = created.options
        self.intrinsics = {"fx": created.fx, "fy": created.fy, "cx": created.cx, "cy": created.cy}
        self.observation_space = spaces.observation_space(created.options)
        self.action_space = spaces.action_space(info)
        self.server_time_s = 0.0
        self._checked = False
        self._closed = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        scene = seed if seed is not None else int(self.np_random.integers(SCENE_SEEDS))
        batch = self.client.reset(self.pool_id, seeds=[scene])
        return self._obs(batch), self._info(batch)

    def step(self, action: np.ndarray, grasp: bool = False):
        """One control step; ``grasp`` asks the env to grasp now."""
        actions = np.asarray(action, dtype=np.float32).reshape(1, 6)
        batch = self.client.step(self.pool_id, actions, np.array([grasp]) if grasp else None)
        terminated, truncated = ends(batch)
        reward = float(batch.info["reward"][0])
        return self._obs(batch), reward, bool(terminated[0]), bool(truncated[0]), self._info(batch)

    def render(self) -> np.ndarray | None:
        """uint8 (H, W, 3): the ``render_kinds`` side by side (default the wrist camera)."""
        if self.render_mode is None:
            return None
        images = self.client.render(self.pool_id, kinds=self.render_kinds)
        return side_by_side([(kind, images[kind][0]) for kind in self.render_kinds])

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.client.close_pool(self.pool_id)
        except Exception:
            pass  # the server may already be gone, or have closed the idle pool
        self.client.close()

    def _obs(self, batch: Batch) -> dict[str, np.ndarray]:
        self.server_time_s = batch.server_time_s
        if not self._checked:
            spaces.check_batch(self.observation_space, batch, 1)
            self._checked = True
        obs = {
            "points": batch.points[0],
            "joints": batch.joints[0],
            "remaining": batch.remaining[0:1].reshape(()),
        }
        obs.update({kind: image[0] for kind, image in batch.images.items()})
        if batch.groups is not None:
            obs["groups"] = batch.groups[0]
        return obs

    @staticmethod
    def _info(batch: Batch) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key in SINGLE_INFO:
            value = batch.info[INFO_FIELDS[key]][0]
            out[key] = value.item() if np.ndim(value) == 0 else value
        return out
