"""All HCG networks of a run in one object, saved to and loaded from one file (``models.pt``):
the plan encoder and plan-conditioned policy (trained jointly), the BC policy (a latent-free
baseline), the plan sampler, the twin critic with its target copy, the option classifier and
the single-object policy. Every file this package saves (``models.pt``, the checkpoints) holds
only tensors and plain Python values, so it loads with ``torch.load(..., weights_only=True)``:
no pickled code runs on load (``load_checkpoint``)."""

from __future__ import annotations

import copy
import dataclasses
import io
import os
import pickle
from pathlib import Path

import torch
from torch import nn

from hcg import killpoints
from hcg.data.files import fsync_dir
from hcg.models.critic import PlanCritic
from hcg.models.option import OptionClassifier
from hcg.models.plan_encoder import PlanEncoder
from hcg.models.policies import PlanConditionedPolicy, SingleObjectPolicy
from hcg.models.sampler import PlanSampler
from hcg.models.sizes import HCGConfig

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


def untrained_networks(config: HCGConfig, run_seed: int) -> Networks:
    """The 'untrained' row's networks of a run seeded ``run_seed``: seeded with it + 1, so
    they differ from the run's own initialisation."""
    return seeded_networks(config, run_seed + 1)


def acting_networks(
    config: HCGConfig, run_seed: int, path: str | Path, device: torch.device
) -> tuple[Networks, Networks, dict[str, bool]]:
    """A run's networks for acting, both in eval mode on ``device``: its trained ones from
    ``path``, the untrained row's, and which phases trained them."""
    nets, trained = load_networks(config, path, device)
    untrained = untrained_networks(config, run_seed).to(device)
    return nets.eval(), untrained.eval(), trained


def load_checkpoint(path: str | Path) -> dict:
    """A file written by ``save_atomic``, loaded with ``weights_only=True`` onto the CPU."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise ValueError(
            f"{path} holds more than tensors and plain values (an older hcg wrote numpy objects "
            "into checkpoints); delete it to redo that phase, or load it yourself with "
            f"torch.load(weights_only=False) if you trust the file: {e}"
        ) from None


def save_atomic(obj, path: str | Path, site: str | None = None) -> None:
    """torch.save to a temporary name, fsynced, then renamed over ``path`` (and the folder
    fsynced): a killed run never leaves half a file, and a finished one survives a power
    loss. ``site``: the ``hcg.killpoints`` site this write counts at (the kill tests)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # e.g. a run's checkpoints/, not made yet
    tmp = path.with_suffix(path.suffix + ".tmp")
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    with open(tmp, "wb") as f:
        if site is None:
            f.write(buffer.getbuffer())
        else:
            killpoints.write(site, buffer.getvalue(), f.write)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)
    if site is not None:
        killpoints.written(site)


def save_networks(nets: Networks, path: str | Path, trained: dict[str, bool]) -> None:
    save_atomic({"state": nets.state_dict(), "trained": trained}, path)


def load_networks(
    config: HCGConfig, path: str | Path, device: torch.device
) -> tuple[Networks, dict[str, bool]]:
    nets = Networks(config)
    data = load_checkpoint(path)
    try:
        nets.load_state_dict(data["state"])
    except RuntimeError as e:
        raise ValueError(
            f"{path} holds networks of another layout than {config_name(config)}. Runs "
            "trained before the plan encoder read its plan poses and the policy its hand "
            'motion have the older layout: add "model_options": {"plan_poses": false, '
            '"policy_odometry": false} to the run\'s config.json (for a sampler with or without '
            'the learned prior, "sampler_learned_prior": true or false), or train it again. '
            f"{e}"
        ) from None
    return nets.to(device), data["trained"]


def config_name(config: HCGConfig) -> str:
    """The layout in words: ``this hcg's cpu_small preset``, with the model options that
    differ from it (``model_options``) named."""
    for name in ("cpu_small", "paper"):
        base = HCGConfig.preset(name)
        if config.encoder != base.encoder:
            continue
        options = [
            f"{f.name}={getattr(config, f.name)}"
            for f in dataclasses.fields(HCGConfig)
            if getattr(config, f.name) != getattr(base, f.name)
        ]
        return f"this hcg's {name} preset" + (f" with {', '.join(options)}" if options else "")
    return "these custom networks"
