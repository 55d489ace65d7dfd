"""``eval``: a run on the evaluation protocol's scene sets (the train extra)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hcg.cli.args import add_address, add_ray_args, add_run_args, ray_summary
from hcg.cli.training import run_config

# The train extra (torch) and the ray extra load inside the command (see hcg/cli/__init__.py).


def add_commands(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a run on the fixed test scenes")
    add_address(p)
    add_run_args(p)
    p.add_argument(
        "--rows",
        help="comma-separated agent modes to evaluate instead of each set's configured rows "
        "(any mode of hcg.agent.modes, e.g. hcg,expert_plan,prior_mean)",
    )
    p.add_argument(
        "--sets",
        help="comma-separated evaluation sets (validation, test, household); "
        "default: the config's eval.sets",
    )
    p.add_argument("--out", help="output folder (default RUN/eval)")
    add_ray_args(p, "evaluation units (set x obstacle count)")
    p.set_defaults(func=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> None:
    from hcg.eval.evaluate import evaluate

    config, device = run_config(args, free=("eval", "threads"))
    rows = args.rows.split(",") if args.rows else None
    sets = getattr(args, "sets", None)  # --sets validation,test (default: the config's)
    sets = [s.strip() for s in sets.split(",") if s.strip()] if sets else None
    out = Path(args.out) if args.out else Path(args.run) / "eval"
    runner, stats = None, []
    if args.ray:
        from hcg.distributed.evaluate import ray_runner

        runner = ray_runner(args.ray, args.actors, None if args.quiet else print, stats)
    results = evaluate(
        None if args.ray else args.address,
        args.run,
        config,
        device,
        rows=rows,
        out_dir=out,
        progress=not args.quiet,
        sets=sets,
        runner=runner,
    )
    print((out / "results.md").read_text())
    latent = ", latent_plans.png" if (out / "latent_plans.png").exists() else ""
    pictures = "eval_bars.png" + latent
    print(
        f"wrote {out}/results.md, results.json, {pictures}; per set "
        + ", ".join(f"{out}/{name}/" for name in results["sets"])
        + " (results.md, results.json, episodes.jsonl, eval_bars.png)"
    )
    for line in ray_summary(stats, "units"):
        print(line)
