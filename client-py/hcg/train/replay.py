"""The online replay buffer: a ring of finished-episode transitions in NumPy. Episodes enter
whole, when they end, so every transition already knows its Monte-Carlo return and whether its
episode succeeded. Clouds are stored as float16 (millimetre resolution at arm's length) to halve
the memory. With ``group_size`` the ring also holds each transition's PointNet++ groups (``groups``,
``next_groups``: ``hcg.models.pointnet2.pack_groups`` rows), sampled once when it enters."""

from __future__ import annotations

import numpy as np
import torch

FIELDS = {
    # name: (per-row shape given P and z_dim, dtype)
    "points": (lambda p, z: (p, 4), np.float16),
    "joints": (lambda p, z: (9,), np.float32),
    "remaining": (lambda p, z: (), np.int64),
    "z": (lambda p, z: (z,), np.float32),
    "reward": (lambda p, z: (), np.float32),
    "done": (lambda p, z: (), np.float32),
    "mc_return": (lambda p, z: (), np.float32),
    "next_points": (lambda p, z: (p, 4), np.float16),
    "next_joints": (lambda p, z: (9,), np.float32),
    "next_remaining": (lambda p, z: (), np.int64),
    "switched": (lambda p, z: (), bool),  # the single-object policy acted (no critic target)
    "option_mask": (lambda p, z: (), bool),  # at or after this episode's switch point
    "success": (lambda p, z: (), np.float32),  # the episode's outcome, the classifier's label
}


def episode_rows(steps: list[dict], success: bool, gamma: float) -> dict[str, np.ndarray]:
    """One finished episode's steps (dicts of the same keys) stacked into rows, with their
    Monte-Carlo returns and success labels (``episode_targets``)."""
    rows = {k: np.stack([np.asarray(s[k]) for s in steps]) for k in steps[0]}
    rows.update(episode_targets(rows["reward"], success, gamma))
    return rows


def episode_targets(rewards: np.ndarray, success: bool, gamma: float) -> dict[str, np.ndarray]:
    """Monte-Carlo returns gamma^(T - t) r_T of a sparse-reward episode of len(rewards) steps,
    and the success label of every step."""
    n = len(rewards)
    steps_to_end = np.arange(n - 1, -1, -1)
    return {
        "mc_return": (rewards[-1] * gamma**steps_to_end).astype(np.float32),
        "success": np.full(n, float(success), np.float32),
    }


GROUP_FIELDS = ("groups", "next_groups")


def stored_cloud(points: np.ndarray) -> np.ndarray:
    """A cloud as the replay gives it back: rounded to float16, as float32."""
    return np.asarray(points, np.float16).astype(np.float32)


class Replay:
    def __init__(
        self,
        capacity: int,
        num_points: int,
        z_dim: int,
        group_size: int = 0,
        fields: dict | None = None,
    ):
        """``fields``: the rows' fields, as ``FIELDS`` (the default) gives them; another
        stage's own (``hcg.train.single_rl``: the executed action instead of z)."""
        fields = FIELDS if fields is None else fields
        self.capacity = capacity
        self.fields = list(fields) + (list(GROUP_FIELDS) if group_size else [])
        self.data = {
            k: np.zeros((capacity, *shape(num_points, z_dim)), dtype)
            for k, (shape, dtype) in fields.items()
        }
        for k in GROUP_FIELDS if group_size else ():
            self.data[k] = np.zeros((capacity, group_size), np.int16)
        self.size = 0
        self.next = 0

    def add_episode(self, rows: dict[str, np.ndarray]) -> None:
        n = len(rows["reward"])
        idx = (self.next + np.arange(n)) % self.capacity
        for k in self.fields:
            self.data[k][idx] = rows[k]
        self.next = int((self.next + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def count(self, where: str | None = None) -> int:
        if where is None:
            return self.size
        return int(self.data[where][: self.size].sum())

    def sample(
        self, n: int, rng: np.random.Generator, device: torch.device, where: str | None = None
    ) -> dict[str, torch.Tensor] | None:
        """``n`` transitions, uniformly (or among rows with flag ``where`` set); None if none."""
        if where is None:
            if self.size == 0:
                return None
            idx = rng.integers(0, self.size, n)
        else:
            candidates = np.flatnonzero(self.data[where][: self.size])
            if len(candidates) == 0:
                return None
            idx = rng.choice(candidates, n)
        out = {}
        for k in self.fields:
            v = self.data[k][idx]
            if v.dtype == np.float16:
                v = v.astype(np.float32)
            out[k] = torch.as_tensor(v, device=device)
        return out

    def state_dict(self) -> dict:
        """Tensors (sharing the buffers' memory) and ints: loadable with weights_only=True."""
        return {
            "size": self.size,
            "next": self.next,
            "data": {k: torch.from_numpy(v[: self.size]) for k, v in self.data.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.size, self.next = state["size"], state["next"]
        for k, v in state["data"].items():
            if k in self.data:
                self.data[k][: len(v)] = v.numpy() if isinstance(v, torch.Tensor) else v

    def lacks_groups(self, state: dict) -> bool:
        """Does ``state`` (a checkpoint's, maybe from before groups were kept) lack the groups
        this replay keeps?"""
        return any(k in self.data and k not in state["data"] for k in GROUP_FIELDS)
