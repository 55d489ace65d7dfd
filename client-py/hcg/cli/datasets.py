"""``collect``, ``verify`` and ``export``: expert datasets."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hcg.cli.args import add_address, add_ray_args, parse_range, ray_summary
from hcg.data.collect import collect
from hcg.data.export import export_hdf5
from hcg.data.lerobot_export import export_lerobot
from hcg.data.verify import find_datasets, verify_dataset


def add_commands(sub) -> None:
    p = sub.add_parser("collect", help="write expert episodes to a dataset folder (resumable)")
    add_address(p)
    p.add_argument("--out", required=True, help="dataset folder (created, or resumed)")
    p.add_argument("--scenes", type=int, default=100, help="episodes: seeds SEED .. SEED+N-1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--envs", type=int, default=4, help="envs the server steps in parallel")
    p.add_argument("--obstacles", default="0-7", help="obstacle count or range, e.g. 3-7")
    p.add_argument("--objects", default="procedural", choices=["procedural", "household"])
    p.add_argument(
        "--split",
        default="train",
        choices=["train", "test", "all", "validation", "fit"],
        help="the objects (protocol 2.0's stories train on fit; validation: procedural only)",
    )
    p.add_argument("--num-points", type=int, default=4096)
    p.add_argument(
        "--max-target-points", type=int, default=0, help="default: a quarter of the points"
    )
    p.add_argument("--perturb", type=float, default=0.0, help="DART: chance per step of noise")
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument(
        "--planning-iterations",
        type=int,
        default=None,
        help="the expert's budget per plan in CHOMP iterations (default: the server's; "
        "the same episodes on any machine under any load)",
    )
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        help="a wall-clock budget per plan, seconds, instead (episodes then depend on the "
        "machine's load where it binds); with --planning-iterations, both bound the plan",
    )
    p.add_argument(
        "--probe-grasps",
        action="store_true",
        help="probe every step with a grasp in the server and store closure_success "
        "(hindsight grasp labels)",
    )
    p.add_argument("--chunk", type=int, default=16, help="episodes per chunk file")
    p.add_argument("--timeout", type=float, default=5.0)
    add_ray_args(p, "seeds")
    p.add_argument("--seeds-per-call", type=int, default=8, help="with --ray: seeds per call")
    p.set_defaults(func=cmd_collect)
    p = sub.add_parser(
        "verify",
        help="check a dataset's chunks against their recorded sizes and SHA-256 digests; "
        "exits 1 if one is missing, truncated or corrupted",
    )
    p.add_argument(
        "paths",
        nargs="+",
        metavar="DIR",
        help="a dataset folder, or a folder (a story's run) whose datasets below it are checked",
    )
    p.set_defaults(func=cmd_verify)
    p = sub.add_parser(
        "export",
        help="write a dataset folder as one HDF5 file (robomimic layout) or a LeRobot dataset",
    )
    p.add_argument("dataset", help="dataset folder written by collect or a DAgger round")
    p.add_argument(
        "--out",
        required=True,
        help="HDF5 file to write (e.g. data/expert.hdf5), or with --format lerobot a new folder",
    )
    p.add_argument(
        "--format",
        default="hdf5",
        choices=["hdf5", "lerobot"],
        help="hdf5: robomimic's layout (the default); lerobot: LeRobotDataset v3.0 (parquet)",
    )
    p.add_argument(
        "--compression", choices=["none", "gzip", "lzf"], help="HDF5 only (default none)"
    )
    p.set_defaults(func=cmd_export)


def cmd_collect(args: argparse.Namespace) -> None:
    lo, hi = parse_range(args.obstacles)
    options = {
        "object_set": args.objects,
        "split": args.split,
        "min_obstacles": lo,
        "max_obstacles": hi,
        "num_points": args.num_points,
        "max_target_points": args.max_target_points or min(1024, args.num_points // 4),
    }
    rollout = {"perturb_probability": args.perturb, "noise_seed": args.noise_seed}
    if args.budget is not None:
        rollout["time_budget_s"] = args.budget
    if args.planning_iterations is not None:
        rollout["planning_iterations"] = args.planning_iterations
    if args.probe_grasps:
        rollout["probe_grasps"] = True
    common = dict(scenes=args.scenes, seed=args.seed, options=options, rollout=rollout)
    if args.ray:
        # The ray extra, imported only for --ray (see hcg/cli/__init__.py).
        from hcg.distributed.collect import collect_on_ray

        writer = collect_on_ray(
            args.ray,
            args.out,
            **common,
            envs=args.envs,
            chunk=args.chunk,
            seeds_per_call=args.seeds_per_call,
            actors=args.actors,
        )
        print(*ray_summary([writer.stats], "calls"), sep="\n")
    else:
        writer = collect(
            args.address,
            args.out,
            **common,
            envs=args.envs,
            chunk=args.chunk,
            timeout_s=args.timeout,
        )
    for problem in writer.found_broken:
        fixed = "redone" if problem.chunk not in writer.broken_chunks() else "still broken"
        print(f"{problem.path}: {problem.kind}, {fixed} (scene seeds {problem.seeds})")
    total = len(writer.index)
    steps = sum(e["steps"] for e in writer.index)
    ran = writer.this_run or "nothing to do"
    print(
        f"{args.out}: {total} episodes ({steps} steps); planner {writer.planner}; this run: {ran}"
    )


def cmd_verify(args: argparse.Namespace) -> None:
    for path in args.paths:
        if not Path(path).is_dir():
            raise ValueError(f"{path} is not a folder")
    roots = [root for path in args.paths for root in find_datasets(path)]
    if not roots:
        raise ValueError(f"no dataset folder (with meta.json and chunks/) in {args.paths}")
    broken = 0
    for root in roots:
        v = verify_dataset(root)
        unchecked = v.chunks - v.checksummed
        sums = (
            "no checksums (written before hcg 0.5): chunks checked by loading them, a flipped "
            "bit inside an array goes unseen"
            if v.checksummed == 0 and v.chunks
            else f"{v.checksummed} with sha256"
            + (f", {unchecked} without (checked by loading)" if unchecked else "")
        )
        print(f"{root}: {v.chunks} chunks, {v.episodes} episodes ({v.steps} steps); {sums}")
        for p in v.problems:
            seeds = ", ".join(str(s) for s in p.seeds)
            print(f"  {p.path.name}: {p.kind} ({p.detail}); episodes of scene seeds {seeds}")
        if v.problems:
            broken += 1
            lost = sum(len(p.seeds) for p in v.problems)
            print(
                f"  BROKEN: {len(v.problems)} of {v.chunks} chunks, {lost} of {v.episodes} "
                "episodes; collecting into this folder again (the same `collect` or story) "
                "redoes exactly those"
            )
        else:
            print("  ok")
    if broken:
        print(f"{broken} of {len(roots)} datasets broken", file=sys.stderr)
        sys.exit(1)


def cmd_export(args: argparse.Namespace) -> None:
    if args.format == "lerobot":
        if args.compression is not None:
            raise ValueError("--compression is for --format hdf5 (LeRobot's parquet is snappy)")
        done = export_lerobot(args.dataset, args.out)
        mb = done["bytes"] / 1e6
        print(
            f"{args.out}: {done['episodes']} episodes, {done['frames']} frames, "
            f"{done['files']} files, {mb:.1f} MB (LeRobot v3.0)"
        )
        return
    done = export_hdf5(args.dataset, args.out, compression=args.compression or "none")
    mb = done["bytes"] / 1e6
    print(
        f"{args.out}: {done['demos']} demos, {done['steps']} steps, {mb:.1f} MB (robomimic layout)"
    )
