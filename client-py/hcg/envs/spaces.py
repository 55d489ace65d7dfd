"""The gymnasium spaces of one env, built from what the server says: the pool's options after
its defaults were filled in (``CreatePoolResponse.options``: points, horizon, image size, the
images sent with observations) and the action bounds of ``GetServerInfo``. The first reply
of a pool is checked against them (``check_batch``), so a server that sends other shapes fails
loudly instead of handing out arrays outside the declared space.

What the server does not report yet is left unbounded: point coordinates, joint positions (the
proto carries no joint limits) and depth beyond the camera's far plane.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from hcg.client.connection import IMAGE_NAMES, Batch
from hcg.v1 import sim_pb2 as pb

# Observation.joints: 7 arm joints (rad) and 2 finger positions (m), as the proto documents.
JOINTS = 9
# The label image's values: 0 target, 1 obstacle, 2 robot, 3 table or background.
MAX_LABEL = 3


def observation_space(options: pb.PoolOptions) -> gym.spaces.Dict:
    """One env's observation: ``points`` (P, 4) float32 (x, y, z in ``ee``; mask 0 target,
    1 obstacle), ``joints`` (9,) float32, ``remaining`` () uint32 in [0, horizon], plus the
    images the pool sends with every observation and, with the ``grouping`` option, ``groups``
    (G,) uint16 (``groups_space``)."""
    p = options.num_points
    low = np.full((p, 4), -np.inf, np.float32)
    high = np.full((p, 4), np.inf, np.float32)
    low[:, 3], high[:, 3] = 0.0, 1.0
    spaces: dict[str, gym.spaces.Space] = {
        "points": gym.spaces.Box(low, high, dtype=np.float32),
        "joints": gym.spaces.Box(-np.inf, np.inf, (JOINTS,), dtype=np.float32),
        "remaining": gym.spaces.Box(0, options.horizon, (), dtype=np.uint32),
    }
    side = options.image_size
    for kind in image_kinds(options):
        spaces[kind] = {
            "rgb": gym.spaces.Box(0, 255, (side, side, 3), dtype=np.uint8),
            "overview": gym.spaces.Box(0, 255, (side, side, 3), dtype=np.uint8),
            "depth": gym.spaces.Box(0, np.inf, (side, side), dtype=np.float32),
            "labels": gym.spaces.Box(0, MAX_LABEL, (side, side), dtype=np.uint8),
        }[kind]
    if options.HasField("grouping"):
        spaces["groups"] = groups_space(options)
    return gym.spaces.Dict(spaces)


def groups_space(options: pb.PoolOptions) -> gym.spaces.Box:
    """``groups`` (G,) uint16 in the ``pack_groups`` layout: per level its ``npoint`` centre
    indices, then ``npoint * nsample`` ball indices, each into that level's input points (the
    cloud's ``num_points`` rows for the first level, the previous level's centres after), so
    bounded by that count - 1."""
    highs, n = [], options.num_points
    for level in options.grouping.levels:
        highs.append(np.full(level.npoint * (1 + level.nsample), n - 1, dtype=np.uint16))
        n = level.npoint
    high = np.concatenate(highs) if highs else np.zeros(0, np.uint16)
    return gym.spaces.Box(np.zeros_like(high), high, dtype=np.uint16)


def action_space(info: pb.GetServerInfoResponse) -> gym.spaces.Box:
    """``[dx, dy, dz, rx, ry, rz]`` in the current ``ee`` frame, within the server's clip
    bounds (translation m, rotation vector rad)."""
    t, r = info.max_translation_m, info.max_rotation_rad
    bound = np.array([t, t, t, r, r, r], dtype=np.float32)
    return gym.spaces.Box(-bound, bound, dtype=np.float32)


def image_kinds(options: pb.PoolOptions) -> list[str]:
    return [IMAGE_NAMES[k] for k in options.images]


def check_batch(space: gym.spaces.Dict, batch: Batch, num_envs: int) -> None:
    """Raises RuntimeError when a reply's arrays do not have the shapes and dtypes ``space``
    declares for ``num_envs`` envs."""
    arrays = {"points": batch.points, "joints": batch.joints, "remaining": batch.remaining}
    arrays.update(batch.images)
    if batch.groups is not None:
        arrays["groups"] = batch.groups
    for name, sub in space.spaces.items():
        a = arrays.get(name)
        want = (num_envs, *sub.shape)
        if a is None or a.shape != want or a.dtype != sub.dtype:
            got = None if a is None else (a.shape, a.dtype)
            raise RuntimeError(
                f"the server sent {name} as {got}, the space says {(want, sub.dtype)}: "
                "client and server disagree on the observation"
            )
