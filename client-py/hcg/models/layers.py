"""Small pieces several HCG networks share: the MLP head, the normalised time feature, a
per-sample feature broadcast over several latents, and a max over the valid entries."""

from __future__ import annotations

import torch
from torch import nn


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


def broadcast_feature(feature: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A per-sample feature (B, F) expanded to the leading dims of ``like`` (B, ..., D)."""
    shape = (feature.shape[0],) + (1,) * (like.dim() - 2) + (feature.shape[-1],)
    return feature.reshape(shape).expand(*like.shape[:-1], feature.shape[-1])


def masked_max(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Max of ``x`` (B, K, C) over the K entries with ``valid`` (B, K) set; 0 where none is."""
    filled = torch.where(valid.unsqueeze(-1), x, torch.full_like(x, float("-inf")))
    out = filled.amax(dim=1)
    return torch.where(valid.any(dim=1, keepdim=True), out, torch.zeros_like(out))
