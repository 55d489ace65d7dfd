"""``python -m hcg node start|run|stop|status``: one cluster node of HCG's kind.

A node is one ``hcg-server serve`` on this machine's loopback (never exposed) plus one Ray node
(``ray start --block``) that offers ``--slots`` units of the custom resource ``hcg_slot`` and
carries the server's port as the node label ``hcg-port``. Actors that need envs ask for one
``hcg_slot`` and connect to ``127.0.0.1:<hcg-port>`` of the node they landed on.

The supervisor (``node run``, in the foreground; ``node start`` runs it detached and returns
once the node is up) starts the server, waits until it answers ``grpc.health.v1`` SERVING,
joins Ray, then watches both: a server that exits or stops answering is restarted on the same
port (actors on the node wait for it to be healthy again); if the Ray node exits, the server is
stopped and the supervisor exits with status 1. SIGTERM or SIGINT (``node stop``) stops Ray
first, then the server. Its state is in ``DIR/node.json``, the logs in ``DIR/server.log``,
``DIR/ray.log`` and ``DIR/node.log``.

Everything here runs the ``ray`` command line; nothing imports ray."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from hcg import launcher
from hcg.client.health import check, wait_until_serving

SLOT = "hcg_slot"
PORT_LABEL = "hcg-port"
DEFAULT_DIR = "/tmp/hcg-node"
# A server that fails this many health checks in a row (one per WATCH_S) is restarted.
UNHEALTHY_CHECKS, WATCH_S = 3, 0.5


def ray_command() -> list[str]:
    """The ``ray`` command line of this Python (the venv's), else the one on PATH."""
    beside = Path(sys.executable).parent / "ray"
    if beside.is_file():
        return [str(beside)]
    found = shutil.which("ray")
    if found is None:
        raise SystemExit("the `ray` command is missing: install the ray extra (client-py[ray])")
    return [found]


def stop_process(proc: subprocess.Popen, grace_s: float) -> None:
    """SIGTERM, wait ``grace_s``, then SIGKILL the process's whole session (its children)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # started with start_new_session: pgid = pid
    except (ProcessLookupError, PermissionError):
        pass
    proc.wait()


class Node:
    """The supervisor of one node: its server and its Ray node (see the module doc)."""

    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.dir = Path(args.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        try:
            self.binary = launcher.find_binary(args.server_bin)
        except launcher.ServerError as e:
            raise SystemExit(f"{e} (the node's --server-bin)") from None
        self.port = args.server_port
        self.server: subprocess.Popen | None = None
        self.ray: subprocess.Popen | None = None
        self.restarts = 0
        self.stopping = False
        self.state: dict = {"pid": os.getpid(), "dir": str(self.dir), "status": "starting"}

    def write_state(self, **changes) -> None:
        self.state.update(changes)
        tmp = self.dir / "node.json.tmp"
        tmp.write_text(json.dumps(self.state, indent=2) + "\n")
        os.replace(tmp, self.dir / "node.json")

    def log(self, text: str) -> None:
        print(f"[hcg node {time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def start_server(self) -> None:
        flags = []
        if self.args.server_threads is not None:
            flags += ["--threads", str(self.args.server_threads)]
        flags += self.args.server_arg
        # Waits (at most --wait-s) for "listening on ADDR"; its log goes to DIR/server.log.
        launched = launcher.Server(
            *flags,
            binary=self.binary,
            address=self.address,
            wait_s=self.args.wait_s,
            log_path=self.dir / "server.log",
            new_session=True,
        )
        self.server = launched.proc
        self.port = launched.port  # port 0 asked: the one it bound
        waited = wait_until_serving(
            self.address, self.args.wait_s, still_starting=lambda: self.server.poll() is None
        )
        self.log(f"server {self.address} (pid {self.server.pid}) SERVING after {waited:.2f} s")
        self.write_state(server_address=self.address, server_pid=self.server.pid)

    def start_ray(self) -> None:
        cmd = ray_command() + ["start", "--block", "--disable-usage-stats"]
        if self.args.head:
            cmd += ["--head", "--port", str(self.args.ray_port), "--include-dashboard", "false"]
        else:
            cmd += ["--address", self.args.address]
        cmd += ["--resources", json.dumps({SLOT: self.args.slots})]
        cmd += ["--labels", f"{PORT_LABEL}={self.port}"]
        if self.args.num_cpus is not None:
            cmd += ["--num-cpus", str(self.args.num_cpus)]
        if self.args.temp_dir:
            cmd += ["--temp-dir", self.args.temp_dir]
        cmd += self.args.ray_arg
        log_path = self.dir / "ray.log"
        offset = log_path.stat().st_size if log_path.exists() else 0
        with open(log_path, "a") as log:
            self.ray = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )
        deadline = time.monotonic() + self.args.wait_s
        while True:
            with open(log_path) as f:
                f.seek(offset)
                text = f.read()
            if "Ray runtime started" in text:
                break
            if self.ray.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ray start failed (see {log_path}):\n{text[-2000:]}")
            time.sleep(0.2)
        joined = self.args.address
        if self.args.head:
            joined = head_address(text) or f"127.0.0.1:{self.args.ray_port}"
        self.log(f"Ray node up (pid {self.ray.pid}) in {joined}, {SLOT}={self.args.slots}")
        self.write_state(ray_pid=self.ray.pid, ray_address=joined, head=self.args.head)

    def restart_server(self, why: str) -> None:
        self.log(f"server {why}: restarting it on {self.address}")
        if self.server is not None:
            stop_process(self.server, grace_s=2.0)
        self.restarts += 1
        self.write_state(server_restarts=self.restarts, status="restarting server")
        self.start_server()
        self.write_state(status="running")

    def run(self) -> int:
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        try:
            self.start_server()
            if not self.stopping:
                self.start_ray()
            self.write_state(status="running", server_restarts=0)
            failed = 0
            while not self.stopping:
                time.sleep(WATCH_S)
                if self.stopping:
                    break
                if self.ray.poll() is not None:
                    self.log(f"the Ray node exited ({self.ray.returncode}); stopping the server")
                    self.write_state(status="ray exited")
                    return 1
                if self.server.poll() is not None:
                    self.restart_server(f"exited ({self.server.returncode})")
                    failed = 0
                    continue
                failed = 0 if check(self.address, timeout_s=1.0) == "SERVING" else failed + 1
                if failed >= UNHEALTHY_CHECKS:
                    self.restart_server(f"failed {failed} health checks")
                    failed = 0
            return 0
        except Exception as e:
            self.log(f"error: {e}")
            self.write_state(status=f"failed: {e}")
            return 1
        finally:
            self.shutdown()

    def _on_signal(self, signum, frame) -> None:
        self.stopping = True

    def shutdown(self) -> None:
        # Ray first, so that no actor starts work on a server about to go.
        if self.ray is not None:
            stop_process(self.ray, grace_s=30.0)
        if self.server is not None:
            stop_process(self.server, grace_s=10.0)
        status = "stopped" if self.state.get("status") == "running" else self.state["status"]
        self.write_state(status=status, stopped=True)
        self.log("stopped")


def head_address(ray_log: str) -> str | None:
    """The address other nodes join, from ``ray start --head``'s own advice."""
    marker = "ray start --address='"
    at = ray_log.find(marker)
    if at < 0:
        return None
    rest = ray_log[at + len(marker) :]
    return rest[: rest.find("'")]


def read_state(directory: str | Path) -> dict | None:
    path = Path(directory) / "node.json"
    return json.loads(path.read_text()) if path.exists() else None


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stopped(directory: str | Path, pid: int) -> bool:
    """The supervisor is gone, or has finished stopping (it may linger as a zombie of a parent
    that does not reap it)."""
    state = read_state(directory) or {}
    return not alive(pid) or bool(state.get("stopped"))


# -- the commands (their flags: hcg/cli/nodes.py) --------------------------------------------


def node_flags(args: argparse.Namespace) -> list[str]:
    """The flags of ``node start`` again, for the ``node run`` it detaches."""
    flags = ["--head"] if args.head else ["--address", args.address]
    for name in ("dir", "slots", "server_port", "server_bin", "server_threads", "ray_port"):
        value = getattr(args, name)
        if value is not None:
            flags += ["--" + name.replace("_", "-"), str(value)]
    for name in ("num_cpus", "temp_dir", "wait_s"):
        value = getattr(args, name)
        if value is not None:
            flags += ["--" + name.replace("_", "-"), str(value)]
    flags += [f"--server-arg={a}" for a in args.server_arg]
    flags += [f"--ray-arg={a}" for a in args.ray_arg]
    return flags


def cmd_run(args: argparse.Namespace) -> None:
    sys.exit(Node(args).run())


def cmd_start(args: argparse.Namespace) -> None:
    directory = Path(args.dir)
    old = read_state(directory)
    if old and not stopped(directory, old["pid"]):
        raise ValueError(f"a node already runs from {directory} (pid {old['pid']})")
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "node.json").unlink(missing_ok=True)
    with open(directory / "node.log", "a") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "hcg", "node", "run", *node_flags(args)],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    deadline = time.monotonic() + 2 * args.wait_s + 10
    while time.monotonic() < deadline:
        state = read_state(directory)
        if state and state.get("status") == "running":
            joined = state["ray_address"]
            print(
                f"node up: hcg-server {state['server_address']} (pid {state['server_pid']}), "
                f"Ray node (pid {state['ray_pid']}) in {joined} with {SLOT}={args.slots}; "
                f"supervisor pid {proc.pid}"
            )
            if args.head:
                print(f"join others with: python -m hcg node start --address {joined}")
            print(f"stop with: python -m hcg node stop --dir {directory}")
            return
        if proc.poll() is not None:
            tail = (directory / "node.log").read_text()[-3000:]
            raise ValueError(f"the node did not start:\n{tail}")
        time.sleep(0.2)
    stop_process(proc, 5.0)
    raise ValueError(f"the node was not up after {deadline:.0f} s; see {directory}/node.log")


def cmd_stop(args: argparse.Namespace) -> None:
    state = read_state(args.dir)
    if not state or not alive(state["pid"]):
        print(f"no node runs from {args.dir}")
        return
    os.kill(state["pid"], signal.SIGTERM)
    deadline = time.monotonic() + args.timeout
    while not stopped(args.dir, state["pid"]) and time.monotonic() < deadline:
        time.sleep(0.2)
    if not stopped(args.dir, state["pid"]):
        raise ValueError(f"the node (pid {state['pid']}) did not stop in {args.timeout:g} s")
    print(f"node of {args.dir} stopped")


def cmd_status(args: argparse.Namespace) -> None:
    state = read_state(args.dir)
    if not state:
        print(f"no node state in {args.dir}")
        return
    state["supervisor_alive"] = alive(state["pid"])
    print(json.dumps(state, indent=2))
