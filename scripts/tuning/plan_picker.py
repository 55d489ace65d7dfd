"""A plan picker trained offline (a screen): can the states tell which of the sampler's own draws
lies nearest the expert's plan? ``sampler_gap.py``'s ``oracle_N`` row picks, among N prior
draws, the one nearest the expert's embedding and succeeds more often than the prior's mean;
the critic, trained on about 170 online episodes, does not find that draw. This bench trains a
small head f(s, c, D(s, c)) on the run's own training data (its expert and DAgger datasets,
every stored step with a plan): for each state it draws N latents from the frozen sampler's
prior and learns, by cross-entropy over the N, which one decodes nearest the expert's
embedding of that step's plan. Every other network stays frozen; the state features are the
sampler's own.

It prints, on the held-out episodes of the same data, how often the picker's choice is the
nearest of N against chance and against the draw nearest the prior's mean, and saves the head
to RUN/plan_picker.pt for ``sampler_gap.py --rows picker_8``. The evaluation sets are never
read.

    .venv/bin/python scripts/tuning/plan_picker.py --run RUN [--steps 4000]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F
from trained_run import load_trained_run  # this folder's

from hcg.models.hcg import mlp
from hcg.models.pointnet2 import unpack_groups
from hcg.train.data import load_expert_steps, split_episodes, with_groups
from hcg.train.progress import progress_bar


class PlanPicker(nn.Module):
    """Scores latents c (B, N, latent_dim) and their plans z (B, N, z_dim) for encoded states
    (B, F): logits (B, N), the higher the likelier that draw is the expert's."""

    def __init__(self, feature_dim: int, latent_dim: int, z_dim: int, hidden=(128, 128)):
        super().__init__()
        self.net = mlp(feature_dim + latent_dim + z_dim, hidden, 1)

    def forward(self, state: torch.Tensor, c: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        s = state[:, None].expand(-1, c.shape[1], -1)
        return self.net(torch.cat([s, c, z], dim=-1)).squeeze(-1)


def draws(sampler, state, mean, logvar, n, generator, scale=1.0):
    """``n`` prior latents per state at ``scale`` times the prior's own spread and their
    plans: (c, z)."""
    eps = torch.randn((state.shape[0], n, mean.shape[1]), generator=generator)
    c = mean[:, None] + eps * (0.5 * logvar).exp()[:, None] * scale
    return c, sampler.decode(state, c)


@torch.no_grad()
def encode(nets, steps, config, chunk=256):
    """Per stored step with a plan: the sampler's state features, its prior's (mean, logvar)
    and the expert's embedding of that step's plan."""
    keep = torch.nonzero(steps.plan_length > 0).squeeze(1)
    out = {"state": [], "mean": [], "logvar": [], "z": []}
    bar = progress_bar(True, total=len(keep), desc="encode", unit="step")
    for idx in keep.split(chunk):
        b = steps.batch(idx, torch.device("cpu"))
        groups = unpack_groups(config.model_config().encoder, b["groups"], b["points"].shape[1])
        state = nets.sampler.encode_state(b["points"], b["joints"], b["remaining"], groups)
        mean, logvar = nets.sampler.prior_params(state)
        z = nets.plan_encoder(b["points"], b["ee_from_plan"], b["plan_length"])
        for k, v in (("state", state), ("mean", mean), ("logvar", logvar), ("z", z)):
            out[k].append(v)
        bar.update(len(idx))
    bar.close()
    return {k: torch.cat(v) for k, v in out.items()}


@torch.no_grad()
def accuracy(picker, sampler, data, n, seed=0):
    """How often the picker's pick is the nearest of ``n`` draws, beside chance and the draw
    nearest the prior's mean; and the picked draws' distance to the expert's z, relative."""
    g = torch.Generator().manual_seed(seed)
    c, z = draws(sampler, data["state"], data["mean"], data["logvar"], n, g)
    d = (z - data["z"][:, None]).norm(dim=-1)
    best = d.argmin(1)
    pick = picker(data["state"], c, z).argmax(1)
    centre = sampler.decode(data["state"], data["mean"])
    near_mean = (z - centre[:, None]).norm(dim=-1).argmin(1)
    rows = torch.arange(len(best))
    norm = data["z"].norm(dim=-1).clamp_min(1e-6)
    return {
        "picker_top1": (pick == best).float().mean().item(),
        "near_mean_top1": (near_mean == best).float().mean().item(),
        "chance": 1.0 / n,
        "dist_picker": (d[rows, pick] / norm).median().item(),
        "dist_near_mean": (d[rows, near_mean] / norm).median().item(),
        "dist_prior_mean": ((centre - data["z"]).norm(dim=-1) / norm).median().item(),
        "dist_oracle": (d[rows, best] / norm).median().item(),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="a trained run folder with its data/")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--draws", type=int, default=8, help="N, the prior draws per state")
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-3)
    args = p.parse_args()
    run = Path(args.run)
    config, nets, _ = load_trained_run(run, "policy")
    nets.eval()
    for q in nets.parameters():
        q.requires_grad_(False)
    roots = [run / "data" / "clutter"] + sorted((run / "data").glob("dagger_clutter_r*"))
    steps = with_groups(
        load_expert_steps(roots, config.offline.plan_steps), config.model_config().encoder
    )
    train_steps, val_steps = split_episodes(steps, config.offline.val_fraction, config.seed)
    train, val = encode(nets, train_steps, config), encode(nets, val_steps, config)
    print(f"{len(train['z'])} training and {len(val['z'])} held-out steps from {len(roots)} sets")

    torch.manual_seed(config.seed)
    mc = config.model_config()
    picker = PlanPicker(train["state"].shape[1], mc.latent_dim, mc.z_dim)
    opt = torch.optim.Adam(picker.parameters(), lr=args.lr)
    g = torch.Generator().manual_seed(config.seed)
    bar = progress_bar(True, total=args.steps, desc="picker", unit="step")
    for step in range(1, args.steps + 1):
        idx = torch.randint(len(train["z"]), (args.batch,), generator=g)
        b = {k: v[idx] for k, v in train.items()}
        c, z = draws(nets.sampler, b["state"], b["mean"], b["logvar"], args.draws, g)
        target = (z - b["z"][:, None]).norm(dim=-1).argmin(1)
        loss = F.cross_entropy(picker(b["state"], c, z), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        bar.update(1)
        if step % 500 == 0 or step == args.steps:
            bar.set_postfix(loss=f"{loss.item():.3f}")
    bar.close()
    picker.eval()
    for name, data in (("training", train), ("held-out", val)):
        acc = accuracy(picker, nets.sampler, data, args.draws)
        print(f"{name}: " + ", ".join(f"{k} {v:.3f}" for k, v in acc.items()))
    out = run / "plan_picker.pt"
    torch.save({"state_dict": picker.state_dict(), "draws": args.draws}, out)
    print(f"saved {out}")


if __name__ == "__main__":
    main()
