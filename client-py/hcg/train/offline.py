"""Offline training from expert (and DAgger) datasets, in resumable phases:

- ``policy``: the plan encoder, the plan-conditioned policy and the plan sampler jointly, as
  the paper's Algorithm 1: L_traj(z_theta, pi) for the embedding and policy, and in the same
  step L_sampler = beta KL + ||z_theta - z_phi||^2 + L_traj(z_phi, pi), so a sampled latent is
  trained to be executable by the policy. z embeds the plan the expert was following up to
  ``replan_every - 1`` steps earlier (the cloud and plan of that step), because the agent holds
  a latent plan that long between replans; the sampler encodes the state of that step, where
  the agent would have replanned.
- ``single``: the single-object policy on single-object expert data.
- ``policy@rN`` / ``single@rN``: the same losses, fine-tuned after DAgger round N on the expert
  data plus every DAgger round so far (``hcg.train.dagger``).
- ``bc``: the policy architecture with z = 0 (the latent-free baseline), on the expert data.
- ``bc@rN``: BC fine-tuned after its own DAgger round N on the expert data plus BC's own
  rounds so far (``hcg.train.dagger``: BC acts in them; the policy's rounds are not its data).

L_traj is the point-matching pose loss of the expert's action, plus ``goal_weight`` times its
goal's, plus ``grasp_weight`` times the binary cross-entropy of the grasp decision (the
expert's grasp label: one grasp rule for the expert and the learned policies) and
``steps_weight`` times the error in plan steps left (which the option window reads).

Each phase checkpoints every ``checkpoint_every`` steps (networks, optimiser, scheduler,
the batch sampler's generator and torch's, numpy's and Python's global random states) and,
when done, marks itself in ``models.pt``; a rerun skips finished phases and continues an
interrupted one from its checkpoint, to the same tensors as an uninterrupted run (CPU, fixed
threads; docs/training.md#what-resumes-exactly).
"""

from __future__ import annotations

import math
import sys
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from hcg.config import TrainConfig
from hcg.models.losses import pose_loss, rotation_loss, vae_loss
from hcg.models.networks import (
    Networks,
    load_checkpoint,
    load_networks,
    save_atomic,
    save_networks,
)
from hcg.models.observation import Observation
from hcg.models.pointnet2 import Groups, unpack_groups
from hcg.models.policies import STEPS_SCALE, PolicyOutput
from hcg.progress import progress_bar
from hcg.runtime import rng_state, set_rng_state, torch_threads
from hcg.train.batches import ExpertSteps, load_expert_steps, split_episodes, with_groups
from hcg.train.runlog import RunLog

BASE_PHASES = ("policy", "bc", "single")  # what ``train offline`` runs without DAgger
VAL_STEPS = 256  # validation steps scored at each log (a fixed subset)


@dataclass
class Phase:
    name: str
    steps: int
    data: str  # "clutter" or "single"
    modules: Callable[[Networks], list[nn.Module]]  # what this phase trains
    loss: Callable[[Networks, dict, TrainConfig], tuple[torch.Tensor, dict[str, float]]]
    lag: bool = False  # z from a step up to replan_every - 1 earlier (a held latent)

    @property
    def kind(self) -> str:
        return self.name.split("@")[0]


def trajectory_loss(out: PolicyOutput, b: dict, config: TrainConfig):
    """L_traj of one prediction: pose loss of action and goal, the action's rotation error,
    grasp BCE, steps-to-go error."""
    o = config.offline
    la, lg = pose_loss(out.action, b["action"]), pose_loss(out.goal, b["goal"])
    lr = rotation_loss(out.action, b["action"])
    lgr = F.binary_cross_entropy_with_logits(out.grasp_logit, b["grasp"])
    ls = F.smooth_l1_loss(out.steps_to_go / STEPS_SCALE, b["steps_to_go"] / STEPS_SCALE)
    total = la + o.rotation_weight * lr + o.goal_weight * lg + o.grasp_weight * lgr
    total = total + o.steps_weight * ls
    parts = {"action_loss": la.item(), "rotation_loss": lr.item(), "goal_loss": lg.item()}
    return total, {**parts, "grasp_loss": lgr.item()}


def batch_groups(nets: Networks, b: dict, key: str = "groups") -> Groups | None:
    """The batch's precomputed PointNet++ sampling (``with_groups``), if it has any."""
    packed = b.get(key)
    if packed is None:
        return None
    return unpack_groups(nets.config.encoder, packed, b["points"].shape[1])


def imitation_loss(policy: nn.Module, z: torch.Tensor, b: dict, config: TrainConfig, groups=None):
    """L_traj of a plan-conditioned policy given latents ``z``."""
    out = policy(Observation.of(b, groups), z, b.get("latent_from_ee"))
    return trajectory_loss(out, b, config)


def policy_loss(nets: Networks, b: dict, config: TrainConfig):
    """Algorithm 1's joint step: L_traj(z_theta, pi) + beta KL + ||z_theta - z_phi||^2 +
    L_traj(z_phi, pi)."""
    z_theta = nets.plan_encoder(b["plan_points"], b["ee_from_plan"], b["plan_length"])
    state = nets.policy.encoder(Observation.of(b, batch_groups(nets, b)))
    motion = b.get("latent_from_ee")
    l_theta, parts = trajectory_loss(
        nets.policy.act(state, b["remaining"], z_theta, motion), b, config
    )
    # The sampler encodes the state where the latent was chosen, as the agent replans there.
    plan_groups = batch_groups(nets, b, "plan_groups")
    at_plan = Observation(b["plan_points"], b["plan_joints"], b["plan_remaining"], plan_groups)
    z_phi, mu, logvar, prior = nets.sampler.reconstruct(at_plan, z_theta)
    # The sampler reconstructs z_theta; z_theta itself learns from L_traj only, or the embedding
    # would shrink toward what the state alone predicts and leave the sampler nothing to encode.
    elbo, vae_parts = vae_loss(
        z_phi,
        z_theta.detach(),
        mu,
        logvar,
        config.offline.kl_weight,
        config.offline.kl_free_nats,
        prior,
    )
    l_phi, phi_parts = trajectory_loss(
        nets.policy.act(state, b["remaining"], z_phi, motion), b, config
    )
    total = l_theta + elbo + l_phi
    parts.update({k: v.item() for k, v in vae_parts.items()})
    parts["sampled_action_loss"] = phi_parts["action_loss"]
    return total, parts


def bc_loss(nets: Networks, b: dict, config: TrainConfig):
    zero = nets.zero_z(len(b["points"]), b["points"].device)
    return imitation_loss(nets.bc_policy, zero, b, config, batch_groups(nets, b))


def single_loss(nets: Networks, b: dict, config: TrainConfig):
    # The single-object data's groups are of the target-only clouds (``with_groups``).
    out = nets.single(Observation.of(b), batch_groups(nets, b))
    return trajectory_loss(out, b, config)


def make_phase(name: str, config: TrainConfig) -> Phase:
    """The phase called ``name``: ``policy``, ``bc``, ``single`` or a DAgger fine-tune
    ``policy@rN`` / ``single@rN`` / ``bc@rN``."""
    o = config.offline
    kind, _, tag = name.partition("@")
    if kind == "policy":
        return Phase(
            name,
            config.dagger.finetune_steps if tag else o.policy_steps,
            "clutter",
            lambda n: [n.plan_encoder, n.policy, n.sampler],
            policy_loss,
            lag=True,
        )
    if kind == "bc":
        steps = config.dagger.bc_finetune_steps if tag else o.bc_steps
        return Phase(name, steps, "clutter", lambda n: [n.bc_policy], bc_loss)
    if kind == "single":
        steps = config.dagger.single_finetune_steps if tag else o.single_steps
        return Phase(name, steps, "single", lambda n: [n.single], single_loss)
    raise ValueError(f"unknown offline phase {name!r}")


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
    noise = torch.random.fork_rng(devices=[])  # the sampler's noise must not move training's
    totals: dict[str, float] = {}
    count = 0
    with noise:
        torch.manual_seed(0)
        for chunk in idx.split(64):
            b = val.batch(chunk, device, plan_source(phase, val, chunk, config, lags))
            loss, parts = phase.loss(nets, b, config)
            parts = {"val_loss": loss.item(), **{f"val_{k}": v for k, v in parts.items()}}
            if phase.kind == "policy":
                zero = nets.zero_z(len(chunk), device)
                loss_zero, _ = imitation_loss(nets.policy, zero, b, config, batch_groups(nets, b))
                parts["val_loss_zero_z"] = loss_zero.item()
            for k, v in parts.items():
                totals[k] = totals.get(k, 0.0) + v * len(chunk)
            count += len(chunk)
    return {k: v / count for k, v in totals.items()}


def plan_source(phase: Phase, steps: ExpertSteps, idx, config: TrainConfig, generator):
    """Where the plan encoder's (and sampler's) inputs come from: for the policy, a step up to
    ``replan_every - 1`` earlier (a latent held between replans, as when acting)."""
    if not phase.lag:
        return None
    return steps.earlier(idx, config.online.replan_every - 1, generator)


def train_offline(
    run_dir: str | Path,
    config: TrainConfig,
    clutter_data,
    single_data,
    device: torch.device,
    progress: bool = True,
    phases: tuple[str, ...] = BASE_PHASES,
) -> Networks:
    """Runs the unfinished ``phases``; returns the networks (also in ``models.pt``).
    ``clutter_data`` and ``single_data`` are a dataset folder or a list of them (None: no such
    data; a phase that needs it is an error)."""
    run_dir = Path(run_dir)
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    model_config = config.model_config()
    models_path = run_dir / "models.pt"
    if models_path.exists():
        nets, trained = load_networks(model_config, models_path, device)
    else:
        torch.manual_seed(config.seed)
        nets, trained = Networks(model_config).to(device), {}
    todo = [make_phase(p, config) for p in phases if not trained.get(p)]
    if not todo:
        return nets
    roots = {"clutter": clutter_data, "single": single_data}
    datasets: dict[str, tuple[ExpertSteps, ExpertSteps | None]] = {}
    log = RunLog(run_dir)
    try:
        with torch_threads(config.offline.threads):  # the server waits meanwhile
            for phase in todo:
                if phase.data not in datasets:
                    if not roots[phase.data]:
                        raise ValueError(f"phase {phase.name} needs a {phase.data} dataset")
                    steps = load_expert_steps(
                        roots[phase.data], config.offline.plan_steps, config.offline.grasp_labels
                    )
                    if config.offline.cache_groups:
                        steps = with_groups(
                            steps,
                            model_config.encoder,
                            target_only=phase.data == "single",
                            cache=run_dir / "cache" / "groups",
                        )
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
    phase_seed = config.seed * 1000 + zlib.crc32(phase.name.encode())
    generator = torch.Generator().manual_seed(phase_seed)
    # Torch's global generator draws the sampler's noise (and, without cached groups, the
    # PointNet++ sampling): seeded per phase and checkpointed, so a resumed phase draws what
    # the uninterrupted one would have, whatever ran before it in the process.
    torch.manual_seed(phase_seed + 1)
    ckpt_path = run_dir / "checkpoints" / f"offline_{phase.name.replace('@', '_')}.pt"
    start = 0
    if ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        nets.load_state_dict(ckpt["networks"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        generator.set_state(ckpt["generator"])
        if "rng" in ckpt:  # older checkpoints lack it (their resume is not exact)
            set_rng_state(ckpt["rng"])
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
        # The split data are episode-contiguous, so a lagged index stays in its episode.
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
                    "rng": rng_state(),
                },
                ckpt_path,
                site="offline",
            )
    bar.close()
