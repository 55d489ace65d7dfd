"""The plan encoder: an expert plan (poses in the current ``ee`` frame) with the current cloud
-> the plan latent z, and the features it reads (the cloud seen from each plan pose, each pose
as numbers)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from hcg.models.layers import masked_max, mlp
from hcg.models.pointnet2 import PointwiseMLP, max_over
from hcg.models.sizes import HCGConfig


def resample_plan(ee_from_plan: np.ndarray, length: int, k: int) -> tuple[np.ndarray, int]:
    """The poses the plan encoder reads from a plan of ``length`` poses (one plan, numpy): at
    most ``k`` of them, evenly spaced, first and last (the grasp) kept; identity-padded to
    (k, 4, 4)."""
    out = np.broadcast_to(np.eye(4, dtype=np.float32), (k, 4, 4)).copy()
    if length == 0:
        return out, 0
    pick = np.unique(np.round(np.linspace(0, length - 1, min(length, k))).astype(int))
    out[: len(pick)] = ee_from_plan[pick]
    return out, len(pick)


def resample_episode_plans(ep: dict, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``resample_plan`` for every step of a dataset episode (its ``ee_from_plan`` and
    ``plan_length``): the poses (T, k, 4, 4) and their counts (T,)."""
    n = ep["points"].shape[0]
    plans = np.empty((n, k, 4, 4), np.float32)
    lengths = np.empty(n, np.int64)
    for t in range(n):
        plans[t], lengths[t] = resample_plan(ep["ee_from_plan"][t], int(ep["plan_length"][t]), k)
    return plans, lengths


def points_in_plan_frames(xyz_ee: torch.Tensor, ee_from_plan: torch.Tensor) -> torch.Tensor:
    """The cloud (B, P, 3), ``ee`` frame, seen from each plan pose (B, K, 4, 4): the inverse of
    ``ee_from_plan[k]`` applied to every point -> (B, K, P, 3)."""
    plan = ee_from_plan.to(xyz_ee.dtype)
    rotation = plan[:, :, None, :3, :3]  # (B, K, 1, 3, 3)
    translation = plan[:, :, None, :3, 3]  # (B, K, 1, 3)
    # plan_from_ee on row vectors: R^T (x - t) is (x - t) @ R.
    xyz = xyz_ee[:, None] - translation
    return (xyz.unsqueeze(-2) @ rotation).squeeze(-2)


PLAN_POSE_FEATURES = 11  # per plan step: two rotation columns, translation, time, last flag
PLAN_TRANSLATION_SCALE_M = 0.1  # plan translations are fed in units of 10 cm


def plan_pose_features(ee_from_plan: torch.Tensor, plan_length: torch.Tensor, horizon: int):
    """Each plan pose (B, K, 4, 4), ``ee`` frame, as numbers a network reads well -> (B, K, 11):
    the first two columns of its rotation (a continuous 6-d rotation code), its translation in
    units of 10 cm, the step's time k / horizon and a flag on the plan's last pose (the grasp)."""
    b, k = ee_from_plan.shape[:2]
    rotation = ee_from_plan[..., :3, :2].transpose(-1, -2).reshape(b, k, 6)
    translation = ee_from_plan[..., :3, 3] / PLAN_TRANSLATION_SCALE_M
    step = torch.arange(k, device=ee_from_plan.device)
    time = (step.to(ee_from_plan.dtype) / float(horizon)).expand(b, k)
    last = plan_length.to(device=ee_from_plan.device, dtype=torch.long).reshape(b, 1) - 1
    is_last = (step.reshape(1, k) == last).to(ee_from_plan.dtype)
    return torch.cat([rotation, translation, time[..., None], is_last[..., None]], dim=-1)


class PlanEncoder(nn.Module):
    """Embeds an expert plan into z (B, z_dim). The current cloud is moved into each plan
    waypoint's frame (inverse of ``ee_from_plan[k]`` applied to xyz), giving a cloud trajectory.
    A local PointNet encodes each step; a global PointNet (with a time channel k / horizon)
    max-pools over every point of every valid step. Per step, [local, global] goes through an
    MLP to z_dim, then z is the max over the valid steps. GroupNorm statistics are per step
    cloud, so padded steps (index >= plan_length) cannot change z. An empty plan gives z = 0.
    With ``config.plan_poses`` the head also reads each step's pose (``plan_pose_features``)."""

    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        groups = config.encoder.norm_groups
        self.local = PointwiseMLP(4, config.plan_local_widths, groups)
        self.global_ = PointwiseMLP(5, config.plan_global_widths, groups)
        poses = PLAN_POSE_FEATURES if config.plan_poses else 0
        self.head = mlp(
            self.local.out_channels + self.global_.out_channels + poses,
            config.plan_hidden,
            config.z_dim,
        )

    def forward(
        self, points: torch.Tensor, ee_from_plan: torch.Tensor, plan_length: torch.Tensor
    ) -> torch.Tensor:
        keep = self.config.plan_points
        if keep is not None and points.shape[1] > keep:
            pick = torch.linspace(0, points.shape[1] - 1, keep, device=points.device).long()
            points = points[:, pick]
        b, p, _ = points.shape
        k = ee_from_plan.shape[1]
        xyz = points_in_plan_frames(points[..., :3], ee_from_plan)
        mask = points[:, None, :, 3:4].expand(b, k, p, 1)
        step = torch.arange(k, device=points.device, dtype=points.dtype)
        time = (step / float(self.config.horizon)).reshape(1, k, 1, 1).expand(b, k, p, 1)

        length = plan_length.to(device=points.device, dtype=torch.long).reshape(b, 1)
        valid = torch.arange(k, device=points.device) < length
        # Only the valid steps' clouds go through the point MLPs (GroupNorm is per step cloud,
        # so each valid step's features are what they would be beside the padding); padded
        # steps get zeros, which every use below masks out. Late in an episode most of the K
        # steps are padding.
        rows = valid.reshape(-1).nonzero().squeeze(1)

        def per_step(net: PointwiseMLP, x: torch.Tensor) -> torch.Tensor:
            # (B, K, P, C) -> one cloud per valid (B, K) entry -> max over its points
            clouds = x.reshape(b * k, p, -1).index_select(0, rows)
            out = max_over(net(clouds.transpose(1, 2).unsqueeze(-1).contiguous()), (2, 3))
            every = out.new_zeros(b * k, out.shape[1]).index_copy(0, rows, out)
            return every.reshape(b, k, -1)

        local = per_step(self.local, torch.cat([xyz, mask], dim=-1))
        global_steps = per_step(self.global_, torch.cat([xyz, mask, time], dim=-1))
        global_ = masked_max(global_steps, valid)  # max over every point of every valid step
        fused = [local, global_.unsqueeze(1).expand(b, k, -1)]
        if self.config.plan_poses:
            plan = ee_from_plan.to(points.dtype)
            fused.append(plan_pose_features(plan, plan_length, self.config.horizon))
        fused = torch.cat(fused, dim=-1)
        return masked_max(self.head(fused), valid)
