"""The gymnasium spaces of one env, built from what the server says: the pool's options after
its defaults were filled in (``CreatePoolResponse.options``: points, horizon, image size, the
images sent with observations) and ``GetServerInfo``'s action bounds and joint ranges. The
first reply of a pool is checked against them (``check_batch``), so a server that sends other
shapes fails loudly instead of handing out arrays outside the declared space.

Bounds (docs/envs.md#spaces):

- ``joints``: the simulated model's joint ranges (``GetServerInfoResponse.joint_lower`` /
  ``joint_upper``, since server 0.4.0) widened by ``JOINT_SLACK``: MuJoCo's limits are soft,
  so a joint pushed against one is observed past it (the arm by up to 0.125 rad and the
  fingers by up to 17 mm over 12,800 steps of full-scale random actions; the fingers sit a
  hair past theirs in most steps). Against an older server, which reports no ranges, the
  joints are unbounded (with a warning).
- ``points`` x, y, z: unbounded. The cloud keeps points seen from earlier hand poses and
  re-expresses them in the current ``ee`` frame, so the camera's far plane bounds no point, and
  the server reports no workspace box.
- ``depth``: ``[0, inf)``; the camera's far plane bounds it, but the proto does not carry it.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np

from hcg.client.connection import IMAGE_NAMES, Batch
from hcg.v1 import sim_pb2 as pb

# Observation.joints: 7 arm joints (rad) and 2 finger positions (m), as the proto documents.
JOINTS = 9
# The label image's values: 0 target, 1 obstacle, 2 robot, 3 table or background.
MAX_LABEL = 3
# How far past the model's joint ranges the joints space reaches (MuJoCo's soft limits): the
# 7 arm joints (rad), then the 2 fingers (m); twice the largest overshoot measured (module doc).
JOINT_SLACK = np.array([0.25] * 7 + [0.035] * 2)


def observation_space(
    options: pb.PoolOptions, info: pb.GetServerInfoResponse | None = None
) -> gym.spaces.Dict:
    """One env's observation: ``points`` (P, 4) float32 (x, y, z in ``ee``; mask 0 target,
    1 obstacle), ``joints`` (9,) float32 (``joints_space``), ``remaining`` (1,) uint32 in
    [0, horizon] (shape (1,) since 0.4.0, a scalar before), plus the images the pool sends with
    every observation and, with the ``grouping`` option, ``groups`` (G,) uint16
    (``groups_space``). Without ``info`` the joints are unbounded."""
    p = options.num_points
    low = np.full((p, 4), -np.inf, np.float32)
    high = np.full((p, 4), np.inf, np.float32)
    low[:, 3], high[:, 3] = 0.0, 1.0
    spaces: dict[str, gym.spaces.Space] = {
        "points": gym.spaces.Box(low, high, dtype=np.float32),
        "joints": joints_space(info),
        "remaining": gym.spaces.Box(0, options.horizon, (1,), dtype=np.uint32),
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


def joints_space(info: pb.GetServerInfoResponse | None) -> gym.spaces.Box:
    """``joints`` (9,) float32: 7 arm joints (rad), 2 fingers (m), within the server's joint
    ranges widened by ``JOINT_SLACK``; unbounded, with a warning, when the server reports no
    ranges (a server older than 0.4.0)."""
    if info is None:
        return gym.spaces.Box(-np.inf, np.inf, (JOINTS,), dtype=np.float32)
    lower, upper = np.array(info.joint_lower), np.array(info.joint_upper)
    if lower.shape != (JOINTS,) or upper.shape != (JOINTS,):
        warnings.warn(
            f"the server ({info.server_version}) reports no joint ranges (GetServerInfo."
            "joint_lower/joint_upper, since 0.4.0): the joints space is unbounded",
            stacklevel=3,
        )
        return gym.spaces.Box(-np.inf, np.inf, (JOINTS,), dtype=np.float32)
    return gym.spaces.Box(
        (lower - JOINT_SLACK).astype(np.float32),
        (upper + JOINT_SLACK).astype(np.float32),
        dtype=np.float32,
    )


def render_fps(info: pb.GetServerInfoResponse, fallback: int) -> int:
    """Frames per second of videos, one frame per control step: the power of two nearest the
    real rate ``1 / control_period_s`` (8 for the default 0.15 s: played 1.2 x real time), or
    ``fallback`` when the server reports no period (older than 0.4.0). A power of two because
    moviepy, which gymnasium's ``RecordVideo`` writes with, counts ``int(frames * (1 / fps) *
    fps)`` frames and drops the last one when ``1 / fps`` is inexact in binary: at the real
    6.67 fps 10 frames became 9, at 7 fps 6 became 5; at 4, 8 or 16 every count survives."""
    period = info.control_period_s
    if not period > 0:
        return fallback
    return int(2 ** max(0, round(np.log2(1.0 / period))))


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


def remaining(batch: Batch) -> np.ndarray:
    """``remaining`` as the observation holds it: uint32 (B, 1), a view of the reply's (B,)."""
    return batch.remaining.reshape(-1, 1)


def check_batch(space: gym.spaces.Dict, batch: Batch, num_envs: int) -> None:
    """Raises RuntimeError when a reply's arrays do not have the shapes and dtypes ``space``
    declares for ``num_envs`` envs."""
    arrays = {"points": batch.points, "joints": batch.joints, "remaining": remaining(batch)}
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
