"""The plan critic: twin Q(s, z) heads that score plan latents for a state; and the
single-object policy's action critic, twin Q(s, a) (``ActionCritic``)."""

from __future__ import annotations

import math

import torch
from torch import nn

from hcg.models.encoder import StateEncoder
from hcg.models.layers import broadcast_feature, mlp, normalised_time
from hcg.models.observation import Observation
from hcg.models.pointnet2 import Groups
from hcg.models.policies import target_only_points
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


ACTION_DIM = 6
# The action's input scale: the server's default clip bounds (0.1 m, pi/6 rad per component),
# so every input the heads read is of order 1.
ACTION_INPUT_SCALE = (0.1, 0.1, 0.1, math.pi / 6, math.pi / 6, math.pi / 6)


class ActionCritic(nn.Module):
    """Twin Q(s, a) of the single-object policy's actions (``hcg.train.single_rl``): a state
    encoder over the target's points alone (``target_only_points``, what the policy sees), the
    joints and the remaining time, concatenated with the 6-d action (in units of
    ``ACTION_INPUT_SCALE``), into two MLP heads. ``action`` (B, 6); returns (q1, q2), each (B,).
    Not one of ``Networks``: the stage that trains it keeps it in its own checkpoint."""

    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config)
        in_dim = self.encoder.feature_dim + 1 + ACTION_DIM
        self.q1 = mlp(in_dim, config.critic_hidden, 1)
        self.q2 = mlp(in_dim, config.critic_hidden, 1)
        self.register_buffer("action_scale", torch.tensor(ACTION_INPUT_SCALE), persistent=False)

    def forward(
        self, obs: Observation, action: torch.Tensor, target_groups: Groups | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs.groups`` are not used; ``target_groups``: sampled from
        ``target_only_points(obs.points)``, the cloud it encodes."""
        target = Observation(target_only_points(obs.points), obs.joints, obs.remaining)
        s = self.encoder(target.with_groups(target_groups))
        t = normalised_time(obs.remaining, self.config.horizon, s.dtype)
        x = torch.cat([s, t, action.to(s.dtype) / self.action_scale], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)
