"""Flags that several commands share: ``--ray``/``--actors`` and a run folder's flags."""

from __future__ import annotations

import argparse

from hcg.config import DEFAULT_PRESET


def add_ray_args(p: argparse.ArgumentParser, what: str) -> None:
    """``--ray ADDRESS`` (spread the work over a Ray cluster's hcg nodes; ADDRESS positional
    is then unused) and ``--actors``."""
    p.add_argument(
        "--ray",
        metavar="HEAD:PORT",
        help=f"spread the {what} over the Ray cluster at HEAD:PORT (nodes from "
        "`python -m hcg node start`; needs the ray extra)",
    )
    p.add_argument("--actors", type=int, help="with --ray: actors (default: the hcg_slots)")


def add_address(p: argparse.ArgumentParser) -> None:
    """The server's address, a positional with the local default."""
    p.add_argument("address", nargs="?", default="127.0.0.1:50051")


def add_run_args(p: argparse.ArgumentParser, run_flag: str = "--run") -> None:
    """The run folder and its config: ``--run`` (or ``run_flag``), ``--config``, ``--set``,
    ``--device`` and ``--quiet``."""
    p.add_argument(run_flag, dest="run", required=True, help="run folder (created or resumed)")
    p.add_argument(
        "--config",
        help="preset name (cpu-small, cpu-long, paper) or JSON file; default: the run's "
        f"config.json, else {DEFAULT_PRESET}",
    )
    add_set_arg(p, "offline.policy_steps=200")
    p.add_argument("--device", help="torch device (default: the config's, auto = cuda if any)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def add_set_arg(p: argparse.ArgumentParser, example: str) -> None:
    """``--set SECTION.KEY=VALUE`` (repeatable): one config value overridden."""
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help=f"override one config value (repeatable), e.g. --set {example}",
    )


def parse_range(text: str) -> tuple[int, int]:
    """``3-7`` -> (3, 7); ``5`` -> (5, 5)."""
    lo, _, hi = text.partition("-")
    return int(lo), int(hi or lo)


def comma_numbers(text: str | None, kind=int) -> list | None:
    """``0,12`` -> [0, 12] (each ``kind``); None stays None (the command's default)."""
    return None if text is None else [kind(v) for v in text.split(",") if v]


def ray_summary(stats, what: str) -> list[str]:
    """One line per Ray work loop's stats (``hcg.distributed.cluster.RunStats``)."""
    return [
        f"ray: {s.items} {what} on {s.actors_started} actors in {s.wall_s:.1f} s; "
        f"{s.actors_lost} actors lost, {s.reissued} {what} re-issued"
        for s in stats
    ]
