"""End-to-end fixtures: start the real `hcg-server serve` on a free port (through
`hcg.launcher`), drive it from Python, and check how it exits.

The binary is `$HCG_SERVER_BIN`, else the checkout's `target/release/hcg-server` (built by
scripts/test.sh). Under CI (`$CI` set non-empty) a skipped test fails the run; see
tests/README.md."""

from __future__ import annotations

import os
import queue
import threading
from pathlib import Path

import pytest

from hcg import launcher

ROOT = Path(__file__).resolve().parents[1]
BINARY = Path(os.environ.get("HCG_SERVER_BIN", launcher.CHECKOUT_BINARY))
UNDER_CI = bool(os.environ.get("CI"))


class Server(launcher.Server):
    """A running server on a free port of this checkout's binary; `address` is where it
    listens. `expected_exit` is the exit status the fixtures assert when they stop it."""

    expected_exit = 0

    def __init__(self, *flags: str, **options):
        if not BINARY.is_file():
            pytest.fail(f"{BINARY} not found: build it with `cargo build --release -p hcg-server`")
        try:
            super().__init__(*flags, binary=BINARY, **options)
        except launcher.ServerError as e:
            pytest.fail(str(e))


@pytest.fixture(scope="session")
def server():
    """One server shared by the tests that need no special flags."""
    s = Server("--threads", "2")
    yield s
    assert s.alive(), "the shared server died during the tests:\n" + s.log_text()
    assert s.stop() == 0, s.log_text()


@pytest.fixture
def start_server():
    """Starts servers with given flags; stops them after the test and fails it unless each
    exited with its `expected_exit` (0 unless the test says otherwise)."""
    started: list[Server] = []

    def start(*flags: str, **options) -> Server:
        s = Server(*flags, **options)
        started.append(s)
        return s

    yield start
    problems = []
    for s in started:
        try:
            code = s.stop()
        except launcher.ServerError as e:
            problems.append(str(e))
            continue
        if code != s.expected_exit:
            problems.append(f"{s.address} exited {code}, not {s.expected_exit}:\n{s.log_text()}")
    assert not problems, "\n\n".join(problems)


def readline(stream, timeout_s: float = 60.0) -> str:
    """One line of a subprocess's pipe, failing the test if none comes within `timeout_s`
    (a plain `readline()` would block forever on a child that hangs)."""
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: lines.put(stream.readline()), daemon=True).start()
    try:
        return lines.get(timeout=timeout_s)
    except queue.Empty:
        pytest.fail(f"no line within {timeout_s:g} s")


@pytest.fixture
def client(server):
    import hcg

    c = hcg.Client(server.address)
    yield c
    c.close()


# -- under CI a skip is a failure -------------------------------------------------------------


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under CI, a skipped test (a skip mark, a `pytest.skip` or `importorskip` in a test or
    fixture) is reported as failed, with the skip's reason: a suite must not go green by not
    testing. `xfail` is left alone."""
    outcome = yield
    report = outcome.get_result()
    if UNDER_CI and report.skipped and not hasattr(report, "wasxfail"):
        fail_the_skip(report)


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    """Under CI, a module skipped at collection (a module-level `importorskip`) fails too."""
    outcome = yield
    report = outcome.get_result()
    if UNDER_CI and report.skipped:
        fail_the_skip(report)


def fail_the_skip(report) -> None:
    # A skip's longrepr is (file, line, "Skipped: reason").
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
    report.outcome = "failed"
    report.longrepr = f"skipped under CI (CI={os.environ['CI']!r}), which fails: {reason}"
