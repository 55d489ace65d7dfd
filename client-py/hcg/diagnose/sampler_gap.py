"""Where the hierarchy loses to its own policy given the expert's plan: the trained policy acts
on the same *validation* scenes with its latent from each of several agent modes
(``hcg.agent.modes``), so rows differ only in where the latent came from. The usual rows:

- ``expert_plan``: the expert's plan, embedded;
- ``no_option``: ``online.num_latents`` draws of the sampler, the critic's pick (HCG without
  the option switch);
- ``sampled``: one draw of the sampler, no critic;
- ``prior_mean``: the decoder at the prior's mean;
- ``oracle_best_of_n``: of ``online.num_latents`` draws at the prior's spread the one nearest
  the expert's embedding: what a perfect pick among the sampler's own draws would reach, so
  whether the proposals or the pick hold HCG back;
- ``hcg``: the full hierarchy, the option switch included.

More draws or another scale are config overrides (``--set online.num_latents=32``,
``--set online.latent_scale=0.5``). Every row's agent draws from the run's ``seed`` (the
evaluation seeds each obstacle count's agents apart), so compare rows of this diagnostic with
each other, not with an evaluation's. Rows are paired (the same scenes): each is compared with
the ``reference`` row by the exact McNemar test. The test sets are never touched. About 20 s
per row of 120 episodes on 2 cores."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from hcg.agent.agent import agent_rows
from hcg.agent.modes import check_rows
from hcg.config import TrainConfig
from hcg.eval.runner import eval_env, run_episodes
from hcg.eval.sets import set_plan
from hcg.eval.stats import mcnemar_exact, wilson_interval
from hcg.models.networks import Networks, untrained_networks

ROWS = ("expert_plan", "no_option", "sampled", "prior_mean", "oracle_best_of_n")


def sampler_gap(
    address: str,
    config: TrainConfig,
    nets: Networks,
    rows: Sequence[str] = ROWS,
    reference: str = "no_option",
    on_row=None,
) -> dict:
    """Every row on the validation set's scenes; ``on_row(row, episodes)`` sees each row as it
    finishes. Returns ``{"rows": {row: {"episodes", "success", "lo", "hi", "collision",
    "vs_reference"}}, "reference", "episodes_per_row"}``."""
    rows = check_rows(rows, "rows")
    if reference not in rows:
        raise ValueError(f"the reference row {reference!r} is not among the rows {list(rows)}")
    plan = set_plan(config, "validation")
    device = torch.device("cpu")
    untrained = untrained_networks(config.model_config(), config.seed).eval()
    policy_for = agent_rows(nets, untrained, config, device)
    episodes: dict[str, list[dict]] = {}
    with torch.no_grad():
        for row in rows:
            episodes[row] = []
            for k in plan.obstacle_counts:
                env = eval_env(address, config, plan, k)
                try:
                    policy = policy_for(row, env.num_envs, config.seed)
                    seeds = [s for r in range(plan.runs) for s in plan.seeds(k, r)]
                    episodes[row] += run_episodes(env, policy, seeds)
                finally:
                    env.close()
            if on_row is not None:
                on_row(row, episodes[row])
    ref = {e["seed"]: e["success"] > 0.5 for e in episodes[reference]}
    out = {}
    for row, eps in episodes.items():
        wins = sum(e["success"] > 0.5 for e in eps)
        lo, hi = wilson_interval(wins, len(eps))
        entry = {
            "episodes": eps,
            "successes": wins,
            "success": wins / len(eps) if eps else None,
            "lo": lo,
            "hi": hi,
            "collision": float(np.mean([e["collision"] for e in eps])) if eps else None,
            "vs_reference": None,
        }
        if row != reference:
            mine = {e["seed"]: e["success"] > 0.5 for e in eps}
            plus = sum(mine[s] and not ref[s] for s in ref if s in mine)
            minus = sum(ref[s] and not mine[s] for s in ref if s in mine)
            entry["vs_reference"] = {
                "only_this": plus,
                "only_reference": minus,
                "p_mcnemar": mcnemar_exact(plus, minus),
            }
        out[row] = entry
    return {"reference": reference, "episodes_per_row": plan.episodes_per_row, "rows": out}


def format_summary(s: dict) -> str:
    ref = s["reference"]
    lines = [f"{s['episodes_per_row']} validation episodes per row"]
    head = ("latent from", "success", "95% CI", "coll", f"vs {ref} (+/-, p)")
    lines.append("{:<18} {:>8} {:>15} {:>5} {:>24}".format(*head))
    for row, r in s["rows"].items():
        cmp = ""
        if r["vs_reference"] is not None:
            c = r["vs_reference"]
            cmp = f"{c['only_this']}/{c['only_reference']}, p={c['p_mcnemar']:.3g}"
        rate = "-" if r["success"] is None else f"{r['success']:.3f}"
        coll = "-" if r["collision"] is None else f"{r['collision']:.2f}"
        lines.append(f"{row:<18} {rate:>8} [{r['lo']:.3f}, {r['hi']:.3f}] {coll:>5} {cmp:>24}")
    return "\n".join(lines)
