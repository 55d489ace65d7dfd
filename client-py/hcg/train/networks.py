"""All HCG networks of a run in one object, saved to and loaded from one file (``models.pt``):
the plan encoder and plan-conditioned policy (trained jointly), the BC policy (a latent-free
baseline), the plan sampler, the twin critic with its target copy, the option classifier and
the single-object policy."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import torch
from torch import nn

from hcg.models import (
    HCGConfig,
    OptionClassifier,
    PlanConditionedPolicy,
    PlanCritic,
    PlanEncoder,
    PlanSampler,
    SingleObjectPolicy,
)

NAMES = ("plan_encoder", "policy", "bc_policy", "sampler", "critic", "classifier", "single")


class Networks(nn.Module):
    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        self.plan_encoder = PlanEncoder(config)
        self.policy = PlanConditionedPolicy(config)
        self.bc_policy = PlanConditionedPolicy(config)  # always fed z = 0
        self.sampler = PlanSampler(config)
        self.critic = PlanCritic(config)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.classifier = OptionClassifier(config)
        self.single = SingleObjectPolicy(config)

    def zero_z(self, batch: int, device: torch.device) -> torch.Tensor:
        return torch.zeros(batch, self.config.z_dim, device=device)


def seeded_networks(config: HCGConfig, seed: int) -> Networks:
    """Freshly initialised networks, the same for the same seed (the 'untrained' baseline)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return Networks(config)


def save_atomic(obj, path: str | Path) -> None:
    """torch.save to a temporary name, then rename: a killed run never leaves half a file."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def save_networks(nets: Networks, path: str | Path, trained: dict[str, bool]) -> None:
    save_atomic({"state": nets.state_dict(), "trained": trained}, path)


def load_networks(
    config: HCGConfig, path: str | Path, device: torch.device
) -> tuple[Networks, dict[str, bool]]:
    nets = Networks(config)
    data = torch.load(path, map_location="cpu", weights_only=False)
    nets.load_state_dict(data["state"])
    return nets.to(device), data["trained"]
