"""The state encoder every HCG network owns: PointNet++ (``hcg.models.pointnet2``) over the
cloud, with the mask, the joints and the normalised remaining time as per-point features."""

from __future__ import annotations

import torch
from torch import nn

from hcg.models.layers import normalised_time
from hcg.models.observation import Observation
from hcg.models.pointnet2 import Groups, PointNet2Encoder, sample_groups
from hcg.models.sizes import HCGConfig


class StateEncoder(nn.Module):
    """PointNet++ over the cloud, with the mask, the joints and the normalised remaining time as
    per-point features: an ``Observation`` -> (B, feature_dim). With ``use_time`` False the
    time channel is held at 0."""

    def __init__(self, config: HCGConfig, use_time: bool = True):
        super().__init__()
        self.config = config
        self.use_time = use_time
        self.pointnet = PointNet2Encoder(config.encoder, in_features=1 + config.num_joints + 1)
        self.feature_dim = self.pointnet.feature_dim

    def time(self, remaining: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """The time feature (B, 1) this encoder's network sees."""
        t = normalised_time(remaining, self.config.horizon, dtype)
        return t if self.use_time else torch.zeros_like(t)

    def groups(self, points: torch.Tensor) -> Groups:
        """What this encoder samples from clouds ``points`` (B, P, 4)."""
        return sample_groups(self.config.encoder, points[..., :3])

    def forward(self, obs: Observation) -> torch.Tensor:
        points = obs.points
        b, p, _ = points.shape
        t = self.time(obs.remaining, points.dtype)
        per_cloud = torch.cat([obs.joints.to(points.dtype), t], dim=-1)
        features = torch.cat([points[..., 3:4], per_cloud.unsqueeze(1).expand(b, p, -1)], dim=-1)
        return self.pointnet(points[..., :3], features, obs.groups)
