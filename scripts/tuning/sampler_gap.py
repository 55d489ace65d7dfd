"""Where the hierarchy loses to its own policy given the expert's plan: the trained policy acts on
*validation* scenes with its latent plan from different sources, none with the option switch
(but ``hcg``), so rows differ only in where the latent came from:

- ``expert``: the expert's plan, embedded (the "policy + expert plan" row);
- ``recon``: that embedding passed through the sampler, D(s, mu(s, z)): what the sampler's
  decoder can express of the expert's plan from the replanning state;
- ``critic_N``: N latents from the sampler's prior, the critic's pick (``critic_8`` is the
  "HCG, no option switch" row);
- ``prior_1``: one latent from the prior, no critic;
- ``prior_mean``: the decoder at the prior's mean (c = 0, or a learned prior's m(s));
- ``critic_mean_N``: as ``critic_N``, with the prior's mean as one of the N;
- ``critic_worst_N``: the critic's *last* pick of N (does the critic order the latents at all?);
- ``oracle_N``: N latents from the prior, the one nearest the expert's embedding picked (the
  expert plans at every replan, as for ``expert``): what a perfect pick among the prior's own
  draws would reach, so whether the proposals or the pick hold HCG back;
- ``picker_N``: N latents from the prior, the pick of the head ``plan_picker.py`` trained
  offline to tell which draw is the expert's (``--picker``, default RUN/plan_picker.pt);
- ``hcg``: the full hierarchy as the evaluation's HCG row runs it, the option switch included
  (for screening the option's settings on validation, e.g. ``--set online.option_window=2``),
  but every row here draws its latents from the run's ``seed`` where the evaluation seeds each
  obstacle count's agent apart, so its successes differ from the story's HCG row by the draws
  (O0: 74 against 82 of 120); compare it with rows of this script, not with the story's;
- a suffix ``@S`` draws the prior's latents at scale S about its mean, c ~ N(0, S^2 I) or,
  with a learned prior, m(s) + S s(s) eps (``critic_8@0.5``).

Besides each row's successes, the ``recon`` row records at every replan how the sampler's 8
prior latents sit against the expert's embedding: the nearest one's distance (relative to the
embedding's norm) beside the reconstruction's, and how many of those 8 the critic scores above
the expert's embedding (0: it would have picked the expert's first).

Rows are paired (same scenes), so a printed McNemar p compares each row with ``critic_8``. The
test sets are never touched. About 20 s per row of 120 episodes on 2 cores.

    .venv/bin/python scripts/tuning/sampler_gap.py ADDR --run RUN [--rows expert,recon,critic_8]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from plan_picker import PlanPicker, draws  # this folder's
from trained_run import load_trained_run

from hcg.train.agent import Agent, observation_tensors
from hcg.train.evaluate import eval_env, mcnemar_exact, run_episodes, set_plan, wilson_interval

ROWS = ("expert", "recon", "critic_8", "critic_32", "prior_1", "prior_mean", "critic_worst_8")


def parse_source(source: str) -> tuple[str, int, float]:
    """``kind_N@S`` -> (kind, N, S): N prior latents at scale S about the prior's mean."""
    name, _, scale = source.partition("@")
    if name in ("expert", "recon", "prior_mean"):
        return name, 1, 0.0
    if name == "hcg":
        return name, 0, float(scale) if scale else -1.0  # -1: online.latent_scale
    kind, _, n = name.rpartition("_")
    kinds = ("critic", "critic_mean", "critic_worst", "prior", "oracle", "picker")
    if kind not in kinds or not n.isdigit() or int(n) < 1:
        raise ValueError(f"unknown row {source!r}")
    return kind, int(n), float(scale) if scale else 1.0


class LatentSourceAgent(Agent):
    """An agent whose latent plans come from ``source`` (a row name, see the module doc)."""

    def __init__(self, nets, config, num_envs, device, seed, source: str, picker=None):
        self.kind, self.n, self.scale = parse_source(source)
        self.picker = picker
        modes = {"expert": "expert_plan", "recon": "expert_plan", "oracle": "expert_plan"}
        modes["hcg"] = "hcg"
        super().__init__(nets, modes.get(self.kind, "no_option"), config, num_envs, device, seed)
        self.replans: list[dict] = []

    @property
    def latent_scale(self) -> float:
        return super().latent_scale if self.scale < 0 else self.scale

    def choose_latents(self, obs, rows):
        if self.kind == "hcg":
            return super().choose_latents(obs, rows)
        nets = self.nets
        points, joints, remaining = observation_tensors(obs, self.device, rows)
        state = nets.sampler.encode_state(points, joints, remaining)
        zs = nets.sampler.sample_from_state(state, self.n, self.generator, self.scale)
        if self.kind == "critic_mean":  # the prior's mean is always a candidate
            zs[:, 0] = nets.sampler.decode_prior_mean(state)
        if self.kind == "picker":
            mean, logvar = nets.sampler.prior_params(state)
            c, zs = draws(nets.sampler, state, mean, logvar, self.n, self.generator, self.scale)
            pick = self.picker(state, c, zs).argmax(dim=1)
            return zs[torch.arange(len(rows)), pick], zs, None, pick
        q = torch.minimum(*nets.critic(points, joints, remaining, zs))
        pick = q.argmin(dim=1) if self.kind == "critic_worst" else q.argmax(dim=1)
        if self.kind == "prior":
            pick = torch.zeros_like(pick)
        return zs[torch.arange(len(rows)), pick], zs, q, pick

    def _expert_latents(self, need, obs, info, env, known=None) -> None:
        before = self.z.clone()
        super()._expert_latents(need, obs, info, env, known)
        if self.kind not in ("recon", "oracle"):
            return
        nets = self.nets
        idx = torch.as_tensor(need, device=self.device)
        z_expert = self.z[idx].clone()
        points, joints, remaining = observation_tensors(obs, self.device, need)
        state = nets.sampler.encode_state(points, joints, remaining)
        if self.kind == "oracle":
            # Rows where the expert found no plan keep their latent, as in the ``expert`` row.
            found = (self.z[idx] != before[idx]).any(dim=1)
            zs = nets.sampler.sample_from_state(state, self.n, self.generator, self.scale)
            nearest = (zs - z_expert[:, None]).norm(dim=-1).argmin(dim=1)
            picked = zs[torch.arange(len(need)), nearest]
            self.z[idx] = torch.where(found[:, None], picked, self.z[idx])
            return
        mu, _ = nets.sampler.posterior_params(state, z_expert)
        recon = nets.sampler.decode(state, mu)
        self.z[idx] = recon
        zs = nets.sampler.sample_from_state(state, 8, self.generator)
        q = torch.minimum(
            *nets.critic(points, joints, remaining, torch.cat([zs, z_expert[:, None]], 1))
        )
        norm = z_expert.norm(dim=-1).clamp_min(1e-6)
        nearest = (zs - z_expert[:, None]).norm(dim=-1).min(dim=1).values / norm
        recon_off = (recon - z_expert).norm(dim=-1) / norm
        rank = (q[:, :8] > q[:, 8:]).sum(dim=1)
        for j in range(len(need)):
            self.replans.append(
                {
                    "nearest_prior_rel": float(nearest[j]),
                    "recon_rel": float(recon_off[j]),
                    "critic_rank_of_expert": int(rank[j]),
                    "mu_norm": float(mu[j].norm()),
                }
            )


def load_picker(path: Path, config) -> PlanPicker:
    if not path.exists():
        raise SystemExit(f"{path}: no plan picker (train one: plan_picker.py --run RUN)")
    saved = torch.load(path, map_location="cpu", weights_only=True)
    mc = config.model_config()
    picker = PlanPicker(mc.encoder.feature_dim, mc.latent_dim, mc.z_dim)
    picker.load_state_dict(saved["state_dict"])
    return picker.eval()


def run_row(address, config, nets, plan, source, picker=None) -> tuple[list[dict], list[dict]]:
    episodes, replans = [], []
    for k in plan.obstacle_counts:
        env = eval_env(address, config, plan, k)
        try:
            agent = LatentSourceAgent(
                nets, config, env.num_envs, torch.device("cpu"), config.seed, source, picker
            )
            seeds = [s for r in range(plan.runs) for s in plan.seeds(k, r)]
            episodes += run_episodes(env, agent, seeds)
            replans += agent.replans
        finally:
            env.close()
    return episodes, replans


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("address")
    p.add_argument("--run", required=True, help="a trained run folder (models.pt, config.json)")
    p.add_argument("--rows", default=",".join(ROWS), help="comma-separated (module doc)")
    p.add_argument("--picker", help="plan_picker.py's head (default RUN/plan_picker.pt)")
    p.add_argument("--out", help="JSON with every episode (default RUN/sampler_gap.json)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config overrides, e.g. eval.validation_runs=5 for 300 episodes per row",
    )
    args = p.parse_args()
    rows = [r for r in args.rows.split(",") if r]
    try:
        [parse_source(r) for r in rows]
    except ValueError as e:
        kinds = "hcg, expert, recon, prior_mean, critic[_mean|_worst]_N, prior_N, oracle_N,"
        kinds += " picker_N (each may end @S)"
        raise SystemExit(f"{e}; rows are {kinds}") from None
    run = Path(args.run)
    config, nets, _ = load_trained_run(run, "critic", args.set)
    nets.eval()
    plan = set_plan(config, "validation")
    picker = None
    if any(parse_source(r)[0] == "picker" for r in rows):
        picker = load_picker(Path(args.picker) if args.picker else run / "plan_picker.pt", config)
    results = {}
    with torch.no_grad():
        for source in rows:
            episodes, replans = run_row(args.address, config, nets, plan, source, picker)
            results[source] = {"episodes": episodes, "replans": replans}
            wins = sum(e["success"] > 0.5 for e in episodes)
            print(f"{source}: {wins}/{len(episodes)}", flush=True)

    reference = results.get("critic_8", {}).get("episodes", [])
    ref = {e["seed"]: e["success"] > 0.5 for e in reference}
    print(f"\n{plan.episodes_per_row} validation episodes per row")
    head = ("latent from", "success", "95% CI", "coll", "vs critic_8 (+/-, p)")
    print("{:<16} {:>8} {:>15} {:>5} {:>22}".format(*head))
    for source, r in results.items():
        eps = r["episodes"]
        wins = sum(e["success"] > 0.5 for e in eps)
        lo, hi = wilson_interval(wins, len(eps))
        coll = np.mean([e["collision"] for e in eps])
        cmp = ""
        if ref and source != "critic_8":
            mine = {e["seed"]: e["success"] > 0.5 for e in eps}
            plus = sum(mine[s] and not ref[s] for s in ref)
            minus = sum(ref[s] and not mine[s] for s in ref)
            cmp = f"{plus}/{minus}, p={mcnemar_exact(plus, minus):.3g}"
        print(f"{source:<16} {wins / len(eps):>8.3f} [{lo:.3f}, {hi:.3f}] {coll:>5.2f} {cmp:>22}")
    reps = results.get("recon", {}).get("replans", [])
    if reps:
        med = {k: float(np.median([x[k] for x in reps])) for k in reps[0]}
        first = np.mean([x["critic_rank_of_expert"] == 0 for x in reps])
        print(
            f"\nrecon, {len(reps)} replans (medians): reconstruction off the expert's z by "
            f"{med['recon_rel']:.2f} of its norm, nearest of 8 prior latents "
            f"{med['nearest_prior_rel']:.2f}; |mu| {med['mu_norm']:.2f}; the critic scores "
            f"{med['critic_rank_of_expert']:.0f} of the 8 above the expert's z (none in "
            f"{first:.2f} of replans)"
        )
    out = Path(args.out) if args.out else run / "sampler_gap.json"
    out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"everything is in {out}")


if __name__ == "__main__":
    main()
