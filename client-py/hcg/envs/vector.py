"""``HcgVectorEnv``: a ``gymnasium.vector.VectorEnv`` over one pool of a server.

Observation (dict): ``points`` float32 (B, P, 4) in each env's ``ee`` frame with a mask channel
(0 target, 1 obstacle), ``joints`` float32 (B, 9), ``remaining`` uint32 (B,); plus the images
named by the ``images`` option (``rgb``/``overview`` uint8 (B, H, W, 3), ``depth`` float32
(B, H, W) in metres, ``labels`` uint8 (B, H, W)). Action: float32
(B, 6) ``[dx, dy, dz, rx, ry, rz]`` in the current ``ee`` frame, clipped by the server to the
declared bounds. Autoreset follows gymnasium's next-step mode: the step after an env's episode
ends resets it (that env's action is ignored, reward 0, ``info["was_reset"]`` true).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from hcg.client.connection import IMAGE_NAMES, Batch, Client, StepStream
from hcg.v1 import sim_pb2 as pb

# Episode-info fields returned in `info`, each with gymnasium's `_name` mask.
INFO_KEYS = (
    "success",
    "collision",
    "lifted_m",
    "termination",
    "termination_name",
    "episode",
    "scene_seed",
    "step",
    "target_pixels",
    "fresh_target_points",
    "grasp_attempted",
    "was_reset",
    "world_from_ee",
)


class HcgVectorEnv(gym.vector.VectorEnv):
    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        address: str,
        num_envs: int,
        seed: int = 0,
        render_mode: str | None = "rgb_array",
        transport: str = "stream",
        token: str | None = None,
        tls_root_cert: str | bytes | None = None,
        deadline_s: float | None = None,
        **options: Any,
    ):
        if transport not in ("stream", "unary"):
            raise ValueError(f"transport must be 'stream' or 'unary', got {transport!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        options.setdefault("auto_reset", True)
        if not options["auto_reset"]:
            raise ValueError("HcgVectorEnv needs auto_reset=True; use hcg.Client for manual resets")
        self.client = Client(
            address, token=token, tls_root_cert=tls_root_cert, deadline_s=deadline_s
        )
        self.transport = transport
        self.render_mode = render_mode
        try:
            info = self.client.info()
            created = self.client.create_pool(num_envs, seed=seed, **options)
        except BaseException:
            self.client.close()
            raise
        self.pool_id = created.pool_id
        self.pool_options = created.options
        self.intrinsics = {"fx": created.fx, "fy": created.fy, "cx": created.cx, "cy": created.cy}
        self.num_envs = created.num_envs
        o = created.options
        self.image_kinds = [IMAGE_NAMES[k] for k in o.images]
        mask_low = np.array([-np.inf, -np.inf, -np.inf, 0.0], dtype=np.float32)
        mask_high = np.array([np.inf, np.inf, np.inf, 1.0], dtype=np.float32)
        spaces = {
            "points": gym.spaces.Box(
                np.broadcast_to(mask_low, (o.num_points, 4)),
                np.broadcast_to(mask_high, (o.num_points, 4)),
                dtype=np.float32,
            ),
            "joints": gym.spaces.Box(-np.inf, np.inf, (9,), dtype=np.float32),
            "remaining": gym.spaces.Box(0, o.horizon, (), dtype=np.uint32),
        }
        side = o.image_size
        for kind in self.image_kinds:
            spaces[kind] = {
                "rgb": gym.spaces.Box(0, 255, (side, side, 3), dtype=np.uint8),
                "overview": gym.spaces.Box(0, 255, (side, side, 3), dtype=np.uint8),
                "depth": gym.spaces.Box(0, np.inf, (side, side), dtype=np.float32),
                "labels": gym.spaces.Box(0, 3, (side, side), dtype=np.uint8),
            }[kind]
        self.single_observation_space = gym.spaces.Dict(spaces)
        t, r = info.max_translation_m, info.max_rotation_rad
        bound = np.array([t, t, t, r, r, r], dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-bound, bound, dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._stream: StepStream | None = None
        self.closed = False

    # -- gymnasium API -------------------------------------------------------------------------

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Resets all envs, or those in ``options["reset_mask"]``. ``seed`` (an int: env i gets
        seed + i; or one per env) fixes the scenes of this reset; later episodes follow the
        pool's own seeded sequence."""
        # Seeds gymnasium's own np_random (for callers that sample from it); the scenes come
        # from the server.
        super().reset(seed=seed if isinstance(seed, (int, type(None))) else int(seed[0]))
        env_ids = None
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must have shape ({self.num_envs},)")
            env_ids = np.flatnonzero(mask).tolist()
        n = self.num_envs if env_ids is None else len(env_ids)
        seeds = None
        if isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(n)]
        elif seed is not None:
            seeds = [int(s) for s in seed]
            if len(seeds) != n:
                raise ValueError(f"{len(seeds)} seeds for {n} envs")
        batch = self.client.reset(self.pool_id, env_ids=env_ids, seeds=seeds)
        return self._obs(batch), self._info(batch)

    def step(self, actions: np.ndarray, grasp: np.ndarray | None = None):
        """Steps all envs. ``grasp`` (bool (B,), optional) asks envs to grasp now instead of
        waiting for the automatic trigger."""
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, 6):
            raise ValueError(f"actions must have shape ({self.num_envs}, 6), got {actions.shape}")
        if self.transport == "stream":
            if self._stream is None:
                self._stream = self.client.stream()
            try:
                batch = self._stream.step(self.pool_id, actions, grasp)
            except Exception:
                self._stream = None  # a refused step ends the stream; the next opens another
                raise
        else:
            batch = self.client.step(self.pool_id, actions, grasp)
        info = batch.info
        done = info["done"]
        timeout = info["termination"] == pb.TERMINATION_TIMEOUT
        terminated = done & ~timeout
        truncated = done & timeout
        return self._obs(batch), info["reward"], terminated, truncated, self._info(batch)

    def render(self) -> np.ndarray | None:
        """Wrist-camera RGB pictures of every env, uint8 (B, H, W, 3)."""
        if self.render_mode is None:
            return None
        return self.render_images(("rgb",))["rgb"]

    def render_images(self, kinds=("rgb", "depth", "labels", "overview"), env_ids=None):
        """Pictures for people: ``{kind: array}`` over ``env_ids`` (default all)."""
        return self.client.render(self.pool_id, kinds=kinds, env_ids=env_ids)

    def expert_plan(self, env_ids=None, time_budget_s: float | None = None) -> list[dict]:
        """The expert's plan for each env (default all) from its current state: numpy arrays
        ``world_from_hand`` (K, 4, 4), ``actions`` (K, 6), ``joint_path``, ``world_from_grasp``,
        with ``found``/``failure``. Following ``actions`` then grasping reaches the grasp."""
        return self.client.plan(self.pool_id, env_ids=env_ids, time_budget_s=time_budget_s)

    def close_extras(self, **kwargs) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        try:
            self.client.close_pool(self.pool_id)
        except Exception:
            pass  # the server may already be gone, or have closed the idle pool
        self.client.close()

    # -- helpers -------------------------------------------------------------------------------

    @staticmethod
    def _obs(batch: Batch) -> dict[str, np.ndarray]:
        obs = {"points": batch.points, "joints": batch.joints, "remaining": batch.remaining}
        obs.update(batch.images)
        return obs

    def _info(self, batch: Batch) -> dict[str, np.ndarray]:
        info: dict[str, Any] = {}
        every = np.ones(self.num_envs, dtype=bool)
        for key in INFO_KEYS:
            info[key] = batch.info[key]
            info["_" + key] = every
        info["server_time_s"] = batch.server_time_s
        return info


def make_vec(address: str, num_envs: int, seed: int = 0, **options: Any) -> HcgVectorEnv:
    """A gymnasium vector env of ``num_envs`` envs on the server at ``address``.

    Options (unset ones take the server's defaults): ``object_set`` ("procedural" or
    "household"), ``split`` ("train", "test", "all"), ``min_obstacles``, ``max_obstacles``,
    ``num_points``, ``max_target_points``, ``horizon``, ``image_size``, ``visual_meshes``,
    ``grasp_trigger_points`` (0: no automatic grasp), ``images`` (e.g.
    ``("depth", "labels")``: sent with every observation);
    plus ``render_mode`` (``"rgb_array"`` or None), ``transport`` ("stream" or "unary"), and
    the connection's ``token``, ``tls_root_cert`` and ``deadline_s`` (see ``hcg.Client``; token
    and certificate also come from ``HCG_TOKEN`` and ``HCG_TLS_ROOT_CERT``).
    """
    return HcgVectorEnv(address, num_envs, seed=seed, **options)
