"""The plan critic: twin Q(s, z) heads that score plan latents for a state."""

from __future__ import annotations

import torch
from torch import nn

from hcg.models.encoder import StateEncoder
from hcg.models.layers import broadcast_feature, mlp, normalised_time
from hcg.models.observation import Observation
from hcg.models.sizes import HCGConfig


class PlanCritic(nn.Module):
    """Twin Q(s, z) heads over (state feature, remaining time, z). ``z`` (B, z_dim) or several
    per state (B, n, z_dim); returns (q1, q2), each of z's leading shape."""

    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config)
        in_dim = self.encoder.feature_dim + 1 + config.z_dim
        self.q1 = mlp(in_dim, config.critic_hidden, 1)
        self.q2 = mlp(in_dim, config.critic_hidden, 1)

    def forward(self, obs: Observation, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.encoder(obs)
        t = normalised_time(obs.remaining, self.config.horizon, s.dtype)
        x = torch.cat([broadcast_feature(torch.cat([s, t], dim=-1), z), z], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)
