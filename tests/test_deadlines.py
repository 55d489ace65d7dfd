"""A server that stops answering (SIGSTOP) makes the client fail with an error naming its address,
within the call's deadline or the keepalive's, instead of waiting forever; after SIGCONT the
same command resumes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import grpc
import pytest

import hcg

# Each test restarts its own server (after SIGCONT); these bound how long a frozen one is seen.
KEEPALIVE_S = "2"


def frozen(server):
    """Stops the server process until the block ends."""

    class Frozen:
        def __enter__(self):
            os.kill(server.proc.pid, signal.SIGSTOP)
            # The signal is delivered asynchronously: wait until the process is stopped.
            stat = Path(f"/proc/{server.proc.pid}/stat")
            deadline = time.monotonic() + 30
            while stat.read_text().rsplit(")", 1)[1].split()[0] != "T":
                assert time.monotonic() < deadline, "SIGSTOP did not stop the server"
                time.sleep(0.01)
            return self

        def __exit__(self, *exc):
            os.kill(server.proc.pid, signal.SIGCONT)

    return Frozen()


def test_a_unary_call_to_a_frozen_server_fails_at_its_deadline(start_server):
    server = start_server()
    with hcg.Client(server.address, deadline_s=2, keepalive_s=120) as client:
        assert client.info().pools_open == 0
        with frozen(server):
            with pytest.raises(hcg.HcgError) as e:
                client.info()
        # The call's own 2 s deadline ended it (the keepalive would take 120 s).
        assert e.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert server.address in e.value.message and "within 2 s" in e.value.message
        # Thawed, the same client goes on.
        assert client.info().pools_open == 0


def test_collect_from_a_frozen_server_fails_clearly_and_a_rerun_resumes(start_server, tmp_path):
    server = start_server("--threads", "2")
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "hcg", "collect", server.address, "--out", str(out)]
    cmd += ["--scenes", "10", "--envs", "1", "--obstacles", "0", "--num-points", "256"]
    cmd += ["--chunk", "2"]
    env = {**os.environ, "HCG_KEEPALIVE_S": KEEPALIVE_S}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert server.wait_for_log("rollout started", timeout_s=60), server.log_text()
        with frozen(server):
            # Keepalive pings every 2 s, each answered within 2 s: the collect fails within
            # seconds (the bound is slack for a busy machine; without a keepalive the
            # rollout would wait forever and this times out).
            _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == 1, err
    assert "Rollout: UNAVAILABLE" in err and server.address in err, err
    assert "stopped answering" in err and "rerun" in err, err
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"{out}: 10 episodes" in done.stdout, done.stdout
