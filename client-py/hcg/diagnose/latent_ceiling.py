"""How much a perfect critic could gain: from branched env states (``SaveState`` /
``RestoreState``), every latent plan the critic chooses among is played to the episode's end,
and so is the prior's mean, on the same state.

HCG acts (the ``trunk``, mode ``hcg`` by default) on validation scenes; at each step of
``steps`` (default its first two replanning points) each live env's state is saved and
restored into one env per candidate: the ``online.num_latents`` draws of the plan sampler at
each scale of ``scales`` (the acting scale ``online.latent_scale``, and the prior's own spread
1.0) and the decoder at the prior's mean. Each continuation holds its latent to the episode's
end (no replanning, no option switch), so it is a deterministic function of the state and the
latent. Per state and scale this gives:

- ``best``: some draw succeeds (the oracle best of n: the ceiling any critic could reach
  among these proposals);
- ``critic``: the draw the critic ranks first (its highest min(Q1, Q2)) succeeds;
- ``draw``: the mean success over the draws (a random pick's expected success);
- ``prior_mean``: the prior's mean succeeds;

and the critic's share of the ceiling, (critic - prior_mean) / (best - prior_mean), with the
states where the draws disagree (some succeed, some fail), where a pick can matter at all.

With ``twin_eps`` > 0 every candidate also plays a twin, its latent plus ``twin_eps`` N(0, I),
from the same state in the same pool: how often a latent and its near twin end alike, against
two of the draws, and ``best`` and ``critic`` replayed (the twin of the oracle's pick, and of the
critic's, succeeds). A ceiling that its own picks' twins do not keep is the closed loop's
sensitivity, not a choice a critic smooth in the latent can make.
Rows are paired (the same states): critic and best are each compared with the prior's mean by
the exact McNemar test. The test sets are never touched. Cost: (1 + n x scales) continuations
per state; about 13 minutes for 120 scenes at two steps and two scales on 2 cores
(docs/diagnose.md#latent-ceiling)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from hcg.agent.branching import branch_points, branch_scenes
from hcg.config import TrainConfig
from hcg.eval.sets import set_plan
from hcg.eval.stats import mcnemar_exact, wilson_interval
from hcg.models.networks import Networks


def latent_ceiling(
    address: str,
    config: TrainConfig,
    nets: Networks,
    steps: Sequence[int] | None = None,
    scales: Sequence[float] | None = None,
    trunk: str = "hcg",
    scenes_at_once: int = 2,
    set_name: str = "validation",
    on_state: Callable[[dict], None] | None = None,
    twin_eps: float = 0.0,
) -> dict:
    """Every branched state of the set's scenes (see the module doc); ``on_state`` sees each
    state's record as it is done. Returns ``{"states": [...], "summary": {...}, ...}``."""
    if set_name == "test":
        raise ValueError("the latent ceiling is a diagnostic: it never reads the test scenes")
    steps, scales = branch_points(config, steps, scales)
    if scenes_at_once < 1:
        raise ValueError(f"scenes_at_once must be >= 1, got {scenes_at_once}")
    if not twin_eps >= 0:
        raise ValueError(f"twin_eps must be >= 0, got {twin_eps}")
    plan = set_plan(config, set_name)
    scenes = []
    for k in plan.obstacle_counts:
        options = config.scene_options((k, k), plan.spec.object_set, plan.spec.split)
        scenes.append((k, [s for r in range(plan.runs) for s in plan.seeds(k, r)], options))
    n = int(config.online.num_latents)
    states = branch_scenes(
        address,
        config,
        nets,
        scenes,
        steps,
        scales,
        trunk,
        scenes_at_once,
        on_state,
        twin_eps,
        pool_seed=plan.seed,
    )
    return {
        "set": set_name,
        "trunk": trunk,
        "steps": steps,
        "scales": scales,
        "num_latents": n,
        "twin_eps": float(twin_eps),
        "states": states,
        "summary": summarize(states, steps, scales),
    }


def summarize(states: list[dict], steps: Sequence[int], scales: Sequence[float]) -> dict:
    """Per branching step and scale: the four rates with Wilson intervals, the critic's share
    of the ceiling, the mixed states and the paired tests against the prior's mean."""
    out = {}
    for t in steps:
        here = [s for s in states if s["step"] == t]
        if not here:
            continue
        mean_ok = np.array([s["prior_mean"]["success"] for s in here])
        per_scale = {}
        for scale in scales:
            key = f"{scale:g}"
            wins = np.array([s["scales"][key]["success"] for s in here], bool)  # (S, n)
            pick = np.array([s["scales"][key]["pick"] for s in here])
            critic_ok = wins[np.arange(len(here)), pick]
            best_ok = wins.any(axis=1)
            mixed = wins.any(axis=1) & ~wins.all(axis=1)
            entry = {
                "prior_mean": rate(mean_ok),
                "critic": rate(critic_ok),
                "draw": {"success": float(wins.mean())},
                "best": rate(best_ok),
                "critic_vs_prior_mean": paired(critic_ok, mean_ok),
                "best_vs_prior_mean": paired(best_ok, mean_ok),
                "mixed_states": int(mixed.sum()),
                # In the states where the pick matters: how often the critic's pick succeeds,
                # against a random pick's chance there.
                "critic_in_mixed": float(critic_ok[mixed].mean()) if mixed.any() else None,
                "chance_in_mixed": float(wins[mixed].mean()) if mixed.any() else None,
            }
            gap = best_ok.mean() - mean_ok.mean()
            entry["critic_share"] = (
                float((critic_ok.mean() - mean_ok.mean()) / gap) if gap > 0 else None
            )
            if "twin_success" in here[0]["scales"][key]:
                twins = np.array([s["scales"][key]["twin_success"] for s in here], bool)
                entry["twins"] = twin_summary(wins, twins, pick)
            per_scale[key] = entry
        trunk_ok = np.array([s["trunk"]["success"] for s in here])
        out[str(t)] = {"states": len(here), "trunk": rate(trunk_ok), "scales": per_scale}
        if "twin_success" in here[0]["prior_mean"]:
            twin_ok = np.array([s["prior_mean"]["twin_success"] for s in here], bool)
            out[str(t)]["prior_mean_twin_agreement"] = float(np.mean(twin_ok == mean_ok))
    return out


def twin_summary(wins: np.ndarray, twins: np.ndarray, pick: np.ndarray) -> dict:
    """Draws ``wins`` (S, n) against their twins: how often a draw and its twin end alike,
    how often two different draws of a state do, and the oracle's and the critic's picks
    replayed by their twins (the oracle picks a state's first successful draw; none: fails)."""
    s, n = wins.shape
    rows = np.arange(s)
    pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
    mixed = wins.any(axis=1) & ~wins.all(axis=1)

    def agreement(x, y_of):
        return float(np.mean([x[:, a] == y_of(x)[:, b] for a, b in pairs])) if pairs else None

    oracle = np.argmax(wins, axis=1)  # the first success, or 0 where none succeeds
    return {
        "twin_agreement": float(np.mean(wins == twins)),
        "draw_agreement": agreement(wins, lambda x: x),
        "twin_agreement_in_mixed": float(np.mean(wins[mixed] == twins[mixed]))
        if mixed.any()
        else None,
        "draw_agreement_in_mixed": agreement(wins[mixed], lambda x: x) if mixed.any() else None,
        "best_replayed": rate(wins.any(axis=1) & twins[rows, oracle]),
        "critic_replayed": rate(twins[rows, pick]),
        "twin_draw": {"success": float(twins.mean())},
    }


def rate(ok: np.ndarray) -> dict:
    wins, total = int(np.sum(ok)), len(ok)
    lo, hi = wilson_interval(wins, total)
    return {"successes": wins, "success": wins / total if total else None, "lo": lo, "hi": hi}


def paired(a: np.ndarray, b: np.ndarray) -> dict:
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(b & ~a))
    return {
        "only_this": only_a,
        "only_prior_mean": only_b,
        "p_mcnemar": mcnemar_exact(only_a, only_b),
    }


def format_summary(result: dict) -> str:
    n = result["num_latents"]
    lines = [
        f"latent ceiling on {result['set']}: trunk {result['trunk']}, {n} draws per scale, "
        "each continuation holding its latent to the episode's end"
    ]
    head = ("step", "scale", "states", "mean", "draw", "critic", f"best/{n}", "share", "mixed")
    lines.append("{:>4} {:>5} {:>6} {:>7} {:>6} {:>7} {:>7} {:>6} {:>12}".format(*head))
    for t, s in result["summary"].items():
        for key, e in s["scales"].items():
            share = "-" if e["critic_share"] is None else f"{e['critic_share']:.2f}"
            mixed = f"{e['mixed_states']}"
            if e["critic_in_mixed"] is not None:
                mixed += f" {e['critic_in_mixed']:.2f}/{e['chance_in_mixed']:.2f}"
            lines.append(
                f"{t:>4} {key:>5} {s['states']:>6} {e['prior_mean']['success']:>7.3f} "
                f"{e['draw']['success']:>6.3f} {e['critic']['success']:>7.3f} "
                f"{e['best']['success']:>7.3f} {share:>6} {mixed:>12}"
            )
        trunk = s["trunk"]
        lines.append(f"{'':>4} trunk ({result['trunk']}) from these states: {trunk['success']:.3f}")
    if result.get("twin_eps", 0) > 0:
        lines += format_twins(result)
    lines.append(
        "mean: the prior's mean; draw: a random draw's expected success; critic: its pick; "
        f"best/{n}: some draw succeeds; share: (critic - mean) / (best - mean); mixed: states "
        "whose draws disagree, the critic's success there / a random pick's"
    )
    return "\n".join(lines)


def format_twins(result: dict) -> list[str]:
    def f(v):
        return "-" if v is None else f"{v:.2f}"

    lines = [
        f"twins: every candidate again with its latent + {result['twin_eps']:g} N(0, I), from the "
        "same state; agree: a draw and its twin end alike, or two draws of a state do"
    ]
    head = ("step", "scale", "agree:twin", "draws", "mixed:twin", "draws", "best", "replayed")
    lines.append("{:>4} {:>5} {:>10} {:>6} {:>10} {:>6} {:>6} {:>8}".format(*head))
    for t, s in result["summary"].items():
        for key, e in s["scales"].items():
            w = e["twins"]
            lines.append(
                f"{t:>4} {key:>5} {f(w['twin_agreement']):>10} {f(w['draw_agreement']):>6} "
                f"{f(w['twin_agreement_in_mixed']):>10} {f(w['draw_agreement_in_mixed']):>6} "
                f"{e['best']['success']:>6.3f} {w['best_replayed']['success']:>8.3f}"
            )
    return lines
