"""Losses and targets of the HCG method: the gripper point-matching pose loss (with the
differentiable rotation-vector maps it needs), the plan sampler's ELBO, the critic's mixed
TD / Monte-Carlo target (and the target networks' Polyak step), and the option classifier's
masked cross-entropy.

Poses are 6 numbers ``[dx, dy, dz, rx, ry, rz]``: a translation in metres and a rotation vector
(axis * angle, radians) in the current ``ee`` frame, as the env's actions are.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# The pose loss's control points (hand frame, metres): the paper's Panda gripper points, the
# hand origin, the finger roots and two pairs along the open fingers. They are the loss's own
# definition, not the hand's geometry (that is the server's, ``Client.hand()``), and stay
# fixed so that training does not change; the numbers they share with the hand (the opening
# y = +-0.04, the finger roots z = 0.0584) are checked against the server's by
# tests/test_hand_geometry.py. 0.0934 and 0.1134 are the loss's points only.
PANDA_GRIPPER_POINTS_M = (
    (0.0, 0.0, 0.0),
    (0.0, 0.04, 0.0584),
    (0.0, -0.04, 0.0584),
    (0.0, 0.04, 0.0934),
    (0.0, -0.04, 0.0934),
    (0.0, 0.04, 0.1134),
    (0.0, -0.04, 0.1134),
)

# Below this squared angle (rad^2) the Rodrigues coefficients use their Taylor series.
_SMALL_ANGLE_SQ = 1e-6


def panda_gripper_points(dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """The Panda gripper control points (G, 3), hand frame, metres."""
    return torch.tensor(PANDA_GRIPPER_POINTS_M, dtype=dtype, device=device)


def rotvec_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) -> rotation matrices (..., 3, 3) by Rodrigues' formula;
    differentiable everywhere, including at the zero rotation."""
    theta_sq = (rotvec * rotvec).sum(-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    a = torch.where(small, 1.0 - theta_sq / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1)
    skew = skew.reshape(*rotvec.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a[..., None, None] * skew + b[..., None, None] * (skew @ skew)


def pose6_to_matrix(pose6: torch.Tensor) -> torch.Tensor:
    """Poses (..., 6) [translation m, rotation vector rad] -> homogeneous transforms (..., 4, 4)."""
    out = torch.zeros(*pose6.shape[:-1], 4, 4, dtype=pose6.dtype, device=pose6.device)
    out[..., :3, :3] = rotvec_to_matrix(pose6[..., 3:])
    out[..., :3, 3] = pose6[..., :3]
    out[..., 3, 3] = 1.0
    return out


def transform_gripper_points(pose6: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Gripper points (G, 3) moved by poses (..., 6) -> (..., G, 3), in the poses' frame."""
    rotation = rotvec_to_matrix(pose6[..., 3:])
    return points @ rotation.transpose(-1, -2) + pose6[..., None, :3]


def pose_loss(
    pred6: torch.Tensor, target6: torch.Tensor, gripper_points: torch.Tensor | None = None
) -> torch.Tensor:
    """Point-matching loss: the gripper control points (G, 3), hand frame, metres, moved by the
    predicted and by the target pose (B, 6); the mean over samples and points of their L1
    distance (metres). ``gripper_points`` defaults to the Panda points. Exactly 0 for equal
    poses."""
    if gripper_points is None:
        gripper_points = panda_gripper_points(pred6.dtype, pred6.device)
    pred = transform_gripper_points(pred6, gripper_points)
    target = transform_gripper_points(target6, gripper_points)
    return (pred - target).abs().sum(-1).mean()


def rotation_loss(pred6: torch.Tensor, target6: torch.Tensor) -> torch.Tensor:
    """L1 distance of the rotation vectors (radians, summed over the axes, mean over samples).
    The point-matching loss weighs a turn by its lever arm: the control points lie in the hand's
    y-z plane, at most 4 cm off the approach axis, so a small turn about that axis costs 0.037
    per radian there, a third of one about x (0.109), and a policy under that loss alone learns
    to barely turn."""
    return (pred6[..., 3:] - target6[..., 3:]).abs().sum(-1).mean()


def vae_loss(
    recon_z: torch.Tensor,
    z: torch.Tensor,
    mu: torch.Tensor,
    logvar: torch.Tensor,
    kl_weight: float = 0.02,
    free_nats: float = 0.0,
    prior: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Negative ELBO of the plan sampler: squared reconstruction error of z plus ``kl_weight``
    times KL(N(mu, exp(logvar)) || N(0, I)), each summed over its dimensions and averaged over
    the batch. With ``free_nats`` > 0 each latent dimension's batch-mean KL is penalised only
    above that many nats ("free bits"), which keeps the posterior from collapsing onto the
    prior before the decoder has learnt to use it. With ``prior`` = (mean, logvar), a learned
    p(c | s) per sample, that prior is fitted to the posterior held fixed, KL(q || p) in full
    (no free nats, no weight), beside the ELBO, which is unchanged: the posterior stays pulled
    toward N(0, I), which keeps c bounded (pulled toward a prior that followed it, the
    posterior drifted and the reconstruction diverged), and the learned prior is where draws
    are taken. Returns (total, {"recon": ..., "kl": ...}) with the unclamped KL, and
    "prior_fit" with a learned prior."""
    recon = ((recon_z - z) ** 2).sum(-1).mean()
    # ``gaussian_kl`` against N(0, I), written as before it existed: the same float operations,
    # so runs without a learned prior train bit for bit as they did.
    kl_per_dim = (-0.5 * (1.0 + logvar - mu * mu - logvar.exp())).mean(0)
    penalised = kl_per_dim.clamp_min(free_nats).sum() if free_nats > 0 else kl_per_dim.sum()
    total = recon + kl_weight * penalised
    parts = {"recon": recon, "kl": kl_per_dim.sum()}
    if prior is None:
        return total, parts
    p_mean, p_logvar = prior
    fit = gaussian_kl(mu.detach(), logvar.detach(), p_mean, p_logvar).sum(-1).mean()
    parts["prior_fit"] = fit
    return total + fit, parts


def gaussian_kl(mu, logvar, p_mean, p_logvar) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(p_mean, exp(p_logvar))) per dimension, elementwise."""
    ratio = (logvar.exp() + (mu - p_mean) ** 2) / p_logvar.exp()
    return 0.5 * (p_logvar - logvar + ratio - 1.0)


def discounted_final_reward(
    final_reward: torch.Tensor, steps_to_end: torch.Tensor, gamma: float = 0.99
) -> torch.Tensor:
    """The Monte-Carlo return of a sparse-reward episode: gamma^(T - t) * r_T, with
    ``steps_to_end`` = T - t."""
    return final_reward * gamma ** steps_to_end.to(final_reward.dtype)


def critic_target(
    reward: torch.Tensor,
    done: torch.Tensor,
    next_q_max: torch.Tensor,
    mc_return: torch.Tensor,
    gamma: float = 0.99,
) -> torch.Tensor:
    """The critic's regression target (no gradient): the mean of the one-step TD target
    r + gamma * (1 - done) * max_z' Q(s', z') and the Monte-Carlo return ``mc_return``
    (gamma^(T - t) * r_T, see ``discounted_final_reward``)."""
    with torch.no_grad():
        not_done = 1.0 - done.to(reward.dtype)
        td = reward + gamma * not_done * next_q_max
        return 0.5 * td + 0.5 * mc_return


def soft_update(net: torch.nn.Module, target: torch.nn.Module, tau: float) -> None:
    """Moves every parameter of ``target`` a fraction ``tau`` towards ``net``'s (Polyak)."""
    with torch.no_grad():
        for p, t in zip(net.parameters(), target.parameters(), strict=True):
            t.lerp_(p, tau)


def option_loss(
    logits: torch.Tensor, success_labels: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Binary cross-entropy of the option classifier's logits against success labels, averaged
    over the steps with ``mask`` set only (those after the switch point); 0 when none is."""
    keep = mask.to(torch.bool)
    # Masked-out entries are replaced before the loss, so even NaNs there cannot leak in.
    safe_logits = torch.where(keep, logits, torch.zeros_like(logits))
    labels = torch.where(keep, success_labels.to(logits.dtype), torch.zeros_like(logits))
    bce = F.binary_cross_entropy_with_logits(safe_logits, labels, reduction="none")
    bce = torch.where(keep, bce, torch.zeros_like(bce))
    return bce.sum() / keep.sum().clamp_min(1).to(logits.dtype)
