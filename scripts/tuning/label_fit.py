"""How well a trained plan-conditioned policy fits labels it was trained on: on (up to) 3000
random steps of a run's datasets, the policy's action and goal against the expert's labels,
given the embedding of the plan from the same step or from ``--lag`` steps earlier (a latent
held between replans, as the agent holds one), translation and rotation apart, by the plan
steps the expert still had to go. Medians of the label's and the prediction's size, their ratio
and the cosine between them. No server; seconds. A policy that cannot fit its own labels has a
problem no amount of closed-loop data fixes.

    .venv/bin/python scripts/tuning/label_fit.py --run RUN --lag 11 \
        --data dagger_clutter_r3,dagger_clutter_r4
    .venv/bin/python scripts/tuning/label_fit.py --run RUN --lag 0
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from imitation_gap import agreement_rows  # this folder's: the same table, closed loop
from trained_run import load_trained_run  # this folder's

from hcg.train.data import load_expert_steps


def predictions(nets, steps, idx: torch.Tensor, lag: int, generator) -> dict[str, np.ndarray]:
    out: dict[str, list] = {"action": [], "goal": [], "label_action": [], "label_goal": []}
    steps_to_go = []
    with torch.no_grad():
        for chunk in idx.split(100):
            plan_idx = steps.earlier(chunk, lag, generator) if lag else None
            b = steps.batch(chunk, torch.device("cpu"), plan_idx)
            z = nets.plan_encoder(b["plan_points"], b["ee_from_plan"], b["plan_length"])
            pred = nets.policy(
                b["points"], b["joints"], b["remaining"], z, None, b["latent_from_ee"]
            )
            out["action"].append(pred.action)
            out["goal"].append(pred.goal)
            out["label_action"].append(b["action"])
            out["label_goal"].append(b["goal"])
            steps_to_go.append(b["steps_to_go"])
    arrays = {k: torch.cat(v).numpy() for k, v in out.items()}
    arrays["steps_to_go"] = torch.cat(steps_to_go).numpy()
    return arrays


def fit_table(p: dict[str, np.ndarray]) -> list[dict]:
    rows = []
    for output in ("action", "goal"):
        pairs = agreement_rows(p[output], p[f"label_{output}"], p["steps_to_go"])
        rows += [{"output": output, **r} for r in pairs]
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="a trained run folder (models.pt, config.json)")
    p.add_argument(
        "--data",
        help="comma-separated dataset folders under RUN/data (default: every DAgger round)",
    )
    p.add_argument("--data-root", help="where those folders are (default RUN/data)")
    p.add_argument("--lag", type=int, default=0, help="plans from up to this many steps earlier")
    p.add_argument("--steps", type=int, default=3000, help="random steps scored")
    args = p.parse_args()
    run = Path(args.run)
    root = Path(args.data_root) if args.data_root else run / "data"
    names = (
        args.data.split(",")
        if args.data
        else sorted(d.name for d in root.glob("dagger_clutter_r*"))
    )
    if not names:
        raise SystemExit(f"{root}: no dataset folders (name them with --data)")
    config, nets, _ = load_trained_run(run, "policy")
    nets.eval()
    steps = load_expert_steps([root / n for n in names], config.offline.plan_steps)
    generator = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(steps), generator=generator)[: args.steps]
    rows = fit_table(predictions(nets, steps, idx, args.lag, generator))
    print(f"{len(idx)} steps of {', '.join(names)}; plans up to {args.lag} steps earlier")
    head = ("output", "part", "plan steps left", "steps", "label", "policy", "ratio", "cos")
    print("{:<7} {:<16} {:>15} {:>6} {:>7} {:>7} {:>6} {:>5}".format(*head))
    for r in rows:
        print(
            f"{r['output']:<7} {r['part']:<16} {r['steps_to_go']:>15} {r['n']:>6} "
            f"{r['expert']:>7.3f} {r['policy']:>7.3f} {r['ratio']:>6.2f} {r['cos']:>5.2f}"
        )


if __name__ == "__main__":
    main()
