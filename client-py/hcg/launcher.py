"""Starts ``hcg-server serve``, waits for the address it listens on, stops it and reports how it
exited: the one place that does so for the tests, the benchmarks, ``scripts/run.sh`` and the
Ray node (``hcg.distributed.node``).

    with Server("--threads", "2") as server:   # the checkout's or $HCG_SERVER_BIN's binary
        client = hcg.Client(server.address)
        ...
    # leaving the block: SIGTERM, and ServerError unless it exited 0

Nothing here blocks without a bound: the ``listening on ADDR`` line is awaited for
``wait_s``, the exit for ``timeout_s``. The server's stderr (its log) is drained by a thread
into ``log`` (or written to ``log_path``), so the server never blocks on a full pipe.

``python -m hcg.launcher [--binary B] [--server-arg FLAG]... -- COMMAND...`` runs COMMAND
beside a server, with ``{address}`` in its arguments replaced by the server's address (also in
``$HCG_SERVER_ADDRESS``), then stops the server; it exits with COMMAND's status, or 1 if the
command passed and the server did not exit 0. With ``--restarts N`` a server that dies while
COMMAND runs is started again on the same address (the port the first start bound), at most N
times (``Supervisor``), and COMMAND gets ``HCG_RECONNECT_S=120`` unless set, so its clients wait
for the restarted server (``hcg.Client``'s ``reconnect_s``).

No torch, no ray: the standard library only."""

from __future__ import annotations

import argparse
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

LISTENING = "listening on "
# HCG_RECONNECT_S for a command beside a server with restarts, unless set: seconds its clients
# wait for the server to answer again.
RECONNECT_S = 120
# Where `cargo build --release -p hcg-server` puts it in this checkout.
CHECKOUT_BINARY = Path(__file__).resolve().parents[2] / "target" / "release" / "hcg-server"


class ServerError(RuntimeError):
    """The server did not start, did not stop in time, or exited with an unexpected status."""


def find_binary(explicit: str | os.PathLike | None = None) -> str:
    """``explicit``, else ``$HCG_SERVER_BIN``, else ``hcg-server`` on PATH, else this checkout's
    ``target/release/hcg-server``."""
    candidates = [explicit, os.environ.get("HCG_SERVER_BIN"), shutil.which("hcg-server")]
    candidates.append(CHECKOUT_BINARY)
    for c in candidates:
        if c and Path(c).is_file():
            return str(c)
    raise ServerError("hcg-server not found: pass its path or set HCG_SERVER_BIN")


class Server:
    """One ``hcg-server serve`` process. ``flags`` go after ``serve --address ADDRESS``.

    ``address``: what to bind (port 0: any free one; ``self.address`` is then the one bound).
    ``log_path``: append the server's log to this file instead of keeping it in memory.
    ``new_session``: start it in a session of its own (its pid is its process group).
    ``env``: its environment (default: this process's).
    Raises ServerError if it has not printed its address within ``wait_s``."""

    def __init__(
        self,
        *flags: str,
        binary: str | os.PathLike | None = None,
        address: str = "127.0.0.1:0",
        wait_s: float = 60.0,
        log_path: str | os.PathLike | None = None,
        new_session: bool = False,
        env: dict[str, str] | None = None,
    ):
        self.binary = find_binary(binary)
        self.log: list[str] = []
        self.log_path = Path(log_path) if log_path is not None else None
        self._log_offset = 0
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log_offset = self.log_path.stat().st_size if self.log_path.exists() else 0
            stderr = open(self.log_path, "a")
        else:
            stderr = subprocess.PIPE
        try:
            self.proc = subprocess.Popen(
                [self.binary, "serve", "--address", address, *flags],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=stderr,
                text=True,
                env=env,
                start_new_session=new_session,
            )
        finally:
            if stderr is not subprocess.PIPE:
                stderr.close()
        self.returncode: int | None = None
        lines: queue.Queue[str] = queue.Queue()
        self._threads = [threading.Thread(target=self._read_stdout, args=(lines,), daemon=True)]
        if self.proc.stderr is not None:
            self._threads.append(threading.Thread(target=self._read_log, daemon=True))
        for t in self._threads:
            t.start()
        try:
            line = lines.get(timeout=wait_s)  # "" once stdout closes: it exited
        except queue.Empty:
            line = None
        if not line or not line.startswith(LISTENING):
            self.proc.kill()
            self._reap(timeout_s=10)
            said = f"printed {line!r}" if line is not None else f"printed nothing in {wait_s:g} s"
            raise ServerError(
                f"hcg-server did not start ({said}, exit {self.proc.returncode}):\n"
                + self.log_text()[-4000:]
            )
        self.address = line[len(LISTENING) :].strip()

    def _read_stdout(self, lines: queue.Queue) -> None:
        for line in self.proc.stdout:
            lines.put(line)
        lines.put("")

    def _read_log(self) -> None:
        for line in self.proc.stderr:
            self.log.append(line)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def port(self) -> int:
        return int(self.address.rsplit(":", 1)[1])

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_text(self) -> str:
        """What the server has logged so far."""
        if self.log_path is None:
            return "".join(self.log)
        with open(self.log_path) as f:
            f.seek(self._log_offset)
            return f.read()

    def wait_for_log(self, text: str, timeout_s: float = 10.0) -> bool:
        """Whether the server logs ``text`` within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while text not in self.log_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        return text in self.log_text()

    def _reap(self, timeout_s: float) -> int:
        self.returncode = self.proc.wait(timeout=timeout_s)
        for t in self._threads:
            t.join(timeout=5)  # the last log lines
        if not any(t.is_alive() for t in self._threads):
            # Closed here, not left to the garbage collector's ResourceWarning.
            for pipe in (self.proc.stdout, self.proc.stderr):
                if pipe is not None:
                    pipe.close()
        return self.returncode

    def stop(self, timeout_s: float = 20.0, expect: int | None = None) -> int:
        """SIGTERM, then waits ``timeout_s`` for the graceful exit; returns the exit status
        (negative: the signal that ended it). A second call returns the same status. Past
        ``timeout_s`` it is killed and ServerError raised; with ``expect``, ServerError also
        when the status differs."""
        if self.returncode is None:
            if self.alive():
                self.proc.send_signal(signal.SIGTERM)
            try:
                self._reap(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self._reap(timeout_s=10)
                raise ServerError(
                    f"hcg-server {self.address} did not stop within {timeout_s:g} s of SIGTERM:\n"
                    + self.log_text()[-4000:]
                ) from None
        if expect is not None and self.returncode != expect:
            raise ServerError(
                f"hcg-server {self.address} exited {self.returncode}, not {expect}:\n"
                + self.log_text()[-4000:]
            )
        return self.returncode

    def __enter__(self) -> Server:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        # An error inside the block wins over a bad exit status.
        self.stop(expect=0 if kind is None else None)


class Supervisor:
    """A ``Server`` that is started again on the same address whenever it exits, at most
    ``restarts`` times, until ``stop()``. The first start may bind port 0; the restarts bind the
    port it got, so clients keep their address. ``server`` is the one running now, ``exits``
    the statuses of those that died, ``restarted`` how many restarts were made. Each restart
    waits up to ``wait_s`` (retrying while the port is still taken) and is reported on stderr
    (``announce``). Arguments as ``Server``'s."""

    def __init__(
        self,
        *flags: str,
        restarts: int,
        announce=None,
        **options,
    ):
        if restarts < 0:
            raise ValueError(f"restarts must be >= 0, got {restarts}")
        self.restarts = restarts
        self.restarted = 0
        self.exits: list[int] = []
        self._announce = announce or (lambda text: print(f"[hcg.launcher] {text}", file=sys.stderr))
        self._flags, self._options = flags, options
        self.server = Server(*flags, **options)
        self.servers = [self.server]
        self.address = self.server.address
        self._options["address"] = self.address  # the same port from now on
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._watcher = threading.Thread(target=self._watch, name="hcg-supervisor", daemon=True)
        self._watcher.start()

    @property
    def pid(self) -> int:
        return self.server.pid

    def log_text(self) -> str:
        """What the servers have logged so far, the first start's first (one file with
        ``log_path``: each start appends to it)."""
        if self.server.log_path is not None:
            return self.servers[0].log_text()
        return "".join(s.log_text() for s in self.servers)

    def _watch(self) -> None:
        while not self._stopping.is_set():
            try:
                code = self.server.proc.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                continue
            with self._lock:
                if self._stopping.is_set():
                    return
                self.server._reap(timeout_s=10)
                self.exits.append(code)
                if self.restarted >= self.restarts:
                    self._announce(
                        f"hcg-server {self.address} exited {code}; not restarted "
                        f"({self.restarted} of {self.restarts} restarts made)"
                    )
                    return
                try:
                    self.server = self._start_again()
                except ServerError as e:
                    self._announce(f"hcg-server {self.address} exited {code}; restart failed: {e}")
                    return
                self.servers.append(self.server)
                self.restarted += 1
                self._announce(
                    f"hcg-server {self.address} exited {code}; restarted on the same address "
                    f"(pid {self.server.pid}, restart {self.restarted} of {self.restarts})"
                )

    def _start_again(self) -> Server:
        """A new server on the address, retried while its port is still held (up to
        ``wait_s``)."""
        deadline = time.monotonic() + self._options.get("wait_s", 60.0)
        while True:
            try:
                return Server(*self._flags, **self._options)
            except ServerError:
                if time.monotonic() > deadline or self._stopping.is_set():
                    raise
                time.sleep(0.5)

    def stop(self, timeout_s: float = 20.0, expect: int | None = None) -> int:
        """Stops watching, then stops the server running now (``Server.stop``)."""
        self._stopping.set()
        with self._lock:
            code = self.server.stop(timeout_s=timeout_s, expect=expect)
        self._watcher.join(timeout=5)
        return code

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        self.stop(expect=0 if kind is None else None)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m hcg.launcher",
        description="Run a command beside an hcg-server on a free loopback port: {address} in "
        "its arguments (and $HCG_SERVER_ADDRESS) is the server's address.",
    )
    p.add_argument("--binary", help="hcg-server (default: $HCG_SERVER_BIN, PATH, the checkout's)")
    p.add_argument("--address", default="127.0.0.1:0", help="what the server binds")
    p.add_argument("--server-arg", action="append", default=[], help="a flag for `serve`")
    p.add_argument("--log", help="append the server's log to this file")
    p.add_argument("--wait-s", type=float, default=60.0, help="start-up timeout")
    p.add_argument("--stop-s", type=float, default=60.0, help="how long its exit may take")
    p.add_argument(
        "--restarts",
        type=int,
        default=0,
        metavar="N",
        help="start a server that dies again on the same address, at most N times (default 0)",
    )
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND ARG...")
    args = p.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        p.error("no command given")
    if args.restarts < 0:
        p.error("--restarts must be >= 0")
    try:
        server = Supervisor(
            *args.server_arg,
            restarts=args.restarts,
            binary=args.binary,
            address=args.address,
            wait_s=args.wait_s,
            log_path=args.log,
        )
    except ServerError as e:
        print(f"[hcg.launcher] {e}", file=sys.stderr)
        return 1
    print(f"[hcg.launcher] hcg-server {server.address} (pid {server.pid})", file=sys.stderr)
    env = {**os.environ, "HCG_SERVER_ADDRESS": server.address}
    if args.restarts:
        # The command's clients wait for a restarted server rather than fail at once.
        env.setdefault("HCG_RECONNECT_S", str(RECONNECT_S))
    child = subprocess.Popen([a.replace("{address}", server.address) for a in command], env=env)
    # SIGTERM to us goes on to the command; Ctrl-C reaches it already (same process group).
    signal.signal(signal.SIGTERM, lambda *_: child.send_signal(signal.SIGTERM))
    while True:
        try:
            code = child.wait()
            break
        except KeyboardInterrupt:
            continue  # the command got the SIGINT too: wait for it to finish
    try:
        stopped = server.stop(timeout_s=args.stop_s)
    except ServerError as e:
        print(f"[hcg.launcher] {e}", file=sys.stderr)
        return code or 1
    if stopped != 0:
        tail = server.log_text()[-4000:]
        print(f"[hcg.launcher] hcg-server exited {stopped}:\n{tail}", file=sys.stderr)
        return code or 1
    return code


if __name__ == "__main__":
    sys.exit(main())
