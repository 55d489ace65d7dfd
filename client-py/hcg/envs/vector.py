"""``HcgVectorEnv``: a ``gymnasium.vector.VectorEnv`` over one pool of a server.

Observation (dict): ``points`` float32 (B, P, 4) in each env's ``ee`` frame with a mask channel
(0 target, 1 obstacle), ``joints`` float32 (B, 9), ``remaining`` uint32 (B, 1) (steps left
in the episode; (B,) before 0.4.0); plus the images
named by the ``images`` option (``rgb``/``overview`` uint8 (B, H, W, 3), ``depth`` float32
(B, H, W) in metres, ``labels`` uint8 (B, H, W)); with the ``grouping`` option, ``groups``
uint16 (B, G), the PointNet++ groups of each env's points (docs/envs.md#grouping). Action: float32
(B, 6) ``[dx, dy, dz, rx, ry, rz]`` in the current ``ee`` frame, clipped by the server to the
declared bounds. Spaces come from the pool's options and the server's info, joint ranges
included (``hcg.envs.spaces``); ``metadata["render_fps"]`` from the server's control period
(``spaces.render_fps``). ``info`` holds per-env arrays with ``_key`` masks (``hcg.envs.info``).
Autoreset follows gymnasium's next-step mode: the step after an env's episode ends resets it
(that env's action is ignored, reward 0, ``info["was_reset"]`` true). gymnasium's vector
wrappers (``RecordEpisodeStatistics``, ``DictInfoToList``, ``RecordVideo``, observation
wrappers) apply as they are.

Asynchronous stepping in the EnvPool manner: created with ``batch_size`` (< ``num_envs``), the
env also has ``send(actions, env_id)``, which starts those envs and returns at once, and
``recv()``, which returns the next ``batch_size`` envs to finish as ``(obs, reward, terminated,
truncated, info)`` with ``info["env_id"]`` saying which env each row is (first finished
first). ``step`` keeps working whenever no env is in flight.

Branching: ``save_state(env_ids)`` returns each env's whole state as opaque bytes (nothing stays
on the server), and ``restore_state(states, env_ids)`` puts envs of this env, or of another
made with the same options, back in them and returns ``(obs, info)`` as ``reset`` does; the
restored envs then step on bit for bit as the saved ones would, and one whose episode had ended
is reset by its next step, as after any step that ended it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from hcg.client.connection import Batch, Client, StepStream
from hcg.envs import spaces
from hcg.envs.info import INFO_KEYS, ends, vector_info
from hcg.images import side_by_side

__all__ = ["DEFAULT_ADDRESS", "INFO_KEYS", "RENDER_FPS", "HcgVectorEnv", "make_vec"]

DEFAULT_ADDRESS = "127.0.0.1:50051"  # where `hcg-server serve` listens by default
# Frames per second of videos at the default control period (0.15 s), and against a server
# older than 0.4.0, which does not report its period: an env's own metadata["render_fps"]
# comes from its server (spaces.render_fps, which says why a power of two).
RENDER_FPS = 8


class HcgVectorEnv(gym.vector.VectorEnv):
    metadata = {
        "render_modes": ["rgb_array"],
        "render_fps": RENDER_FPS,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }
    # A pool without autoreset (auto_reset=False) only for the single env's view (HcgEnv),
    # which resets its one env itself; the vector API's next-step autoreset needs it on.
    _manual_reset = False

    def __init__(
        self,
        address: str = DEFAULT_ADDRESS,
        num_envs: int = 1,
        seed: int = 0,
        render_mode: str | None = "rgb_array",
        transport: str = "stream",
        render_kinds: tuple[str, ...] = ("rgb",),
        token: str | None = None,
        tls_root_cert: str | bytes | None = None,
        deadline_s: float | None = None,
        batch_size: int | None = None,
        **options: Any,
    ):
        if transport not in ("stream", "unary"):
            raise ValueError(f"transport must be 'stream' or 'unary', got {transport!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if isinstance(render_kinds, str) or not render_kinds:
            raise ValueError(f"render_kinds must be a non-empty tuple, got {render_kinds!r}")
        options.setdefault("auto_reset", True)
        if not options["auto_reset"] and not self._manual_reset:
            raise ValueError("HcgVectorEnv needs auto_reset=True; use hcg.Client for manual resets")
        self.client = Client(
            address, token=token, tls_root_cert=tls_root_cert, deadline_s=deadline_s
        )
        self.transport = transport
        self.render_mode = render_mode
        self.render_kinds = tuple(render_kinds)
        try:
            info = self.client.info()
            bad = [k for k in self.render_kinds if k not in info.image_kinds]
            if bad:
                raise ValueError(f"render_kinds {bad} unknown; the server has {info.image_kinds}")
            created = self.client.create_pool(num_envs, seed=seed, batch_size=batch_size, **options)
        except BaseException:
            self.client.close()
            raise
        self.pool_id = created.pool_id
        self.pool_options = created.options
        self.intrinsics = {"fx": created.fx, "fy": created.fy, "cx": created.cx, "cy": created.cy}
        self.num_envs = created.num_envs
        # Envs each recv() returns, and the envs sent and not received yet.
        self.batch_size = created.batch_size or self.num_envs
        self.in_flight = 0
        self.image_kinds = spaces.image_kinds(created.options)
        self.single_observation_space = spaces.observation_space(created.options, info)
        self.single_action_space = spaces.action_space(info)
        self.metadata = {**type(self).metadata, "render_fps": spaces.render_fps(info, RENDER_FPS)}
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        # Seconds the server spent on the last reply's batch (simulation, rendering, packing).
        self.server_time_s = 0.0
        self._checked = False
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
        if self.in_flight:
            raise RuntimeError(
                f"{self.in_flight} envs are in flight (send() without recv()): recv() them "
                "before step()"
            )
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
        terminated, truncated = ends(batch)
        return self._obs(batch), batch.info["reward"], terminated, truncated, self._info(batch)

    def send(self, actions: np.ndarray, env_id=None, grasp: np.ndarray | None = None) -> None:
        """Starts envs ``env_id`` (ids, default every env) on ``actions`` (one row per env, in
        that order) and returns at once. An env already in flight is refused (``HcgError``,
        FAILED_PRECONDITION naming it). A finished env's next send resets it, as ``step`` does."""
        ids = np.arange(self.num_envs) if env_id is None else np.atleast_1d(env_id)
        actions = np.asarray(actions, dtype=np.float32).reshape(-1, 6)
        if len(actions) != len(ids):
            raise ValueError(f"{len(actions)} actions for {len(ids)} envs")
        self.in_flight = self.client.send(self.pool_id, actions, grasp, env_ids=ids.tolist())

    def recv(self):
        """The next ``batch_size`` envs to finish, first finished first:
        ``(obs, reward, terminated, truncated, info)`` over them, ``info["env_id"]`` saying which
        env each row is. Refused (``HcgError``, FAILED_PRECONDITION) when fewer than
        ``batch_size`` envs are in flight."""
        batch = self.client.recv(self.pool_id)
        self.in_flight -= len(batch.env_ids)
        terminated, truncated = ends(batch)
        info = self._info(batch)
        info["env_id"] = batch.env_ids
        info["_env_id"] = np.ones(len(batch.env_ids), dtype=bool)
        obs = self._obs(batch, rows=len(batch.env_ids))
        return obs, batch.info["reward"], terminated, truncated, info

    def save_state(self, env_ids=None) -> list[bytes]:
        """Each env's whole state (default every env; else ``env_ids``, in that order) as an
        opaque blob for ``restore_state``, here or in another env made with the same options."""
        self._no_env_in_flight("save_state")
        return self.client.save_state(self.pool_id, env_ids=_env_id_list(env_ids))

    def restore_state(self, states, env_ids=None):
        """Puts envs (default every env, else ``env_ids``: one blob each, in that order) back in
        saved states: ``(obs, info)`` over them, as they were when saved (with ``env_ids``, one
        row per listed env and ``info["env_id"]``). Their next ``step`` continues from there; an
        env saved after its episode ended is reset by it, as ``step`` does after an ending."""
        self._no_env_in_flight("restore_state")
        ids = _env_id_list(env_ids)
        batch = self.client.restore_state(self.pool_id, states, env_ids=ids)
        info = self._info(batch)
        if ids is None:
            return self._obs(batch), info
        info["env_id"] = batch.env_ids
        info["_env_id"] = np.ones(len(batch.env_ids), dtype=bool)
        return self._obs(batch, rows=len(batch.env_ids)), info

    def probe_grasp(self, env_ids=None) -> dict[str, np.ndarray]:
        """Would a grasp asked now (``step(actions, grasp=...)`` on the next step) succeed?
        Tried in the server and undone, so the envs go on as if never probed: arrays
        ``success``, ``termination``, ``lifted_m`` and ``env_ids`` over every env (default) or
        ``env_ids``, in that order (hindsight grasp labels; ``Client.probe_grasp``)."""
        self._no_env_in_flight("probe_grasp")
        return self.client.probe_grasp(self.pool_id, env_ids=_env_id_list(env_ids))

    def _no_env_in_flight(self, what: str) -> None:
        if self.in_flight:
            raise RuntimeError(
                f"{self.in_flight} envs are in flight (send() without recv()): recv() them "
                f"before {what}()"
            )

    def render(self) -> list[np.ndarray] | None:
        """One picture per env, uint8 (H, W, 3): the ``render_kinds`` (default the wrist
        camera's RGB) side by side, depth and labels in false colour. A list, as gymnasium's
        vector ``RecordVideo`` and ``HumanRendering`` expect."""
        if self.render_mode is None:
            return None
        images = self.render_images(self.render_kinds)
        return [
            side_by_side([(kind, images[kind][i]) for kind in self.render_kinds])
            for i in range(self.num_envs)
        ]

    def render_images(self, kinds=("rgb", "depth", "labels", "overview"), env_ids=None):
        """Pictures for people: ``{kind: array}`` over ``env_ids`` (default all)."""
        return self.client.render(self.pool_id, kinds=kinds, env_ids=env_ids)

    def expert_plan(
        self,
        env_ids=None,
        time_budget_s: float | None = None,
        planning_iterations: int | None = None,
        **corridor,
    ) -> list[dict]:
        """The expert's plan for each env (default all) from its current state: numpy arrays
        ``world_from_hand`` (K, 4, 4), ``actions`` (K, 6), ``joint_path``, ``world_from_grasp``,
        with ``found``/``failure``. Following ``actions`` then grasping reaches the grasp.
        The budget (``Client.plan``): by default the server's iteration count;
        ``planning_iterations`` or ``time_budget_s`` (the wall clock) otherwise.
        ``corridor``: ``approach_rad``, ``approach_lateral_m`` (``Client.plan``)."""
        return self.client.plan(
            self.pool_id,
            env_ids=env_ids,
            time_budget_s=time_budget_s,
            planning_iterations=planning_iterations,
            **corridor,
        )

    def expert_plan_async(
        self,
        env_ids=None,
        time_budget_s: float | None = None,
        planning_iterations: int | None = None,
        **corridor,
    ):
        """``expert_plan`` without waiting: ``.result()`` gives its list of plans."""
        return self.client.plan_async(
            self.pool_id,
            env_ids=env_ids,
            time_budget_s=time_budget_s,
            planning_iterations=planning_iterations,
            **corridor,
        )

    def close_extras(self, **kwargs) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        try:
            self.client.close_pool(self.pool_id)
        except Exception:
            pass  # the server may already be gone, or have closed the idle pool
        self.client.close()

    def observation(self, batch: Batch) -> dict[str, np.ndarray]:
        """The observation dict of a reply over some of the envs (``batch.env_ids``), as
        ``step`` gives it over all of them."""
        return self._obs(batch, rows=len(batch.env_ids))

    # -- helpers -------------------------------------------------------------------------------

    def _obs(self, batch: Batch, rows: int | None = None) -> dict[str, np.ndarray]:
        self.server_time_s = batch.server_time_s
        if not self._checked:
            spaces.check_batch(self.single_observation_space, batch, rows or self.num_envs)
            self._checked = True
        obs = {"points": batch.points, "joints": batch.joints, "remaining": spaces.remaining(batch)}
        obs.update(batch.images)
        if batch.groups is not None:
            obs["groups"] = batch.groups
        return obs

    @staticmethod
    def _info(batch: Batch) -> dict[str, np.ndarray]:
        return vector_info(batch)


def _env_id_list(env_ids) -> list[int] | None:
    """``env_ids`` (an int, ids, or None for every env) as a list of ints, or None."""
    if env_ids is None:
        return None
    return [int(i) for i in np.atleast_1d(env_ids)]


def make_vec(address: str, num_envs: int, seed: int = 0, **options: Any) -> HcgVectorEnv:
    """A gymnasium vector env of ``num_envs`` envs on the server at ``address`` (the same as
    ``gymnasium.make_vec("hcg/PandaClutter-v0", num_envs, address=..., ...)``).

    Options (unset ones take the server's defaults): ``object_set`` ("procedural" or
    "household"), ``split`` ("train", "test", "all"), ``min_obstacles``, ``max_obstacles``,
    ``num_points``, ``max_target_points``, ``horizon``, ``image_size``, ``visual_meshes``,
    ``grasp_trigger_points`` (0: no automatic grasp), ``images`` (e.g.
    ``("depth", "labels")``: sent with every observation), ``grouping`` (PointNet++ levels
    ``(npoint, radius_m, nsample)``, e.g. ``hcg.models.sizes.grouping_levels(config, P)``:
    the observation's ``groups``); ``batch_size`` (envs per ``recv()`` of asynchronous
    stepping, default ``num_envs``);
    plus ``render_mode`` (``"rgb_array"`` or None), ``render_kinds`` (what ``render()`` puts
    side by side, e.g. ``("rgb", "overview")``), ``transport`` ("stream" or "unary"), and the
    connection's ``token``, ``tls_root_cert`` and ``deadline_s`` (see ``hcg.Client``; token and
    certificate also come from ``HCG_TOKEN`` and ``HCG_TLS_ROOT_CERT``).
    """
    return HcgVectorEnv(address, num_envs, seed=seed, **options)
