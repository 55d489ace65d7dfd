"""``story``: collect, train offline and online, evaluate, into one folder (the train extra;
the pipeline is ``hcg.pipeline``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hcg.cli.args import add_address, add_run_args
from hcg.cli.training import draw_curves, run_config


def add_commands(sub) -> None:
    p = sub.add_parser("story", help="collect, train offline and online, evaluate: one folder")
    add_address(p)
    add_run_args(p, run_flag="--out")
    p.add_argument(
        "--reconnect-s",
        type=float,
        help="seconds to wait for a server that went away (default $HCG_RECONNECT_S, else "
        "120; 0: fail at once)",
    )
    p.add_argument(
        "--restarts",
        type=int,
        default=3,
        metavar="N",
        help="run a stage again from its last checkpoint after the server restarted under "
        "it, at most N times per stage (default 3)",
    )
    p.set_defaults(func=cmd_story)


def cmd_story(args: argparse.Namespace) -> None:
    """The whole pipeline on one server, resumable step by step; timings in timings.json."""
    # The train extra (torch), imported inside the command (see hcg/cli/__init__.py).
    from hcg.pipeline import run_story

    config, device = run_config(args)
    run = Path(args.run)
    timings = run_story(
        args.address,
        run,
        config,
        device,
        progress=not args.quiet,
        reconnect_s=args.reconnect_s,
        restarts=args.restarts,
    )
    draw_curves(run)
    print((run / "eval" / "results.md").read_text())
    print(f"stage seconds: { {k: round(v) for k, v in timings.items()} }")
    print(
        f"everything is in {run}: eval/results.md, eval/results.json, eval/eval_bars.png, "
        "eval/latent_plans.png, learning_curves.png, tensorboard/, models.pt"
    )
