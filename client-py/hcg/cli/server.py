"""``info``, ``health`` and ``render``: asking a running server."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hcg.cli.args import add_address
from hcg.client import Client, HandGeometry
from hcg.client.connection import default_planner
from hcg.client.health import check
from hcg.images import depth_to_rgb, labels_to_rgb, write_png
from hcg.v1 import sim_pb2 as pb


def add_commands(sub) -> None:
    p = sub.add_parser("info", help="describe a server: versions, limits, defaults")
    add_address(p)
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the server")
    p.set_defaults(func=cmd_info)
    p = sub.add_parser("health", help="the server's grpc.health.v1 status (exit 1 unless SERVING)")
    add_address(p)
    p.add_argument("--service", default="", help='"" (the server) or hcg.v1.SimulatorService')
    p.add_argument("--timeout", type=float, default=2.0)
    p.set_defaults(func=cmd_health)
    p = sub.add_parser("render", help="write RGB, depth, label and overview PNGs of seeded scenes")
    add_address(p)
    p.add_argument("--envs", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/render")
    p.add_argument("--timeout", type=float, default=5.0)
    p.set_defaults(func=cmd_render)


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
        (
            "sessions",
            f"{info.sessions_open} open of at most {info.max_sessions}"
            if info.max_sessions > 0
            else "none (a server before 0.5.0)",
        ),
        ("expert budget", expert_budget(info)),
        ("default objects", f"{pb.ObjectSet.Name(o.object_set)} / {pb.Split.Name(o.split)}"),
        ("default obstacles", f"{o.min_obstacles}-{o.max_obstacles}"),
        ("default points", f"{o.num_points} (at most {o.max_target_points} on the target)"),
        ("default horizon", f"{o.horizon} steps"),
        ("camera", f"{o.image_size} x {o.image_size} px"),
        ("action bounds", f"+-{info.max_translation_m:g} m, +-{info.max_rotation_rad:.4f} rad"),
        ("image kinds", ", ".join(info.image_kinds)),
        ("capabilities", ", ".join(info.capabilities) or "none (a server before 0.3.0)"),
        (
            "control period",
            f"{info.control_period_s:g} s per step"
            if info.control_period_s > 0
            else "not reported (a server before 0.4.0)",
        ),
        ("joint ranges", joint_ranges(info)),
    ]
    rows += hand_rows(HandGeometry.from_proto(info.hand) if info.HasField("hand") else None)
    width = max(len(k) for k, _ in rows)
    print(f"HCG server at {args.address}")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")


def joint_ranges(info: pb.GetServerInfoResponse) -> str:
    """The 7 arm joints' ranges in rad, then the fingers' in m."""
    if len(info.joint_lower) != 9 or len(info.joint_upper) != 9:
        return "not reported (a server before 0.4.0)"
    pairs = [f"{lo:g}..{hi:g}" for lo, hi in zip(info.joint_lower, info.joint_upper, strict=True)]
    return f"arm {', '.join(pairs[:7])} rad; fingers {', '.join(pairs[7:])} m"


def expert_budget(info) -> str:
    """``info``'s line for the budget the expert plans with when a request names none."""
    planner = default_planner(info)
    if planner["planner"] == "iterations":
        return f"{planner['planning_iterations']} CHOMP iterations per plan (load-independent)"
    return f"{planner['time_budget_s']:g} s of wall clock per plan (a server before 0.4.0)"


def _m(v: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{x:g}" for x in v) + ") m"


def hand_rows(hand: HandGeometry | None) -> list[tuple[str, str]]:
    """``info``'s lines for the hand's geometry (hand frame `ee`); one saying it is missing for
    a server older than 0.2.0."""
    if hand is None:
        return [("hand", "not reported (hcg-server older than 0.2.0)")]
    return [
        ("hand TCP", f"{_m(hand.tcp_in_hand_m)} in the hand frame `ee`"),
        (
            "hand fingers",
            f"open to y = +-{hand.finger_open_m:g} m, z {hand.finger_root_z_m:g} m (root) to "
            f"{hand.finger_tip_z_m:g} m (tip), half extents {_m(hand.finger_half_extents_m)}",
        ),
        (
            "hand palm",
            f"half extents {_m(hand.palm_half_extents_m)}, centre z {hand.palm_centre_z_m:g} m",
        ),
        (
            "wrist camera",
            f"at {_m(hand.camera_in_hand_m)}, tilted {hand.camera_tilt_deg:g} deg about y",
        ),
    ]


def cmd_health(args: argparse.Namespace) -> None:
    """grpc.health.v1: prints the status; exits 1 unless SERVING (for probes and scripts)."""
    status = check(args.address, args.service, timeout_s=args.timeout)
    print(status)
    if status != "SERVING":
        sys.exit(1)


def cmd_render(args: argparse.Namespace) -> None:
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
