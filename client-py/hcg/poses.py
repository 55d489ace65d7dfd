"""Rigid transforms as numpy 4 x 4 matrices, in the env's action convention: an action is
``[dx, dy, dz, rx, ry, rz]``, a translation and a rotation vector in the current ``ee`` frame."""

from __future__ import annotations

import numpy as np


def rotation_vector(r: np.ndarray) -> np.ndarray:
    """The rotation vector (axis * angle) of a 3 x 3 rotation matrix."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-7:
        return w / 2.0
    if np.pi - angle < 1e-4:
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part.
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        k = int(np.argmax(axis))
        axis[np.arange(3) != k] *= np.sign(r[k, np.arange(3) != k] + r[np.arange(3) != k, k])
        return axis / np.linalg.norm(axis) * angle
    return w * (angle / (2.0 * np.sin(angle)))


def delta_between(world_from_a: np.ndarray, world_from_b: np.ndarray) -> np.ndarray:
    """The action (6,) that moves the hand from pose a to pose b (both world frame)."""
    rel = np.linalg.inv(world_from_a) @ world_from_b
    return np.concatenate([rel[:3, 3], rotation_vector(rel[:3, :3])]).astype(np.float32)
