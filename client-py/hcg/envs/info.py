"""What an env's ``info`` holds, and how an episode's end maps to gymnasium's ``terminated`` or
``truncated``.

``info`` has per-env arrays only (each with gymnasium's ``_key`` mask), so gymnasium's
wrappers (``RecordEpisodeStatistics``, ``DictInfoToList``) work on it. The server's
per-env episode counter is ``episode_number`` (``episode`` is the key ``RecordEpisodeStatistics``
writes). Per-reply values (the server's time for the batch) are attributes of the env.

Ends: ``timeout`` (the horizon) and ``unstable`` (the simulator failed, not the task) are
``truncated``: the state was still a valid one to bootstrap from. ``success``, ``collision``,
``dropped`` and ``failed_grasp`` are ``terminated``: the task's outcome.
"""

from __future__ import annotations

import numpy as np

from hcg.client.connection import Batch
from hcg.v1 import sim_pb2 as pb

# info key -> the Batch.info field it comes from.
INFO_FIELDS = {
    "success": "success",
    "collision": "collision",
    "lifted_m": "lifted_m",
    "termination": "termination",
    "termination_name": "termination_name",
    "episode_number": "episode",
    "scene_seed": "scene_seed",
    "num_obstacles": "num_obstacles",
    "step": "step",
    "target_pixels": "target_pixels",
    "fresh_target_points": "fresh_target_points",
    "grasp_attempted": "grasp_attempted",
    "was_reset": "was_reset",
    "world_from_ee": "world_from_ee",
}
INFO_KEYS = tuple(INFO_FIELDS)
TRUNCATING = (pb.TERMINATION_TIMEOUT, pb.TERMINATION_UNSTABLE)


def vector_info(batch: Batch) -> dict[str, np.ndarray]:
    """Every env's info arrays, each with its ``_key`` mask (every env has every key)."""
    info: dict[str, np.ndarray] = {}
    n = len(batch.remaining)
    for key, field in INFO_FIELDS.items():
        info[key] = batch.info[field]
        info["_" + key] = np.ones(n, dtype=bool)
    return info


def ends(batch: Batch) -> tuple[np.ndarray, np.ndarray]:
    """(terminated, truncated), bool (B,)."""
    done = batch.info["done"]
    truncating = np.isin(batch.info["termination"], TRUNCATING)
    return done & ~truncating, done & truncating
