"""End-to-end fixtures: start the real `hcg-server serve` on a free port, drive it from Python.

The binary is `$HCG_SERVER_BIN`, else the checkout's `target/release/hcg-server` (built by
scripts/test.sh)."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BINARY = Path(os.environ.get("HCG_SERVER_BIN", ROOT / "target" / "release" / "hcg-server"))


class Server:
    """A running server process; `address` is where it listens."""

    def __init__(self, *flags: str):
        if not BINARY.is_file():
            pytest.fail(f"{BINARY} not found: build it with `cargo build --release -p hcg-server`")
        self.proc = subprocess.Popen(
            [str(BINARY), "serve", "--address", "127.0.0.1:0", *flags],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.log: list[str] = []
        line = self.proc.stdout.readline()
        if not line.startswith("listening on "):
            self.proc.kill()
            err = self.proc.stderr.read()
            pytest.fail(f"server did not start: {line!r}\n{err}")
        self.address = line.split()[-1]
        # Keep draining stderr so the server never blocks on a full pipe.
        self._drain = threading.Thread(target=self._read_log, daemon=True)
        self._drain.start()

    def _read_log(self) -> None:
        for line in self.proc.stderr:
            self.log.append(line)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGTERM, then wait for the graceful exit; returns the exit code."""
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        self._drain.join(timeout=5)  # the last log lines
        return code

    def log_text(self) -> str:
        return "".join(self.log)

    def wait_for_log(self, text: str, timeout_s: float = 10.0) -> bool:
        """Waits until the server has logged `text` (the log is read by another thread)."""
        deadline = time.monotonic() + timeout_s
        while text not in self.log_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        return text in self.log_text()


@pytest.fixture(scope="session")
def server():
    """One server shared by the tests that need no special flags."""
    s = Server("--threads", "2")
    yield s
    assert s.alive(), "the shared server died during the tests:\n" + s.log_text()
    assert s.stop() == 0, s.log_text()


@pytest.fixture
def start_server():
    """Starts servers with given flags; stops them after the test."""
    started: list[Server] = []

    def start(*flags: str) -> Server:
        s = Server(*flags)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()


@pytest.fixture
def client(server):
    import hcg

    c = hcg.Client(server.address)
    yield c
    c.close()
