"""``diagnose imitation-gap|label-fit|sampler-gap|latent-ceiling``: diagnostics of a trained run
(``hcg.diagnose``, the train extra). Each prints its table and writes every number as JSON
(``--out``, default RUN/<name>.json); none touches the test sets."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hcg.cli.args import add_address, comma_numbers

# The train extra (torch) loads inside the command (see hcg/cli/__init__.py).


def add_commands(sub) -> None:
    p = sub.add_parser("diagnose", help="diagnostics of a trained run (needs the train extra)")
    which = p.add_subparsers(dest="diagnostic", required=True)
    q = which.add_parser(
        "imitation-gap",
        help="the policy given the expert's plan on validation scenes against the expert's "
        "labels from the states it reached",
    )
    add_address(q)
    add_common(q, "imitation_gap")
    q.add_argument("--scenes", type=int, default=12, help="validation scenes per obstacle count")
    q.set_defaults(func=cmd_imitation_gap)
    q = which.add_parser(
        "label-fit", help="the policy against the labels it was trained on (no server)"
    )
    add_common(q, "label_fit")
    q.add_argument(
        "--data",
        help="comma-separated dataset folders under RUN/data (default: every DAgger round)",
    )
    q.add_argument("--data-root", help="where those folders are (default RUN/data)")
    q.add_argument("--lag", type=int, default=0, help="plans from up to this many steps earlier")
    q.add_argument("--steps", type=int, default=3000, help="random steps scored")
    q.set_defaults(func=cmd_label_fit)
    q = which.add_parser(
        "sampler-gap",
        help="the policy with its latent from several agent modes on the same validation scenes",
    )
    add_address(q)
    add_common(q, "sampler_gap")
    q.add_argument(
        "--rows",
        default="expert_plan,no_option,sampled,prior_mean,oracle_best_of_n",
        help="comma-separated agent modes",
    )
    q.add_argument("--reference", default="no_option", help="the row the others are paired with")
    q.set_defaults(func=cmd_sampler_gap)
    q = which.add_parser(
        "latent-ceiling",
        help="from branched states, every latent the critic chooses among played to the end: "
        "the oracle best of n against the prior's mean and the critic's pick",
    )
    add_address(q)
    add_common(q, "latent_ceiling")
    q.add_argument(
        "--steps",
        default=None,
        help="comma-separated steps to branch at (default 0, replan_every)",
    )
    q.add_argument(
        "--scales",
        default=None,
        help="comma-separated scales of the draws (default online.latent_scale and 1.0)",
    )
    q.add_argument("--trunk", default="hcg", help="the agent mode that acts between branchings")
    q.add_argument(
        "--scenes-at-once", type=int, default=2, help="scenes branched together (pool size)"
    )
    q.add_argument(
        "--twins",
        type=float,
        default=0.0,
        metavar="EPS",
        help="also play every candidate's twin, its latent + EPS N(0, I) (0: none)",
    )
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=cmd_latent_ceiling)


def add_common(p: argparse.ArgumentParser, name: str) -> None:
    p.add_argument("--run", required=True, help="a trained run folder (models.pt, config.json)")
    p.add_argument("--out", help=f"JSON with every number (default RUN/{name}.json)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config overrides for this diagnostic, e.g. eval.validation_runs=5",
    )


def write(args, name: str, summary: dict, text: str) -> None:
    out = Path(args.out) if args.out else Path(args.run) / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1) + "\n")
    print(text)
    print(f"everything is in {out}")


def cmd_imitation_gap(args: argparse.Namespace) -> None:
    from hcg.diagnose import imitation_gap as d
    from hcg.diagnose.trained import load_trained_run

    config, nets, _ = load_trained_run(args.run, "policy", args.set)
    summary = d.imitation_gap(args.address, config, nets, args.scenes)
    write(args, "imitation_gap", summary, d.format_summary(summary))


def cmd_label_fit(args: argparse.Namespace) -> None:
    from hcg.diagnose import label_fit as d
    from hcg.diagnose.trained import load_trained_run

    config, nets, _ = load_trained_run(args.run, "policy", args.set)
    names = [n for n in args.data.split(",") if n] if args.data else None
    root = Path(args.data_root) if args.data_root else None
    folders = d.dataset_folders(Path(args.run), names, root)
    summary = d.label_fit(config, nets, folders, args.lag, args.steps)
    write(args, "label_fit", summary, d.format_summary(summary))


def cmd_sampler_gap(args: argparse.Namespace) -> None:
    from hcg.agent.modes import check_rows, mode
    from hcg.diagnose import sampler_gap as d
    from hcg.diagnose.trained import load_trained_run

    rows = check_rows([r for r in args.rows.split(",") if r], "rows")
    needs = "critic" if any("critic" in mode(r).needs for r in rows) else "policy"
    config, nets, _ = load_trained_run(args.run, needs, args.set)

    def on_row(row, episodes) -> None:
        wins = sum(e["success"] > 0.5 for e in episodes)
        print(f"{row}: {wins}/{len(episodes)}", flush=True)

    summary = d.sampler_gap(args.address, config, nets, rows, args.reference, on_row)
    write(args, "sampler_gap", summary, d.format_summary(summary))


def cmd_latent_ceiling(args: argparse.Namespace) -> None:
    from hcg.agent.modes import check_rows
    from hcg.diagnose import latent_ceiling as d
    from hcg.diagnose.trained import load_trained_run
    from hcg.progress import progress_bar

    check_rows([args.trunk], "trunk")
    config, nets, _ = load_trained_run(args.run, "critic", args.set)

    bar = progress_bar(not args.quiet, desc="branched states", unit="state")
    try:
        result = d.latent_ceiling(
            args.address,
            config,
            nets,
            steps=comma_numbers(args.steps, int),
            scales=comma_numbers(args.scales, float),
            trunk=args.trunk,
            scenes_at_once=args.scenes_at_once,
            on_state=lambda _: bar.update(1),
            twin_eps=args.twins,
        )
    finally:
        bar.close()
    write(args, "latent_ceiling", result, d.format_summary(result))
