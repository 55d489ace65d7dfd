"""``python -m hcg``: the command line. ``info ADDRESS`` describes a server; ``health ADDRESS``
asks its grpc.health.v1 status; ``render ADDRESS`` writes pictures of a few seeded scenes;
``collect ADDRESS --out DIR`` writes expert episodes to a dataset (resumable); ``export
DATASET --out FILE.hdf5`` writes one as HDF5 in robomimic's layout (needs the export extra);
``train offline|online``, ``eval`` and ``story`` train and evaluate the HCG hierarchy
(``hcg.train``, needs the train extra); ``node start|stop`` makes a Ray cluster node with its
own server, and ``collect --ray``, ``train online --ray`` and ``eval --ray`` spread the work
over such a cluster (``hcg.distributed``, needs the ray extra)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hcg.client import Client, HcgError
from hcg.v1 import sim_pb2 as pb

TRAIN_EXTRA = ("torch", "matplotlib", "tensorboard", "imageio", "imageio_ffmpeg", "PIL")
# A missing module -> the extra that installs it.
EXTRAS = {**{name: "train" for name in TRAIN_EXTRA}, "h5py": "export", "ray": "ray"}


def cmd_info(args: argparse.Namespace) -> None:
    with Client(args.address, timeout_s=args.timeout) as client:
        info = client.info()
    o = info.default_options
    rows = [
        ("server", f"hcg-server {info.server_version} (API {info.api_version})"),
        ("MuJoCo", info.mujoco_version),
        ("simulation threads", info.threads),
        ("envs in use", f"{info.envs_in_use} in {info.pools_open} pools"),
        ("limits", f"{info.max_envs_per_pool} envs per pool, {info.max_envs_total} in all"),
        (
            "byte limits",
            f"{info.max_reply_mb:g} MB per reply, {info.max_memory_mb:.0f} MB for all pools "
            f"({info.memory_in_use_mb:.0f} MB in use)",
        ),
        ("idle pools closed after", f"{info.idle_timeout_s:g} s"),
        ("default objects", f"{pb.ObjectSet.Name(o.object_set)} / {pb.Split.Name(o.split)}"),
        ("default obstacles", f"{o.min_obstacles}-{o.max_obstacles}"),
        ("default points", f"{o.num_points} (at most {o.max_target_points} on the target)"),
        ("default horizon", f"{o.horizon} steps"),
        ("camera", f"{o.image_size} x {o.image_size} px"),
        ("action bounds", f"+-{info.max_translation_m:g} m, +-{info.max_rotation_rad:.4f} rad"),
        ("image kinds", ", ".join(info.image_kinds)),
    ]
    width = max(len(k) for k, _ in rows)
    print(f"HCG server at {args.address}")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")


def cmd_health(args: argparse.Namespace) -> None:
    """grpc.health.v1: prints the status; exits 1 unless SERVING (for probes and scripts)."""
    from hcg.client.health import check

    status = check(args.address, args.service, timeout_s=args.timeout)
    print(status)
    if status != "SERVING":
        sys.exit(1)


def cmd_render(args: argparse.Namespace) -> None:
    from hcg.images import depth_to_rgb, labels_to_rgb, write_png

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with Client(args.address, timeout_s=args.timeout) as client:
        pool = client.create_pool(args.envs, seed=args.seed, auto_reset=False)
        try:
            client.reset(pool.pool_id)
            images = client.render(pool.pool_id, kinds=("rgb", "depth", "labels", "overview"))
        finally:
            client.close_pool(pool.pool_id)
    for i in range(args.envs):
        write_png(out / f"env{i}_rgb.png", images["rgb"][i])
        write_png(out / f"env{i}_depth.png", depth_to_rgb(images["depth"][i]))
        write_png(out / f"env{i}_labels.png", labels_to_rgb(images["labels"][i]))
        write_png(out / f"env{i}_overview.png", images["overview"][i])
    print(f"wrote {4 * args.envs} pictures to {out}")


def parse_range(text: str) -> tuple[int, int]:
    lo, _, hi = text.partition("-")
    return int(lo), int(hi or lo)


def cmd_collect(args: argparse.Namespace) -> None:
    from hcg.data.collect import collect

    lo, hi = parse_range(args.obstacles)
    options = {
        "object_set": args.objects,
        "split": args.split,
        "min_obstacles": lo,
        "max_obstacles": hi,
        "num_points": args.num_points,
        "max_target_points": args.max_target_points or min(1024, args.num_points // 4),
    }
    rollout = {
        "perturb_probability": args.perturb,
        "noise_seed": args.noise_seed,
        "time_budget_s": args.budget,
    }
    common = dict(scenes=args.scenes, seed=args.seed, options=options, rollout=rollout)
    if args.ray:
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
        s = writer.stats
        print(
            f"ray: {s.items} calls on {s.actors_started} actors in {s.wall_s:.1f} s; "
            f"{s.actors_lost} actors lost, {s.reissued} calls re-issued"
        )
    else:
        writer = collect(
            args.address,
            args.out,
            **common,
            envs=args.envs,
            chunk=args.chunk,
            timeout_s=args.timeout,
        )
    total = len(writer.index)
    steps = sum(e["steps"] for e in writer.index)
    ran = writer.this_run or "nothing to do"
    print(f"{args.out}: {total} episodes ({steps} steps); this run: {ran}")


def cmd_export(args: argparse.Namespace) -> None:
    from hcg.data.export import export_hdf5

    done = export_hdf5(args.dataset, args.out, compression=args.compression)
    mb = done["bytes"] / 1e6
    print(
        f"{args.out}: {done['demos']} demos, {done['steps']} steps, {mb:.1f} MB (robomimic layout)"
    )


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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hcg", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="describe a server: versions, limits, defaults")
    p.add_argument("address", nargs="?", default="127.0.0.1:50051")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the server")
    p.set_defaults(func=cmd_info)
    p = sub.add_parser("health", help="the server's grpc.health.v1 status (exit 1 unless SERVING)")
    p.add_argument("address", nargs="?", default="127.0.0.1:50051")
    p.add_argument("--service", default="", help='"" (the server) or hcg.v1.SimulatorService')
    p.add_argument("--timeout", type=float, default=2.0)
    p.set_defaults(func=cmd_health)
    p = sub.add_parser("render", help="write RGB, depth, label and overview PNGs of seeded scenes")
    p.add_argument("address", nargs="?", default="127.0.0.1:50051")
    p.add_argument("--envs", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/render")
    p.add_argument("--timeout", type=float, default=5.0)
    p.set_defaults(func=cmd_render)
    p = sub.add_parser("collect", help="write expert episodes to a dataset folder (resumable)")
    p.add_argument("address", nargs="?", default="127.0.0.1:50051")
    p.add_argument("--out", required=True, help="dataset folder (created, or resumed)")
    p.add_argument("--scenes", type=int, default=100, help="episodes: seeds SEED .. SEED+N-1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--envs", type=int, default=4, help="envs the server steps in parallel")
    p.add_argument("--obstacles", default="0-7", help="obstacle count or range, e.g. 3-7")
    p.add_argument("--objects", default="procedural", choices=["procedural", "household"])
    p.add_argument("--split", default="train", choices=["train", "test", "all"])
    p.add_argument("--num-points", type=int, default=4096)
    p.add_argument(
        "--max-target-points", type=int, default=0, help="default: a quarter of the points"
    )
    p.add_argument("--perturb", type=float, default=0.0, help="DART: chance per step of noise")
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--budget", type=float, default=1.0, help="seconds per plan")
    p.add_argument("--chunk", type=int, default=16, help="episodes per chunk file")
    p.add_argument("--timeout", type=float, default=5.0)
    add_ray_args(p, "seeds")
    p.add_argument("--seeds-per-call", type=int, default=8, help="with --ray: seeds per call")
    p.set_defaults(func=cmd_collect)
    p = sub.add_parser("export", help="write a dataset folder as one HDF5 file (robomimic layout)")
    p.add_argument("dataset", help="dataset folder written by collect")
    p.add_argument("--out", required=True, help="HDF5 file to write, e.g. data/expert.hdf5")
    p.add_argument("--compression", default="none", choices=["none", "gzip", "lzf"])
    p.set_defaults(func=cmd_export)
    from hcg.distributed.node import add_commands as add_node_commands
    from hcg.train.commands import add_commands

    add_commands(sub)
    add_node_commands(sub)
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except (HcgError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as e:
        extra = EXTRAS.get(e.name or "")
        if extra is None:
            raise
        print(
            f"error: {e.name} is not installed; `{args.command}` needs the {extra} extra: "
            f"pip install -e 'client-py[{extra}]' (scripts/setup.sh installs it)",
            file=sys.stderr,
        )
        return 1
    return 0
