"""``train offline|dagger|online|branch-critic|single-rl``: training a run folder's networks
(the train extra)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hcg.cli.args import add_address, add_ray_args, add_run_args, comma_numbers, ray_summary
from hcg.config import TrainConfig, for_run

# The train extra (torch) and the ray extra load inside the commands that need them (see
# hcg/cli/__init__.py): every function-level ``hcg`` import below is one of those.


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
    add_address(q)
    add_run_args(q)
    q.add_argument("--data", required=True, help="cluttered-scene expert dataset folder")
    q.add_argument("--single-data", required=True, help="single-object expert dataset folder")
    q.set_defaults(func=cmd_train_dagger)
    q = stage.add_parser("online", help="critic + option classifier against the server")
    add_address(q)
    add_run_args(q)
    add_ray_args(q, "acting (online.actors actors; the learner stays here)")
    q.add_argument(
        "--data",
        help="cluttered-scene expert dataset folder for the demonstration replay "
        "(online.expert_fraction; default RUN/data/clutter); the run's DAgger rounds join it",
    )
    q.set_defaults(func=cmd_train_online)
    q = stage.add_parser(
        "branch-critic",
        help="the critic fitted to branched continuations: which latent wins from a state",
    )
    add_address(q)
    add_run_args(q)
    q.add_argument(
        "--scenes", type=int, default=24, help="label scenes per obstacle count (training objects)"
    )
    q.add_argument("--updates", type=int, default=2000, help="critic updates on the labels")
    q.add_argument("--steps", help="comma-separated steps to branch at (default 0, replan_every)")
    q.add_argument(
        "--scales", help="comma-separated scales of the draws (default online.latent_scale, 1.0)"
    )
    q.add_argument(
        "--scenes-at-once", type=int, default=2, help="scenes branched together (pool size)"
    )
    q.set_defaults(func=cmd_train_branch_critic)
    q = stage.add_parser(
        "single-rl",
        help="the single-object policy fine-tuned by TD3 with a BC term on obstacle-free scenes",
    )
    add_address(q)
    add_run_args(q)
    q.add_argument("--env-steps", type=int, default=2000, help="env steps to act (last wave ends)")
    q.add_argument(
        "--updates-per-step", type=float, default=0.25, help="critic updates per env step"
    )
    q.add_argument("--bc-weight", type=float, default=1.0, help="weight of the BC term")
    q.add_argument("--rl-weight", type=float, default=0.1, help="weight of the -Q/mean|Q| term")
    q.add_argument(
        "--noise",
        type=float,
        default=0.1,
        help="exploration noise: standard deviation as a fraction of the action's clip bound",
    )
    q.add_argument("--envs", type=int, default=8, help="scenes played at once (a wave)")
    q.add_argument(
        "--log-every", type=int, default=0, help="env steps per log record (0: online.log_every)"
    )
    q.set_defaults(func=cmd_train_single_rl)


def run_config(args: argparse.Namespace, free: tuple[str, ...] = ()):
    """The run folder's config (``hcg.config.for_run``) with ``--device`` laid over it,
    torch's threads set to its ``threads``, and its torch device."""
    from hcg.runtime import pick_device, set_threads

    config: TrainConfig = for_run(args.run, args.config, args.set, free)
    if args.device:
        config.device = args.device
    set_threads(config.threads)
    return config, pick_device(config.device)


def draw_curves(run: Path) -> None:
    """``RUN/learning_curves.png`` from the run's metrics, if it has any."""
    from hcg.eval.plots import learning_curves

    if (run / "metrics.jsonl").exists():
        learning_curves(run / "metrics.jsonl", run / "learning_curves.png")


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
    config, device = run_config(args)
    if args.ray:
        from hcg.distributed.online import train_online_on_ray

        if args.actors:
            config.online.actors = args.actors
        stats = []
        events = None if args.quiet else print
        train_online_on_ray(
            args.ray, args.run, config, device, not args.quiet, events, stats, args.data
        )
        for line in ray_summary(stats, "calls"):
            print(line)
    else:
        from hcg.train.online import train_online

        train_online(
            args.address, args.run, config, device, progress=not args.quiet, expert_data=args.data
        )
    draw_curves(Path(args.run))
    print(f"online training done: {Path(args.run) / 'models.pt'}")


def cmd_train_branch_critic(args: argparse.Namespace) -> None:
    from hcg.train.branch_critic import train_branch_critic

    if not (Path(args.run) / "models.pt").exists():
        raise ValueError(f"{args.run}: no models.pt (a trained run folder, its online stage done)")
    config, _ = run_config(args)

    done = train_branch_critic(
        args.address,
        args.run,
        config,
        scenes_per_count=args.scenes,
        updates=args.updates,
        steps=comma_numbers(args.steps, int),
        scales=comma_numbers(args.scales, float),
        scenes_at_once=args.scenes_at_once,
        progress=not args.quiet,
    )
    auc = ", ".join(
        f"{k[4:]} {v:.3f}" if v is not None else f"{k[4:]} -"
        for k, v in done.items()
        if k.startswith("auc_")
    )
    print(
        f"branch critic: {done['states']} labelled states ({done['held_out']} held out), "
        f"ranking AUC in the mixed states: {auc}; {Path(args.run) / 'models.pt'}"
    )


def cmd_train_single_rl(args: argparse.Namespace) -> None:
    from hcg.train.single_rl import Settings, train_single_rl

    settings = Settings(
        env_steps=args.env_steps,
        updates_per_step=args.updates_per_step,
        bc_weight=args.bc_weight,
        rl_weight=args.rl_weight,
        noise=args.noise,
        envs=args.envs,
        log_every=args.log_every,
    )
    settings.check()
    if not (Path(args.run) / "models.pt").exists():
        raise ValueError(
            f"{args.run}: no models.pt (a trained run folder, its single policy trained)"
        )
    config, _ = run_config(args)
    done = train_single_rl(args.address, args.run, config, settings, progress=not args.quiet)
    print(
        f"single-object RL: {done['env_steps']} env steps, {done['episodes']} episodes "
        f"(success {done['success_rate_all']:.3f} while exploring), "
        f"{done['critic_updates']} critic and {done['actor_updates']} actor updates; "
        f"{Path(args.run) / 'models.pt'}"
    )
