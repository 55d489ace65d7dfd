"""PointNet++ in plain torch: farthest-point sampling, ball query, grouping, set-abstraction
layers with GroupNorm, and the encoder that stacks them into one global feature per cloud.

Clouds are channels-last: ``xyz`` (B, N, 3) in metres, per-point features (B, N, C). Sampling and
neighbour search carry no gradient (they return indices); the shared MLPs do. They depend on the
cloud's xyz alone, so ``sample_groups`` can compute them once per cloud (before training, or once
for every network that reads the same observation) and the encoders take them as ``groups``:
in a small CPU encoder they are most of its forward pass. The server computes the same indices
beside each observation's cloud when a pool asks (``grouping_levels`` gives the pool option;
docs/envs.md#grouping), bit for bit on the same float32 coordinates.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from hcg.models.sizes import PointNet2Config, SetAbstractionConfig


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances (B, S, N) between ``a`` (B, S, 3) and ``b`` (B, N, 3)."""
    d2 = (a * a).sum(-1, keepdim=True) + (b * b).sum(-1).unsqueeze(1) - 2.0 * a @ b.transpose(1, 2)
    return d2.clamp_min(0.0)


@torch.no_grad()
def farthest_point_sample(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """Indices (B, npoint) of ``npoint`` points picked greedily, each the farthest from those
    already picked; starts at point 0. Distinct as long as the cloud has ``npoint`` distinct
    points."""
    b, n, _ = xyz.shape
    if not 0 < npoint <= n:
        raise ValueError(f"npoint must be in 1..{n}, got {npoint}")
    idx = torch.empty(b, npoint, dtype=torch.long, device=xyz.device)
    nearest_d2 = torch.full((b, n), math.inf, dtype=xyz.dtype, device=xyz.device)
    farthest = torch.zeros(b, dtype=torch.long, device=xyz.device)
    rows = torch.arange(b, device=xyz.device)
    for i in range(npoint):
        idx[:, i] = farthest
        centre = xyz[rows, farthest].unsqueeze(1)  # (B, 1, 3)
        nearest_d2 = torch.minimum(nearest_d2, ((xyz - centre) ** 2).sum(-1))
        farthest = nearest_d2.argmax(-1)
    return idx


# Elements (batch x centres x points) of one chunk of ``ball_query``'s distances: each of its
# few temporaries then holds at most 16 MB of float32, whatever the batch and cloud (the paper's
# first level, 512 centres on 4096 points at batch 64, goes in 32 chunks of 16 centres).
BALL_QUERY_CHUNK_ELEMENTS = 1 << 22


def direct_square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances (B, S, N) between ``a`` (B, S, 3) and ``b`` (B, N, 3), each summed
    directly from the coordinate differences, ``((a_x - b_x)^2 + (a_y - b_y)^2) + (a_z -
    b_z)^2`` in the inputs' dtype: the arithmetic of ``farthest_point_sample`` (and of the
    server's grouping), unlike ``square_distance``'s expansion."""
    d2 = None
    for axis in range(3):
        diff = a[..., axis].unsqueeze(-1) - b[..., axis].unsqueeze(1)
        diff = diff.mul_(diff)
        d2 = diff if d2 is None else d2.add_(diff)
    return d2


@torch.no_grad()
def ball_query(
    radius_m: float, nsample: int, xyz: torch.Tensor, centres: torch.Tensor
) -> torch.Tensor:
    """Indices (B, S, nsample) of up to ``nsample`` points of ``xyz`` (B, N, 3) within
    ``radius_m`` of each centre (B, S, 3), lowest indices first. Short balls are padded with
    their first index; an empty ball falls back to the centre's nearest point (lowest index on
    ties).

    Distances are summed directly from the coordinate differences (``direct_square_distance``),
    not by the matrix expansion a^2 + b^2 - 2ab of ``square_distance``: the expansion's rounding
    depends on the matmul's blocking, so no other code (the server's grouping, in Rust) can
    reproduce it bit for bit, and a point at the radius would fall in or out by how the BLAS
    summed. Direct sums are the same in every implementation, and the server computes these
    indices exactly. ``d2 <= radius_m ** 2`` compares float32 with the radius squared in float64
    then rounded to float32 (torch's rule for a tensor and a Python float). The centres go in
    chunks (``BALL_QUERY_CHUNK_ELEMENTS``), so memory stays bounded."""
    b, n, _ = xyz.shape
    s = centres.shape[1]
    k = min(nsample, n)
    chunk = max(1, BALL_QUERY_CHUNK_ELEMENTS // max(1, b * n))
    order = torch.arange(n, device=xyz.device)
    parts = []
    for start in range(0, s, chunk):
        d2 = direct_square_distance(centres[:, start : start + chunk], xyz)  # (B, s, N)
        key = torch.where(d2 <= radius_m * radius_m, order, n)
        idx = key.topk(k, dim=-1, largest=False, sorted=True).values  # (B, s, k)
        first = idx[..., :1]
        first = torch.where(first == n, d2.argmin(-1, keepdim=True), first)
        idx = torch.where(idx == n, first, idx)
        if k < nsample:
            idx = torch.cat([idx, first.expand(*first.shape[:-1], nsample - k)], dim=-1)
        parts.append(idx)
    if not parts:
        return torch.empty(b, 0, nsample, dtype=torch.long, device=xyz.device)
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


def max_over(x: torch.Tensor, dims: tuple[int, ...]) -> torch.Tensor:
    """The max of ``x`` over the adjacent ``dims``, by ``max`` with indices: its gradient goes
    to one maximal entry where ``amax``'s is shared among ties, which on a CPU costs more than
    the max itself. The two agree wherever the ties are copies of one input (a ball padded
    with its first neighbour), as the copies' gradients are summed back into it; ties of
    ReLU's zeros get no gradient either way."""
    if len(dims) > 1:
        x = x.flatten(dims[0], dims[-1])
    return x.max(dim=dims[0]).values


def gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``points`` (B, N, C) picked by ``idx`` (B, ...) into (B, ..., C)."""
    b, _, c = points.shape
    flat = idx.reshape(b, -1, 1).expand(-1, -1, c)
    return torch.gather(points, 1, flat).reshape(*idx.shape, c)


# Per set-abstraction level, the indices its forward pass would pick: centres (B, S) into that
# level's input points and each centre's ball (B, S, K) into the same points.
Groups = tuple[tuple[torch.Tensor, torch.Tensor], ...]


@torch.no_grad()
def sample_groups(config: PointNet2Config, xyz: torch.Tensor) -> Groups:
    """What the encoder of ``config`` samples from clouds ``xyz`` (B, N, 3), level by level
    (each level on the previous level's centres)."""
    groups = []
    for level in config.levels:
        centre_idx = farthest_point_sample(xyz, min(level.npoint, xyz.shape[1]))
        centres = gather_points(xyz, centre_idx)
        groups.append((centre_idx, ball_query(level.radius_m, level.nsample, xyz, centres)))
        xyz = centres
    return tuple(groups)


def grouping_levels(
    config: PointNet2Config, num_points: int | None = None
) -> tuple[tuple[int, float, int], ...]:
    """The pool option ``grouping`` that makes the server send, with every observation, the
    groups ``sample_groups(config, xyz)`` computes (``pack_groups`` layout, uint16): one
    ``(npoint, radius_m, nsample)`` per level. With ``num_points``, each ``npoint`` is capped at
    the level's input size as ``sample_groups`` caps it (the server refuses an npoint past it),
    e.g. ``make_vec(address, 8, num_points=512, grouping=grouping_levels(config, 512))``."""
    levels, n = [], num_points
    for level in config.levels:
        npoint = level.npoint if n is None else min(level.npoint, n)
        levels.append((npoint, float(level.radius_m), level.nsample))
        n = npoint
    return tuple(levels)


def pack_groups(groups: Groups) -> torch.Tensor:
    """Groups as one int16 row per cloud (B, G), for storing beside a dataset's clouds. The
    server's ``groups`` observation has this layout (as uint16)."""
    flat = [idx.reshape(idx.shape[0], -1) for level in groups for idx in level]
    return torch.cat(flat, dim=1).to(torch.int16)


def unpack_groups(config: PointNet2Config, packed: torch.Tensor, num_points: int) -> Groups:
    """The inverse of ``pack_groups`` for clouds of ``num_points`` points."""
    sizes, n = [], num_points
    for level in config.levels:
        n = min(level.npoint, n)
        sizes.append((n, level.nsample))
    expected = sum(s * (1 + k) for s, k in sizes)
    if packed.shape[1] != expected:
        raise ValueError(f"packed groups hold {packed.shape[1]} indices, expected {expected}")
    groups, at, packed = [], 0, packed.long()
    for s, k in sizes:
        groups.append(
            (packed[:, at : at + s], packed[:, at + s : at + s * (1 + k)].reshape(-1, s, k))
        )
        at += s * (1 + k)
    return tuple(groups)


def group_norm(channels: int, groups: int) -> nn.GroupNorm:
    """GroupNorm with the largest group count <= ``groups`` that divides ``channels``."""
    return nn.GroupNorm(math.gcd(channels, groups), channels)


class PointwiseMLP(nn.Module):
    """Shared per-point MLP on channels-first tensors (B, C, H, W): 1x1 convolutions, each
    followed by GroupNorm and ReLU. Normalisation statistics are per sample (per B entry)."""

    def __init__(self, in_channels: int, widths: tuple[int, ...], norm_groups: int):
        super().__init__()
        layers: list[nn.Module] = []
        for width in widths:
            layers += [
                nn.Conv2d(in_channels, width, 1, bias=False),
                group_norm(width, norm_groups),
                nn.ReLU(inplace=True),
            ]
            in_channels = width
        self.net = nn.Sequential(*layers)
        self.out_channels = in_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class SetAbstraction(nn.Module):
    """One PointNet++ level: sample centres by FPS, group neighbours by ball query, run the shared
    MLP on (neighbour xyz relative to its centre, neighbour features), max-pool each ball."""

    def __init__(self, config: SetAbstractionConfig, in_features: int, norm_groups: int):
        super().__init__()
        self.config = config
        self.mlp = PointwiseMLP(3 + in_features, config.widths, norm_groups)
        self.out_features = self.mlp.out_channels

    def forward(
        self,
        xyz: torch.Tensor,
        features: torch.Tensor | None,
        group: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 3), (B, N, C) or None -> centres (B, S, 3), their features (B, S, C_out).
        ``group``: this level's (centre, ball) indices from ``sample_groups``, else sampled."""
        cfg = self.config
        if group is None:
            centre_idx = farthest_point_sample(xyz, min(cfg.npoint, xyz.shape[1]))
            centres = gather_points(xyz, centre_idx)
            ball_idx = ball_query(cfg.radius_m, cfg.nsample, xyz, centres)
        else:
            centre_idx, ball_idx = group
            centres = gather_points(xyz, centre_idx)
        grouped = gather_points(xyz, ball_idx) - centres.unsqueeze(2)  # (B, S, K, 3)
        if features is not None:
            grouped = torch.cat([grouped, gather_points(features, ball_idx)], dim=-1)
        # Neighbours before centres, (B, C, K, S): the max over each ball then runs across
        # contiguous centres instead of along rows of K, several times faster on a CPU; the
        # 1x1 convolutions and the per-sample GroupNorm do not care which way the grid lies.
        out = self.mlp(grouped.permute(0, 3, 2, 1).contiguous())  # (B, C_out, K, S)
        return centres, max_over(out, (2,)).transpose(1, 2)


class GlobalSetAbstraction(nn.Module):
    """The last PointNet++ level: the shared MLP over every point (xyz, features), max-pooled
    into one vector per cloud."""

    def __init__(self, in_features: int, widths: tuple[int, ...], norm_groups: int):
        super().__init__()
        self.mlp = PointwiseMLP(3 + in_features, widths, norm_groups)
        self.out_features = self.mlp.out_channels

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None) -> torch.Tensor:
        """(B, N, 3), (B, N, C) or None -> (B, C_out)."""
        x = xyz if features is None else torch.cat([xyz, features], dim=-1)
        out = self.mlp(x.transpose(1, 2).unsqueeze(-1).contiguous())  # (B, C_out, N, 1)
        return max_over(out, (2, 3))


class PointNet2Encoder(nn.Module):
    """Set-abstraction levels, the global level, then Linear + GroupNorm + ReLU to
    ``config.feature_dim``: a cloud (B, N, 3) with features (B, N, C) -> (B, feature_dim)."""

    def __init__(self, config: PointNet2Config, in_features: int):
        super().__init__()
        self.config = config
        self.in_features = in_features
        levels = []
        channels = in_features
        for level in config.levels:
            sa = SetAbstraction(level, channels, config.norm_groups)
            levels.append(sa)
            channels = sa.out_features
        self.levels = nn.ModuleList(levels)
        self.global_level = GlobalSetAbstraction(channels, config.global_widths, config.norm_groups)
        self.fc = nn.Sequential(
            nn.Linear(self.global_level.out_features, config.feature_dim, bias=False),
            group_norm(config.feature_dim, config.norm_groups),
            nn.ReLU(inplace=True),
        )
        self.feature_dim = config.feature_dim

    def forward(
        self,
        xyz: torch.Tensor,
        features: torch.Tensor | None = None,
        groups: Groups | None = None,
    ) -> torch.Tensor:
        """``groups``: ``sample_groups(self.config, xyz)``, when the caller has it already."""
        if features is not None and features.shape[-1] != self.in_features:
            raise ValueError(f"expected {self.in_features} features, got {features.shape[-1]}")
        if groups is not None and len(groups) != len(self.levels):
            raise ValueError(f"expected groups for {len(self.levels)} levels, got {len(groups)}")
        for i, level in enumerate(self.levels):
            xyz, features = level(xyz, features, None if groups is None else groups[i])
        return self.fc(self.global_level(xyz, features))
