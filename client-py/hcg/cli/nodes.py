"""``node start|run|stop|status``: a cluster node, its hcg-server and its Ray node
(``hcg.distributed.node``, which runs the ``ray`` command line and imports no ray)."""

from __future__ import annotations

from hcg.distributed.node import (
    DEFAULT_DIR,
    SLOT,
    cmd_run,
    cmd_start,
    cmd_status,
    cmd_stop,
)


def add_commands(sub) -> None:
    p = sub.add_parser("node", help="a cluster node: hcg-server on loopback + a Ray node")
    action = p.add_subparsers(dest="action", required=True)
    for name, helptext in (
        ("start", "start a node in the background; returns once it is up"),
        ("run", "run a node in the foreground (containers, process managers)"),
    ):
        q = action.add_parser(name, help=helptext)
        where = q.add_mutually_exclusive_group(required=True)
        where.add_argument("--head", action="store_true", help="start a new cluster (head)")
        where.add_argument("--address", help="join the cluster whose head is at HOST:PORT")
        q.add_argument("--dir", default=DEFAULT_DIR, help=f"state and logs (default {DEFAULT_DIR})")
        q.add_argument("--slots", type=int, default=1, help=f"{SLOT} units: actors on this node")
        q.add_argument("--server-port", type=int, default=50051, help="0: any free port")
        q.add_argument("--server-bin", help="hcg-server binary (default: HCG_SERVER_BIN, PATH)")
        q.add_argument("--server-threads", type=int, help="the server's simulation threads")
        q.add_argument("--server-arg", action="append", default=[], help="more server flags")
        q.add_argument("--ray-port", type=int, default=6379, help="the head's GCS port")
        q.add_argument("--num-cpus", type=int, help="CPUs this Ray node offers")
        q.add_argument("--temp-dir", help="Ray's temp dir (several nodes on one machine)")
        q.add_argument("--ray-arg", action="append", default=[], help="more `ray start` flags")
        q.add_argument("--wait-s", type=float, default=60.0, help="start-up timeout")
        q.set_defaults(func=cmd_start if name == "start" else cmd_run)
    q = action.add_parser("stop", help="stop the node of --dir (Ray first, then the server)")
    q.add_argument("--dir", default=DEFAULT_DIR)
    q.add_argument("--timeout", type=float, default=60.0)
    q.set_defaults(func=cmd_stop)
    q = action.add_parser("status", help="print the node's state (DIR/node.json)")
    q.add_argument("--dir", default=DEFAULT_DIR)
    q.set_defaults(func=cmd_status)
