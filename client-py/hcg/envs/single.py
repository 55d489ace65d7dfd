"""``HcgEnv``: one env as a ``gymnasium.Env`` (a pool of one on the server, no auto-reset), for
code written against single envs: ``gymnasium.make("hcg/PandaClutter-v0")``, gymnasium's
``check_env``, Stable-Baselines3 (docs/envs.md#stable-baselines3), ``SyncVectorEnv``/
``AsyncVectorEnv`` (``make_vec(..., vectorization_mode="sync")``). For many envs
``HcgVectorEnv`` is faster: one call steps them all.

A thin view of a one-env ``HcgVectorEnv`` (``pool``): the same connection, pool, spaces
(without the batch dimension), observation check, decoding and close; only the pool resets
when asked instead of on the step after an end. Scenes follow gymnasium's seeding:
``reset(seed=s)`` gives scene ``s``; a reset without a seed draws the scene's seed from
``np_random`` (seeded by the last seeded reset, else by gymnasium from entropy), so the
episodes after ``reset(seed=s)`` are the same every time. ``info`` holds the episode's facts
(``hcg.envs.info``) without the server's per-env episode counter, which would make equal
episodes look different.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from hcg.client.connection import Client
from hcg.envs.info import INFO_KEYS
from hcg.envs.vector import DEFAULT_ADDRESS, RENDER_FPS, HcgVectorEnv

# Per-episode facts of a single env's info (the server's episode counter left out).
SINGLE_INFO = tuple(k for k in INFO_KEYS if k != "episode_number")
SCENE_SEEDS = 2**63


class _OnePool(HcgVectorEnv):
    """The one-env pool under an ``HcgEnv``: autoreset off (``HcgEnv.reset`` resets it)."""

    _manual_reset = True


class HcgEnv(gym.Env):
    # The class's defaults; an instance's render_fps comes from its server.
    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(
        self,
        address: str = DEFAULT_ADDRESS,
        render_mode: str | None = None,
        render_kinds: tuple[str, ...] = ("rgb",),
        **options: Any,
    ):
        """``options``: the pool options and connection arguments of ``hcg.make_vec`` (no
        ``auto_reset``, ``num_envs``, ``seed`` or ``batch_size``: ``reset(seed=...)`` picks the
        scene)."""
        if options.pop("auto_reset", False):
            raise ValueError("HcgEnv resets only when asked (reset()); use HcgVectorEnv")
        self.pool = _OnePool(
            address,
            num_envs=1,
            render_mode=render_mode,
            render_kinds=render_kinds,
            transport="unary",
            auto_reset=False,
            **options,
        )
        self.render_mode = render_mode
        self.observation_space = self.pool.single_observation_space
        self.action_space = self.pool.single_action_space
        self.metadata = {**type(self).metadata, "render_fps": self.pool.metadata["render_fps"]}

    # The pool's facts, under the names the single env has always had.
    @property
    def client(self) -> Client:
        return self.pool.client

    @property
    def pool_id(self) -> str:
        return self.pool.pool_id

    @property
    def pool_options(self):
        return self.pool.pool_options

    @property
    def intrinsics(self) -> dict[str, float]:
        return self.pool.intrinsics

    @property
    def render_kinds(self) -> tuple[str, ...]:
        return self.pool.render_kinds

    @property
    def server_time_s(self) -> float:
        """Seconds the server spent on the last reply."""
        return self.pool.server_time_s

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        scene = seed if seed is not None else int(self.np_random.integers(SCENE_SEEDS))
        obs, info = self.pool.reset(seed=[scene])
        return _row(obs), _single_info(info)

    def step(self, action: np.ndarray, grasp: bool = False):
        """One control step; ``grasp`` asks the env to grasp now."""
        actions = np.asarray(action, dtype=np.float32).reshape(1, 6)
        obs, reward, terminated, truncated, info = self.pool.step(
            actions, np.array([grasp]) if grasp else None
        )
        return (
            _row(obs),
            float(reward[0]),
            bool(terminated[0]),
            bool(truncated[0]),
            _single_info(info),
        )

    def render(self) -> np.ndarray | None:
        """uint8 (H, W, 3): the ``render_kinds`` side by side (default the wrist camera)."""
        pictures = self.pool.render()
        return None if pictures is None else pictures[0]

    def close(self) -> None:
        # Idempotent, and safe on an env whose construction failed before its pool existed.
        pool = self.__dict__.get("pool")
        if pool is not None:
            pool.close()


def _row(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {name: value[0] for name, value in obs.items()}


def _single_info(info: dict[str, np.ndarray]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in SINGLE_INFO:
        value = info[key][0]
        out[key] = value.item() if np.ndim(value) == 0 else value
    return out
