"""``python -m hcg train offline|online``, ``python -m hcg eval`` and ``python -m hcg story``
(collect, train, evaluate and draw, into one folder). A run folder keeps its ``config.json``;
later commands on the same folder read it back, and a different config is refused rather than
mixed into the same checkpoints."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

DEFAULT_CONFIG = "cpu-small"


def add_commands(sub) -> None:
    p = sub.add_parser("train", help="train the HCG networks (needs the train extra: torch)")
    stage = p.add_subparsers(dest="stage", required=True)
    q = stage.add_parser("offline", help="plan encoder + policy, BC, sampler, single-object policy")
    add_run_args(q)
    q.add_argument("--data", required=True, help="cluttered-scene expert dataset folder")
    q.add_argument("--single-data", help="single-object expert dataset folder")
    q.set_defaults(func=cmd_train_offline)
    q = stage.add_parser(
        "dagger",
        help="offline training with DAgger rounds on the server's expert (policy, single, bc)",
    )
    q.add_argument("address", nargs="?", default="127.0.0.1:50051")
    add_run_args(q)
    q.add_argument("--data", required=True, help="cluttered-scene expert dataset folder")
    q.add_argument("--single-data", required=True, help="single-object expert dataset folder")
    q.set_defaults(func=cmd_train_dagger)
    q = stage.add_parser("online", help="critic + option classifier against the server")
    q.add_argument("address", nargs="?", default="127.0.0.1:50051")
    add_run_args(q)
    from hcg.cli import add_ray_args

    add_ray_args(q, "acting (online.actors actors; the learner stays here)")
    q.set_defaults(func=cmd_train_online)
    p = sub.add_parser("eval", help="evaluate a run on the fixed test scenes")
    p.add_argument("address", nargs="?", default="127.0.0.1:50051")
    add_run_args(p)
    p.add_argument("--rows", help="comma-separated subset of the config's eval rows")
    p.add_argument(
        "--sets",
        help="comma-separated evaluation sets (validation, test, household); "
        "default: the config's eval.sets",
    )
    p.add_argument("--out", help="output folder (default RUN/eval)")
    from hcg.cli import add_ray_args

    add_ray_args(p, "evaluation units (set x obstacle count)")
    p.set_defaults(func=cmd_eval)
    p = sub.add_parser("story", help="collect, train offline and online, evaluate: one folder")
    p.add_argument("address", nargs="?", default="127.0.0.1:50051")
    add_run_args(p, run_flag="--out")
    p.set_defaults(func=cmd_story)


def add_run_args(p, run_flag: str = "--run") -> None:
    p.add_argument(run_flag, dest="run", required=True, help="run folder (created or resumed)")
    p.add_argument(
        "--config",
        help="preset name (cpu-small, cpu-long, paper) or JSON file; default: the run's "
        f"config.json, else {DEFAULT_CONFIG}",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one config value (repeatable), e.g. --set offline.policy_steps=200",
    )
    p.add_argument("--device", help="torch device (default: the config's, auto = cuda if any)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run_config(args, free: tuple[str, ...] = ()):
    """The run folder's config: read back, or made from --config/--set and saved. Sections
    named in ``free`` may differ from the saved config (``eval`` for an evaluation, which
    changes nothing trained); they apply to this command only and are not saved."""
    from hcg.train import config as cfg

    run = Path(args.run)
    saved = run / "config.json"
    if saved.exists():
        stored = cfg.load(saved)
        config = stored
        if args.config or args.set:
            wanted = cfg.load(args.config or saved, args.set)
            fixed = {k: v for k, v in wanted.to_dict().items() if k not in free}
            if fixed != {k: v for k, v in stored.to_dict().items() if k not in free}:
                also = f" (only {', '.join(free)} may change here)" if free else ""
                raise ValueError(
                    f"{run} was made with another config ({saved}){also}; use another "
                    "folder, or drop --config/--set to continue this run"
                )
            config = wanted
    else:
        config = cfg.load(args.config or DEFAULT_CONFIG, args.set)
        run.mkdir(parents=True, exist_ok=True)
        config.save(saved)
    if args.device:
        config.device = args.device
    import torch

    if config.threads > 0:
        torch.set_num_threads(config.threads)
    return config, cfg.pick_device(config.device)


def cmd_train_offline(args: argparse.Namespace) -> None:
    from hcg.train.offline import train_offline

    config, device = run_config(args)
    train_offline(args.run, config, args.data, args.single_data, device, progress=not args.quiet)
    draw_curves(Path(args.run))
    print(f"offline training done: {Path(args.run) / 'models.pt'}")


def cmd_train_dagger(args: argparse.Namespace) -> None:
    from hcg.train.dagger import train_with_dagger

    config, device = run_config(args)
    train_with_dagger(
        args.address, args.run, config, args.data, args.single_data, device, not args.quiet
    )
    draw_curves(Path(args.run))
    print(f"offline training with DAgger done: {Path(args.run) / 'models.pt'}")


def cmd_train_online(args: argparse.Namespace) -> None:
    from hcg.train.online import train_online

    config, device = run_config(args)
    if args.ray:
        from hcg.distributed.online import train_online_on_ray

        if args.actors:
            config.online.actors = args.actors
        stats = []
        events = None if args.quiet else print
        train_online_on_ray(args.ray, args.run, config, device, not args.quiet, events, stats)
        for s in stats:
            print(
                f"ray: {s.items} calls on {s.actors_started} actors in {s.wall_s:.1f} s; "
                f"{s.actors_lost} actors lost, {s.reissued} calls re-issued"
            )
    else:
        train_online(args.address, args.run, config, device, progress=not args.quiet)
    draw_curves(Path(args.run))
    print(f"online training done: {Path(args.run) / 'models.pt'}")


def cmd_eval(args: argparse.Namespace) -> None:
    from hcg.train.evaluate import evaluate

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
    for s in stats:
        print(
            f"ray: {s.items} units on {s.actors_started} actors in {s.wall_s:.1f} s; "
            f"{s.actors_lost} actors lost, {s.reissued} units re-issued"
        )


def cmd_story(args: argparse.Namespace) -> None:
    """The whole pipeline on one server, resumable step by step; timings in timings.json."""
    from hcg.data.collect import collect
    from hcg.train.dagger import train_with_dagger
    from hcg.train.evaluate import evaluate
    from hcg.train.online import env_options, train_online

    config, device = run_config(args)
    run = Path(args.run)
    timings_path = run / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.exists() else {}
    progress = not args.quiet
    c = config.collect
    rollout = {"perturb_probability": c.perturb, "noise_seed": config.seed, "time_budget_s": 1.0}

    def stage(name, fn):
        started = time.perf_counter()
        print(f"== {name}", flush=True)
        fn()
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - started
        timings_path.write_text(json.dumps(timings, indent=2) + "\n")

    clutter, single = run / "data" / "clutter", run / "data" / "single"
    stage(
        "collect",
        lambda: (
            collect(
                args.address,
                clutter,
                scenes=c.clutter_scenes,
                seed=0,
                options=env_options(config),
                rollout=rollout,
                envs=c.envs,
                progress=progress,
                desc="collect clutter",
            ),
            collect(
                args.address,
                single,
                scenes=c.single_scenes,
                seed=1_000_000,
                options={**env_options(config), "min_obstacles": 0, "max_obstacles": 0},
                rollout=rollout,
                envs=c.envs,
                progress=progress,
                desc="collect single",
            ),
        ),
    )
    train_with_dagger(args.address, run, config, clutter, single, device, progress, stage)
    stage("train online", lambda: train_online(args.address, run, config, device, progress))
    stage("eval", lambda: evaluate(args.address, run, config, device, progress=progress))
    draw_curves(run)
    print((run / "eval" / "results.md").read_text())
    print(f"stage seconds: { {k: round(v) for k, v in timings.items()} }")
    print(
        f"everything is in {run}: eval/results.md, eval/results.json, eval/eval_bars.png, "
        "eval/latent_plans.png, learning_curves.png, tensorboard/, models.pt"
    )


def draw_curves(run: Path) -> None:
    from hcg.train.plots import learning_curves

    if (run / "metrics.jsonl").exists():
        learning_curves(run / "metrics.jsonl", run / "learning_curves.png")
