"""``eval``: a run on the evaluation protocol's scene sets; ``eval-policy``: any policy on them;
``protocol``: the protocol's name, version and digest, and freezing its expert-solved scenes
(the train extra)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hcg.cli.args import add_address, add_ray_args, add_run_args, add_set_arg, ray_summary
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
        help="comma-separated evaluation sets (validation, test, household, test_paper_rule); "
        "default: the config's eval.sets",
    )
    p.add_argument("--out", help="output folder (default RUN/eval)")
    add_ray_args(p, "evaluation units (set x obstacle count)")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "eval-policy",
        help="score a policy of your own on the protocol's scene sets",
        description="Scores a policy on the evaluation protocol: the same sets, tables, "
        "files and videos as `eval` (docs/evaluation.md#score-your-own-policy).",
    )
    add_address(p)
    p.add_argument(
        "--policy",
        required=True,
        metavar="MODULE:FACTORY",
        help="module:attr or path/to/file.py:attr; attr(num_envs, observation_space, "
        "action_space, **args) returns an object with act(obs) (or attr is such an object)",
    )
    p.add_argument(
        "--arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a keyword for the factory (repeatable; VALUE read as JSON, else as a string)",
    )
    p.add_argument("--name", help="the policy's row name (default: from the policy)")
    p.add_argument("--out", default="eval-policy", help="output folder (default eval-policy)")
    p.add_argument(
        "--sets",
        help="comma-separated evaluation sets (validation, test, household, test_paper_rule); "
        "default: the config's eval.sets",
    )
    p.add_argument(
        "--rows",
        help="comma-separated agent modes to evaluate beside it (open_loop_expert needs no "
        "run; modes with networks need --run)",
    )
    p.add_argument("--run", help="a run folder whose networks the --rows act with")
    p.add_argument(
        "--config",
        help="preset name or JSON file sizing the sets (default: the --run's config, else "
        "the protocol's standard preset, cpu-small)",
    )
    add_set_arg(p, "eval.video_episodes=0")
    p.add_argument("--device", default="cpu", help="torch device of the --rows' networks")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_eval_policy)

    p = sub.add_parser(
        "protocol",
        help="the evaluation protocol's name, version and digest",
        description="Prints the protocol's name, version, digest and definition; --freeze "
        "recomputes its expert-solved scenes on a server and writes the lock (after a version "
        "bump).",
    )
    p.add_argument("--freeze", metavar="ADDRESS", help="recompute the expert-solved scenes")
    p.add_argument(
        "--carry",
        action="store_true",
        help="write the lock for this version with the lock's expert-solved scenes (a bump "
        "that only adds sets of frozen scenes and rows)",
    )
    p.add_argument(
        "--version",
        dest="protocol_version",
        metavar="V",
        help="print an earlier version as the lock keeps it (e.g. 1.0)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_protocol)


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


def parse_kwargs(pairs: list[str]) -> dict:
    """``["a=1", "run=x"]`` -> ``{"a": 1, "run": "x"}`` (values JSON where they parse)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.isidentifier():
            raise ValueError(f"--arg must be KEY=VALUE with KEY a Python name, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def cmd_eval_policy(args: argparse.Namespace) -> None:
    from hcg.config import for_run, load
    from hcg.eval.api import evaluate_policy, load_factory
    from hcg.eval.protocol import STANDARD_PRESET

    if args.run and not args.config and not args.set:
        config = for_run(args.run)
    else:
        config = load(args.config or STANDARD_PRESET, args.set)
    sets = [s.strip() for s in args.sets.split(",") if s.strip()] if args.sets else None
    rows = [r.strip() for r in args.rows.split(",") if r.strip()] if args.rows else []
    results = evaluate_policy(
        load_factory(args.policy),
        args.address,
        sets=sets,
        out_dir=args.out,
        name=args.name,
        config=config,
        rows=rows,
        run=args.run,
        policy_kwargs=parse_kwargs(args.arg),
        progress=not args.quiet,
        device=args.device,
    )
    out = Path(args.out)
    print((out / "results.md").read_text())
    print(
        f"wrote {out}/results.md, results.json, eval_bars.png; per set "
        + ", ".join(f"{out}/{name}/" for name in results["sets"])
    )


def cmd_protocol(args: argparse.Namespace) -> None:
    from hcg.eval import protocol

    version = getattr(args, "protocol_version", None)
    if version not in (None, protocol.VERSION):
        kept = protocol.released_definition(version)
        released = protocol.read_lock()["digests"][version]
        counts = {k: len(v) for k, v in kept["expert_solved"].items()}
        print(
            f"protocol {protocol.NAME} {version} (earlier; current {protocol.VERSION}), digest "
            f"{released} (released), expert-solved scenes per set {counts}"
        )
        print(json.dumps(kept["definition"], indent=1))
        return
    if args.freeze:
        from hcg.eval.freeze import freeze_expert_solved

        lock = freeze_expert_solved(args.freeze, progress=not args.quiet)
        counts = {k: len(v) for k, v in lock["expert_solved"].items()}
        print(f"wrote {protocol.LOCK}: expert-solved scenes per set {counts}")
    elif getattr(args, "carry", False):
        lock = protocol.carry_lists()
        counts = {k: len(v) for k, v in lock["expert_solved"].items()}
        print(f"wrote {protocol.LOCK}: carried expert-solved scenes per set {counts}")
    lock = protocol.read_lock()
    current = protocol.digest()
    released = lock.get("digests", {}).get(protocol.VERSION)
    state = "released" if released == current else "NOT the released digest of this version"
    print(f"protocol {protocol.NAME} {protocol.VERSION}, digest {current} ({state})")
    print(json.dumps(protocol.definition(), indent=1))
