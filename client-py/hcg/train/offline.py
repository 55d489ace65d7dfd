"""Offline training from expert datasets, in four resumable phases:

1. ``policy``: the plan encoder and the plan-conditioned policy, jointly, on the point-matching
   pose loss of the expert's action plus (weighted) its goal; z is the embedding of the plan
   the expert was following up to ``replan_every - 1`` steps earlier (the cloud and plan of
   that step), because the agent holds a latent plan that long between replans.
2. ``bc``: the same policy architecture with z = 0 throughout (the latent-free baseline).
3. ``sampler``: the conditional VAE on the frozen plan encoder's z (ELBO, KL weight 0.02).
4. ``single``: the single-object policy on single-object expert data.

Each phase checkpoints every ``checkpoint_every`` steps (networks, optimiser, sampling
generator) and, when done, writes ``models.pt``; a rerun skips finished phases and continues an
interrupted one from its checkpoint.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from hcg.models import pose_loss, vae_loss
from hcg.train.config import TrainConfig
from hcg.train.data import ExpertSteps, load_expert_steps, split_episodes
from hcg.train.networks import Networks, load_networks, save_atomic, save_networks
from hcg.train.progress import progress_bar
from hcg.train.runlog import RunLog

PHASES = ("policy", "bc", "sampler", "single")
VAL_STEPS = 256  # validation steps scored at each log (a fixed subset)


@dataclass
class Phase:
    name: str
    steps: int
    data: str  # "clutter" or "single"
    modules: Callable[[Networks], list[nn.Module]]  # what this phase trains
    loss: Callable[[Networks, dict, TrainConfig], tuple[torch.Tensor, dict[str, float]]]


def imitation_loss(policy: nn.Module, z: torch.Tensor, b: dict, config: TrainConfig):
    """Pose loss of a plan-conditioned policy's action plus ``goal_weight`` times its goal's."""
    action, goal = policy(b["points"], b["joints"], b["remaining"], z)
    la, lg = pose_loss(action, b["action"]), pose_loss(goal, b["goal"])
    return la + config.offline.goal_weight * lg, {"action_loss": la.item(), "goal_loss": lg.item()}


def policy_loss(nets: Networks, b: dict, config: TrainConfig):
    z = nets.plan_encoder(b["plan_points"], b["ee_from_plan"], b["plan_length"])
    return imitation_loss(nets.policy, z, b, config)


def bc_loss(nets: Networks, b: dict, config: TrainConfig):
    return imitation_loss(
        nets.bc_policy, nets.zero_z(len(b["points"]), b["points"].device), b, config
    )


def sampler_loss(nets: Networks, b: dict, config: TrainConfig):
    with torch.no_grad():
        z = nets.plan_encoder(b["points"], b["ee_from_plan"], b["plan_length"])
    recon, mu, logvar = nets.sampler(b["points"], b["joints"], b["remaining"], z)
    total, parts = vae_loss(recon, z, mu, logvar, config.offline.kl_weight)
    return total, {k: v.item() for k, v in parts.items()}


def single_loss(nets: Networks, b: dict, config: TrainConfig):
    action = nets.single(b["points"], b["joints"], b["remaining"])
    la = pose_loss(action, b["action"])
    return la, {"action_loss": la.item()}


def phases(config: TrainConfig) -> list[Phase]:
    o = config.offline
    return [
        Phase(
            "policy", o.policy_steps, "clutter", lambda n: [n.plan_encoder, n.policy], policy_loss
        ),
        Phase("bc", o.bc_steps, "clutter", lambda n: [n.bc_policy], bc_loss),
        Phase("sampler", o.sampler_steps, "clutter", lambda n: [n.sampler], sampler_loss),
        Phase("single", o.single_steps, "single", lambda n: [n.single], single_loss),
    ]


def make_optimizer(modules: list[nn.Module], config: TrainConfig) -> torch.optim.Adam:
    """Adam: the PointNet++ state encoders at ``encoder_lr``, everything else at ``lr``."""
    encoder, rest = [], []
    for module in modules:
        for name, p in module.named_parameters():
            (encoder if name.startswith("encoder.") else rest).append(p)
    groups = [{"params": rest, "lr": config.offline.lr}]
    if encoder:
        groups.append({"params": encoder, "lr": config.offline.encoder_lr})
    return torch.optim.Adam(groups)


@torch.no_grad()
def validation_loss(nets: Networks, phase: Phase, val: ExpertSteps, config, device) -> dict:
    """Mean validation losses of ``phase`` over (up to) VAL_STEPS fixed steps; the policy phase
    also scores its policy with z = 0, which shows how much the plan latent carries."""
    idx = torch.arange(min(len(val), VAL_STEPS))
    lags = torch.Generator().manual_seed(0)  # the same held latents at every log
    totals: dict[str, float] = {}
    count = 0
    for chunk in idx.split(64):
        b = val.batch(chunk, device, plan_source(phase, val, chunk, config, lags))
        loss, parts = phase.loss(nets, b, config)
        parts = {"val_loss": loss.item(), **{f"val_{k}": v for k, v in parts.items()}}
        if phase.name == "policy":
            zero = nets.zero_z(len(chunk), device)
            parts["val_loss_zero_z"] = imitation_loss(nets.policy, zero, b, config)[0].item()
        for k, v in parts.items():
            totals[k] = totals.get(k, 0.0) + v * len(chunk)
        count += len(chunk)
    return {k: v / count for k, v in totals.items()}


def plan_source(phase: Phase, steps: ExpertSteps, idx, config: TrainConfig, generator):
    """Where the plan encoder's inputs come from: for the policy, a step up to
    ``replan_every - 1`` earlier (a latent held between replans, as when acting); for the
    sampler, the step itself (it proposes latents at the replanning step)."""
    if phase.name != "policy":
        return None
    return steps.earlier(idx, config.online.replan_every - 1, generator)


def train_offline(
    run_dir: str | Path,
    config: TrainConfig,
    clutter_data: str | Path,
    single_data: str | Path | None,
    device: torch.device,
    progress: bool = True,
) -> Networks:
    """Runs the unfinished offline phases; returns the networks (also in ``models.pt``)."""
    run_dir = Path(run_dir)
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    model_config = config.model_config()
    models_path = run_dir / "models.pt"
    if models_path.exists():
        nets, trained = load_networks(model_config, models_path, device)
    else:
        torch.manual_seed(config.seed)
        nets, trained = Networks(model_config).to(device), {}
    todo = [p for p in phases(config) if not trained.get(p.name)]
    if not todo:
        return nets
    datasets: dict[str, tuple[ExpertSteps, ExpertSteps | None]] = {}
    log = RunLog(run_dir)
    try:
        for phase in todo:
            if phase.data not in datasets:
                root = clutter_data if phase.data == "clutter" else single_data
                if root is None:
                    raise ValueError(f"phase {phase.name} needs a {phase.data} dataset")
                steps = load_expert_steps(root, config.offline.plan_steps)
                datasets[phase.data] = split_episodes(
                    steps, config.offline.val_fraction, config.seed
                )
            train, val = datasets[phase.data]
            run_phase(nets, phase, train, val, config, device, run_dir, log, progress)
            trained[phase.name] = True
            save_networks(nets, models_path, trained)
    finally:
        log.close()
    return nets


def run_phase(nets, phase, train, val, config, device, run_dir, log, progress) -> None:
    tag = f"offline/{phase.name}"
    modules = phase.modules(nets)
    optimizer = make_optimizer(modules, config)
    # Cosine decay to lr_final_fraction: the last steps average over the noise of the
    # constant-rate walk, which closed-loop success turned out to be very sensitive to.
    final = config.offline.lr_final_fraction
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer,
        lambda s: (
            final + (1 - final) * 0.5 * (1 + math.cos(math.pi * min(s, phase.steps) / phase.steps))
        ),
    )
    generator = torch.Generator().manual_seed(config.seed * 1000 + PHASES.index(phase.name))
    ckpt_path = run_dir / "checkpoints" / f"offline_{phase.name}.pt"
    start = 0
    if ckpt_path.exists():
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        nets.load_state_dict(ckpt["networks"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        generator.set_state(ckpt["generator"])
        start = ckpt["step"]
        print(f"{tag}: resuming at step {start} of {phase.steps}", file=sys.stderr, flush=True)
    log.truncate(tag, start)
    for m in modules:
        m.train()
    o = config.offline
    bar = progress_bar(progress, total=phase.steps, initial=start, desc=tag, unit="step")
    for step in range(start + 1, phase.steps + 1):
        idx = torch.randint(len(train), (o.batch_size,), generator=generator)
        plan_idx = plan_source(phase, train, idx, config, generator)
        loss, parts = phase.loss(nets, train.batch(idx, device, plan_idx), config)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_([p for m in modules for p in m.parameters()], 10.0)
        optimizer.step()
        scheduler.step()
        bar.update(1)
        if step % o.log_every == 0 or step == phase.steps:
            record = {"loss": loss.item(), **parts}
            if val is not None:
                record.update(validation_loss(nets, phase, val, config, device))
            log.log(tag, step, **record)
            bar.set_postfix({k: f"{v:.4f}" for k, v in record.items() if "loss" in k})
        if step % o.checkpoint_every == 0 or step == phase.steps:
            save_atomic(
                {
                    "step": step,
                    "networks": nets.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(),
                    "generator": generator.get_state(),
                },
                ckpt_path,
            )
    bar.close()
