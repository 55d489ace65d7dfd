"""The low-level policies and what they predict: the plan-conditioned policy (state, z, the
hand's motion since z was chosen -> ``PolicyOutput``) and the single-object policy, which sees
only the target's points."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from hcg.models.encoder import StateEncoder
from hcg.models.layers import mlp
from hcg.models.observation import Observation
from hcg.models.plan_encoder import PLAN_TRANSLATION_SCALE_M
from hcg.models.pointnet2 import Groups, gather_points
from hcg.models.sizes import HCGConfig

POSE_DIM = 6


POLICY_OUT = 2 * POSE_DIM + 2  # action, goal, grasp logit, steps to go
STEPS_SCALE = 10.0  # steps_to_go is predicted in units of 10 steps (outputs near 1)


class PolicyOutput(NamedTuple):
    """What a low-level policy predicts, each in the current ``ee`` frame: the action (B, 6),
    the grasp pose (B, 6, auxiliary), the logit (B,) of grasping on this step (the expert's
    grasp decision), and the plan steps left before the grasp (B,), which the option window
    reads."""

    action: torch.Tensor
    goal: torch.Tensor
    grasp_logit: torch.Tensor
    steps_to_go: torch.Tensor


def policy_output(out: torch.Tensor) -> PolicyOutput:
    return PolicyOutput(
        out[:, :POSE_DIM], out[:, POSE_DIM : 2 * POSE_DIM], out[:, -2], out[:, -1] * STEPS_SCALE
    )


HAND_MOTION_FEATURES = 9  # two rotation columns and the translation


def hand_motion_features(latent_from_ee: torch.Tensor) -> torch.Tensor:
    """The hand's pose (B, 4, 4) in the hand frame of the step its latent was chosen at, as
    (B, 9): the first two rotation columns and the translation in units of 10 cm."""
    b = latent_from_ee.shape[0]
    rotation = latent_from_ee[:, :3, :2].transpose(-1, -2).reshape(b, 6)
    return torch.cat([rotation, latent_from_ee[:, :3, 3] / PLAN_TRANSLATION_SCALE_M], dim=-1)


def target_only_points(points: torch.Tensor) -> torch.Tensor:
    """Clouds (B, P, 4) with every obstacle point (mask 1) replaced by a target point, cycling
    through the targets so P stays fixed. A cloud without target points is kept whole."""
    _, p, _ = points.shape
    is_target = points[..., 3] < 0.5
    count = is_target.sum(-1, keepdim=True)
    order = torch.argsort((~is_target).to(torch.uint8), dim=-1, stable=True)  # targets first
    j = torch.arange(p, device=points.device).expand_as(is_target)
    pos = torch.where(count > 0, j % count.clamp_min(1), j)
    return gather_points(points, order.gather(-1, pos))


class PlanConditionedPolicy(nn.Module):
    """The low-level policy: (state feature, remaining time if ``policy_time``, z, the hand's
    motion since z was chosen if ``policy_odometry``) -> ``PolicyOutput`` (action, goal pose,
    grasp logit, plan steps to go). ``latent_from_ee`` (B, 4, 4) is that motion; None means
    none (z chosen on this step)."""

    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config, use_time=config.policy_time)
        motion = HAND_MOTION_FEATURES if config.policy_odometry else 0
        self.head = mlp(
            self.encoder.feature_dim + 1 + config.z_dim + motion, config.policy_hidden, POLICY_OUT
        )

    def forward(
        self, obs: Observation, z: torch.Tensor, latent_from_ee: torch.Tensor | None = None
    ) -> PolicyOutput:
        return self.act(self.encoder(obs), obs.remaining, z, latent_from_ee)

    def act(
        self,
        state: torch.Tensor,
        remaining: torch.Tensor,
        z: torch.Tensor,
        latent_from_ee: torch.Tensor | None = None,
    ) -> PolicyOutput:
        """The head alone, on an encoded state (B, F): several latents per state reuse one
        encoder pass."""
        inputs = [state, self.encoder.time(remaining, state.dtype), z]
        if self.config.policy_odometry:
            if latent_from_ee is None:
                latent_from_ee = torch.eye(4, dtype=state.dtype, device=state.device)
                latent_from_ee = latent_from_ee.expand(state.shape[0], 4, 4)
            inputs.append(hand_motion_features(latent_from_ee.to(state.dtype)))
        return policy_output(self.head(torch.cat(inputs, dim=-1)))


class SingleObjectPolicy(nn.Module):
    """The policy for the last stretch to an isolated target: it sees only the target points
    (selected by the mask, see ``target_only_points``) and the joints, and returns a
    ``PolicyOutput`` like the plan-conditioned policy's."""

    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config, use_time=config.policy_time)
        self.head = mlp(self.encoder.feature_dim + 1, config.policy_hidden, POLICY_OUT)

    def forward(self, obs: Observation, target_groups: Groups | None = None) -> PolicyOutput:
        """``obs.groups`` (the whole cloud's) are not used; ``target_groups``: sampled from
        ``target_only_points(obs.points)``, the cloud it encodes."""
        target = Observation(target_only_points(obs.points), obs.joints, obs.remaining)
        s = self.encoder(target.with_groups(target_groups))
        t = self.encoder.time(obs.remaining, s.dtype)
        return policy_output(self.head(torch.cat([s, t], dim=-1)))
