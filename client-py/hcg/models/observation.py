"""One batch of observations as the HCG networks read them (``Observation``), instead of the
same four arguments (points, joints, remaining, groups) to every network.

``points`` (B, P, 4): x, y, z in metres in the current ``ee`` frame and a mask channel (0
target, 1 obstacle); ``joints`` (B, 9), 7 arm + 2 finger; ``remaining`` (B,) steps left in the
episode (any numeric dtype). ``groups``, optional: what the state encoders' PointNet++ samples
from these clouds (``StateEncoder.groups``), computed once per cloud and shared by every
network that reads the observation (every state encoder of a preset samples alike)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import torch

from hcg.models.pointnet2 import Groups


@dataclass(frozen=True)
class Observation:
    points: torch.Tensor
    joints: torch.Tensor
    remaining: torch.Tensor
    groups: Groups | None = None

    @classmethod
    def of(cls, batch: Mapping[str, torch.Tensor], groups: Groups | None = None) -> Observation:
        """The observation in a batch dict (``points``, ``joints``, ``remaining`` keys)."""
        return cls(batch["points"], batch["joints"], batch["remaining"], groups)

    def __len__(self) -> int:
        return self.points.shape[0]

    def __getitem__(self, rows) -> Observation:
        """The observations of ``rows`` (an index, slice or mask over B), groups included."""
        groups = None
        if self.groups is not None:
            groups = tuple((centres[rows], balls[rows]) for centres, balls in self.groups)
        return Observation(self.points[rows], self.joints[rows], self.remaining[rows], groups)

    def with_groups(self, groups: Groups | None) -> Observation:
        return dataclasses.replace(self, groups=groups)
