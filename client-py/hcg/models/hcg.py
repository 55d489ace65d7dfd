"""The networks of HCG (hierarchical policies with latent plans): the state encoder, the plan
encoder that embeds an expert plan into a latent z, the plan-conditioned policy, the conditional
VAE plan sampler, the twin-headed plan critic, the option classifier and the single-object
policy. Each network owns its own state encoder.

Inputs, per batch entry: ``points`` (B, P, 4), x, y, z in metres in the current ``ee`` frame
and a mask channel (0 target, 1 obstacle); ``joints`` (B, 9), 7 arm + 2 finger; ``remaining``
(B,) steps left in the episode (any numeric dtype), fed as remaining / horizon to the critic and
the option classifier, and to the acting networks only when ``HCGConfig.policy_time`` is set.
Poses (actions, goals) are (B, 6): translation (m) and rotation vector (rad) in the current
``ee`` frame. Every network that encodes a state takes optional ``groups``: what its PointNet++
samples from the cloud (``StateEncoder.groups``), computed once per cloud and shared (every state
encoder of a preset samples alike; the single-object policy samples its target-only cloud).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from hcg.models.pointnet2 import (
    Groups,
    PointNet2Config,
    PointNet2Encoder,
    PointwiseMLP,
    gather_points,
    sample_groups,
)

POSE_DIM = 6


@dataclass(frozen=True)
class HCGConfig:
    """Sizes of every HCG network. ``num_points`` is the cloud size the preset is meant for (the
    env's ``num_points``); the networks accept any P. Hidden sizes are per-layer widths."""

    encoder: PointNet2Config
    num_points: int
    horizon: int = 50
    num_joints: int = 9
    z_dim: int = 64
    latent_dim: int = 2
    # Points of the cloud the plan encoder moves along the plan (evenly spaced picks; None: all).
    # It sees one cloud per plan step, so this sets most of its cost.
    plan_points: int | None = None
    plan_local_widths: tuple[int, ...] = (64, 128, 256)
    plan_global_widths: tuple[int, ...] = (64, 128, 256)
    plan_hidden: tuple[int, ...] = (256, 256)
    policy_hidden: tuple[int, ...] = (512, 256)
    sampler_hidden: tuple[int, ...] = (256, 256)
    critic_hidden: tuple[int, ...] = (256, 256)
    classifier_hidden: tuple[int, ...] = (256, 256)
    # Do the acting networks (policies, sampler) see the remaining time? Off by default: expert
    # demonstrations end within ~15 of the 50 steps, so a learned episode still going at step 20
    # would feed them a time they never saw. The critic and option classifier always see it (the
    # value of a state depends on the time left).
    policy_time: bool = False
    # Does the plan encoder's head also read each plan pose itself (``plan_pose_features``)?
    # Without them the poses reach z only through the moved clouds, each max-pooled, and at
    # cpu_small's 64 plan points a trained policy's turn toward the grasp came out nearly
    # unrelated to its expert's (README, "What the plan latent failed to carry").
    plan_poses: bool = False
    # Does the plan-conditioned policy read how the hand moved since its latent was chosen
    # (``hand_motion_features``)? The latent is held up to ``replan_every`` - 1 steps and
    # describes the plan in the hand frame of the step it was chosen at; without this the
    # policy has to infer from the cloud alone how far along that plan it already is.
    policy_odometry: bool = False
    # Does the sampler draw from a learned prior p(c | s) = N(m(s), diag s(s)^2) instead of
    # N(0, I) for every state? A head on the (detached) state features is fitted to where the
    # posterior puts the expert plans' encodings for that state; the ELBO is unchanged (a
    # departure from the paper's sampler, for drawing only).
    sampler_learned_prior: bool = False
    # With a learned prior, does its fit to the posterior also train the sampler's state
    # encoder? Off, the prior head reads detached features and learns only where the features
    # the ELBO and L_traj shaped put the plans; on, the features also learn to tell from the
    # state where the expert's plan lies (the encoder is shared as in a conditional VAE; the
    # posterior itself stays held fixed in the fit). Tried as run X (README): it cost both the
    # hierarchy and the plan-conditioned policy on validation, so it stays off.
    sampler_prior_grad: bool = False

    @classmethod
    def paper(cls) -> HCGConfig:
        """The method's sizes: 4096-point clouds, PointNet++ 512/256/128 centres to a 1024-d
        feature, z 64-d, a 2-d sampler latent, critic hidden 256; the plan encoder moves 1024 of
        the points along the plan (all 4096 at 25 plan steps and batch 64 would hold tens of GB of
        activations)."""
        return cls(encoder=PointNet2Config.paper(), num_points=4096, plan_points=1024)

    @classmethod
    def cpu_small(cls) -> HCGConfig:
        """Narrow networks for 512-point clouds, fast enough for CPU tests and smoke runs; the
        plan encoder reads its plan poses and the policy its hand motion (README)."""
        return cls(
            encoder=PointNet2Config.cpu_small(),
            num_points=512,
            plan_points=64,
            plan_local_widths=(16, 32, 64),
            plan_global_widths=(16, 32, 64),
            plan_hidden=(64,),
            policy_hidden=(128,),
            sampler_hidden=(64,),
            critic_hidden=(64, 64),
            classifier_hidden=(64,),
            plan_poses=True,
            policy_odometry=True,
        )

    @classmethod
    def preset(cls, name: str) -> HCGConfig:
        """``"paper"`` or ``"cpu_small"``."""
        presets = {"paper": cls.paper, "cpu_small": cls.cpu_small}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(presets)}")
        return presets[name]()


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    """Linear + ReLU per hidden width, then a linear output layer."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU(inplace=True)]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def normalised_time(remaining: torch.Tensor, horizon: int, dtype: torch.dtype) -> torch.Tensor:
    """Remaining steps (B,) -> remaining / horizon as (B, 1)."""
    return (remaining.to(dtype) / float(horizon)).reshape(-1, 1)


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


def broadcast_feature(feature: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A per-sample feature (B, F) expanded to the leading dims of ``like`` (B, ..., D)."""
    shape = (feature.shape[0],) + (1,) * (like.dim() - 2) + (feature.shape[-1],)
    return feature.reshape(shape).expand(*like.shape[:-1], feature.shape[-1])


def points_in_plan_frames(xyz_ee: torch.Tensor, ee_from_plan: torch.Tensor) -> torch.Tensor:
    """The cloud (B, P, 3), ``ee`` frame, seen from each plan pose (B, K, 4, 4): the inverse of
    ``ee_from_plan[k]`` applied to every point -> (B, K, P, 3)."""
    plan = ee_from_plan.to(xyz_ee.dtype)
    rotation = plan[:, :, None, :3, :3]  # (B, K, 1, 3, 3)
    translation = plan[:, :, None, :3, 3]  # (B, K, 1, 3)
    # plan_from_ee on row vectors: R^T (x - t) is (x - t) @ R.
    xyz = xyz_ee[:, None] - translation
    return (xyz.unsqueeze(-2) @ rotation).squeeze(-2)


class StateEncoder(nn.Module):
    """PointNet++ over the cloud, with the mask, the joints and the normalised remaining time as
    per-point features: (points, joints, remaining) -> (B, feature_dim). With ``use_time``
    False the time channel is held at 0."""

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

    def forward(
        self,
        points: torch.Tensor,
        joints: torch.Tensor,
        remaining: torch.Tensor,
        groups: Groups | None = None,
    ) -> torch.Tensor:
        b, p, _ = points.shape
        t = self.time(remaining, points.dtype)
        per_cloud = torch.cat([joints.to(points.dtype), t], dim=-1)
        features = torch.cat([points[..., 3:4], per_cloud.unsqueeze(1).expand(b, p, -1)], dim=-1)
        return self.pointnet(points[..., :3], features, groups)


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


HAND_MOTION_FEATURES = 9  # two rotation columns and the translation


def hand_motion_features(latent_from_ee: torch.Tensor) -> torch.Tensor:
    """The hand's pose (B, 4, 4) in the hand frame of the step its latent was chosen at, as
    (B, 9): the first two rotation columns and the translation in units of 10 cm."""
    b = latent_from_ee.shape[0]
    rotation = latent_from_ee[:, :3, :2].transpose(-1, -2).reshape(b, 6)
    return torch.cat([rotation, latent_from_ee[:, :3, 3] / PLAN_TRANSLATION_SCALE_M], dim=-1)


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

        def per_step(net: PointwiseMLP, x: torch.Tensor) -> torch.Tensor:
            # (B, K, P, C) -> one cloud per (B, K) entry -> max over its points -> (B, K, C_out)
            out = net(x.reshape(b * k, p, -1).transpose(1, 2).unsqueeze(-1).contiguous())
            return out.amax(dim=(2, 3)).reshape(b, k, -1)

        length = plan_length.to(device=points.device, dtype=torch.long).reshape(b, 1)
        valid = torch.arange(k, device=points.device) < length
        local = per_step(self.local, torch.cat([xyz, mask], dim=-1))
        global_steps = per_step(self.global_, torch.cat([xyz, mask, time], dim=-1))
        global_ = masked_max(global_steps, valid)  # max over every point of every valid step
        fused = [local, global_.unsqueeze(1).expand(b, k, -1)]
        if self.config.plan_poses:
            plan = ee_from_plan.to(points.dtype)
            fused.append(plan_pose_features(plan, plan_length, self.config.horizon))
        fused = torch.cat(fused, dim=-1)
        return masked_max(self.head(fused), valid)


def masked_max(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Max of ``x`` (B, K, C) over the K entries with ``valid`` (B, K) set; 0 where none is."""
    filled = torch.where(valid.unsqueeze(-1), x, torch.full_like(x, float("-inf")))
    out = filled.amax(dim=1)
    return torch.where(valid.any(dim=1, keepdim=True), out, torch.zeros_like(out))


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
        self,
        points: torch.Tensor,
        joints: torch.Tensor,
        remaining: torch.Tensor,
        z: torch.Tensor,
        groups: Groups | None = None,
        latent_from_ee: torch.Tensor | None = None,
    ) -> PolicyOutput:
        state = self.encoder(points, joints, remaining, groups)
        return self.act(state, remaining, z, latent_from_ee)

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


class PlanSampler(nn.Module):
    """Conditional VAE over latent plans: posterior q(c | s, z) with a ``latent_dim``-d c, and
    decoder z = D(s, c). ``sample`` draws c from the prior to propose plans for a state: N(0, I),
    or with ``sampler_learned_prior`` a Gaussian p(c | s) of its own head."""

    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config, use_time=config.policy_time)
        f = self.encoder.feature_dim
        self.posterior = mlp(f + config.z_dim, config.sampler_hidden, 2 * config.latent_dim)
        self.decoder = mlp(f + config.latent_dim, config.sampler_hidden, config.z_dim)
        self.prior = (
            mlp(f, config.sampler_hidden, 2 * config.latent_dim)
            if config.sampler_learned_prior
            else None
        )

    def encode_state(
        self,
        points: torch.Tensor,
        joints: torch.Tensor,
        remaining: torch.Tensor,
        groups: Groups | None = None,
    ) -> torch.Tensor:
        return self.encoder(points, joints, remaining, groups)

    def posterior_params(
        self, state: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, logvar) of q(c | s, z), each (B, latent_dim); logvar clamped to [-10, 10]."""
        mu, logvar = self.posterior(torch.cat([state, z], dim=-1)).chunk(2, dim=-1)
        return mu, logvar.clamp(-10.0, 10.0)

    def prior_params(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, logvar) of the prior p(c | s), each (B, latent_dim): zeros for N(0, I), else
        the prior head's, logvar clamped to [-10, 10]."""
        if self.prior is None:
            zero = state.new_zeros(state.shape[0], self.config.latent_dim)
            return zero, zero
        mean, logvar = self.prior(state).chunk(2, dim=-1)
        return mean, logvar.clamp(-10.0, 10.0)

    def decode(self, state: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """State features (B, F) and latents (B, ..., latent_dim) -> z (B, ..., z_dim)."""
        return self.decoder(torch.cat([broadcast_feature(state, c), c], dim=-1))

    def forward(
        self,
        points: torch.Tensor,
        joints: torch.Tensor,
        remaining: torch.Tensor,
        z: torch.Tensor,
        groups: Groups | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reconstructs z through a reparameterised c: (recon_z, mu, logvar)."""
        return self.reconstruct(points, joints, remaining, z, groups)[:3]

    def reconstruct(
        self,
        points: torch.Tensor,
        joints: torch.Tensor,
        remaining: torch.Tensor,
        z: torch.Tensor,
        groups: Groups | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
        """``forward`` with the learned prior beside it, what ``vae_loss`` takes: (recon_z, mu,
        logvar, (prior_mean, prior_logvar)), the last None for N(0, I)."""
        s = self.encode_state(points, joints, remaining, groups)
        mu, logvar = self.posterior_params(s, z)
        c = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        # By default the prior head reads the state features without moving them: it only
        # follows the posterior (``vae_loss``), and the encoder learns from the ELBO and L_traj
        # as before; ``sampler_prior_grad`` lets the fit train the encoder too.
        features = s if self.config.sampler_prior_grad else s.detach()
        prior = None if self.prior is None else self.prior_params(features)
        return self.decode(s, c), mu, logvar, prior

    def sample(
        self,
        points: torch.Tensor,
        joints: torch.Tensor,
        remaining: torch.Tensor,
        n: int,
        generator: torch.Generator | None = None,
        scale: float = 1.0,
    ) -> torch.Tensor:
        """``n`` plan latents per state from the prior: (B, n, z_dim)."""
        state = self.encode_state(points, joints, remaining)
        return self.sample_from_state(state, n, generator, scale)

    def sample_from_state(
        self,
        state: torch.Tensor,
        n: int,
        generator: torch.Generator | None = None,
        scale: float = 1.0,
    ) -> torch.Tensor:
        """``n`` plan latents per encoded state (B, F), c = m + scale * s * eps with the prior's
        mean m and deviation s (0 and 1 for N(0, I)): (B, n, z_dim). ``scale`` 1 is the prior
        the sampler was trained against; below 1 the draws stay nearer its mean, where the
        encoder put the expert's plans (``online.latent_scale``)."""
        shape = (state.shape[0], n, self.config.latent_dim)
        eps = torch.randn(shape, generator=generator, dtype=state.dtype, device=state.device)
        if self.prior is None:
            return self.decode(state, eps * scale)
        mean, logvar = self.prior_params(state)
        return self.decode(state, mean[:, None] + eps * (0.5 * logvar).exp()[:, None] * scale)

    def decode_prior_mean(self, state: torch.Tensor) -> torch.Tensor:
        """The plan at the prior's mean for each encoded state: (B, z_dim)."""
        return self.decode(state, self.prior_params(state)[0])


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

    def forward(
        self,
        points: torch.Tensor,
        joints: torch.Tensor,
        remaining: torch.Tensor,
        z: torch.Tensor,
        groups: Groups | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.encoder(points, joints, remaining, groups)
        t = normalised_time(remaining, self.config.horizon, s.dtype)
        x = torch.cat([broadcast_feature(torch.cat([s, t], dim=-1), z), z], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class OptionClassifier(nn.Module):
    """G(s): the logit (B,) of switching to the single-object policy."""

    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config)
        self.head = mlp(self.encoder.feature_dim, config.classifier_hidden, 1)

    def forward(
        self,
        points: torch.Tensor,
        joints: torch.Tensor,
        remaining: torch.Tensor,
        groups: Groups | None = None,
    ) -> torch.Tensor:
        return self.head(self.encoder(points, joints, remaining, groups)).squeeze(-1)


class SingleObjectPolicy(nn.Module):
    """The policy for the last stretch to an isolated target: it sees only the target points
    (selected by the mask, see ``target_only_points``) and the joints, and returns a
    ``PolicyOutput`` like the plan-conditioned policy's."""

    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config, use_time=config.policy_time)
        self.head = mlp(self.encoder.feature_dim + 1, config.policy_hidden, POLICY_OUT)

    def forward(
        self,
        points: torch.Tensor,
        joints: torch.Tensor,
        remaining: torch.Tensor,
        groups: Groups | None = None,
    ) -> PolicyOutput:
        """``groups``: sampled from ``target_only_points(points)``, the cloud it encodes."""
        s = self.encoder(target_only_points(points), joints, remaining, groups)
        t = self.encoder.time(remaining, s.dtype)
        return policy_output(self.head(torch.cat([s, t], dim=-1)))
