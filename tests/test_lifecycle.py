"""Several clients at once, clients that vanish mid-stream, idle pools, and shutdown."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading
import time

import grpc
import numpy as np
import pytest
from conftest import readline

import hcg


def wait_until(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def test_two_clients_step_at_once(server):
    results: dict[int, object] = {}

    def drive(k: int) -> None:
        try:
            env = hcg.make_vec(server.address, 2, seed=100 + k, max_obstacles=2)
            env.reset()
            steps = []
            for _ in range(5):
                _, _, _, _, info = env.step(np.zeros((2, 6), np.float32))
                steps.append(info["step"].tolist())
            env.close()
            results[k] = steps
        except Exception as e:  # surfaced by the assert below
            results[k] = e

    threads = [threading.Thread(target=drive, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    for k in range(2):
        assert results[k] == [[1, 1], [2, 2], [3, 3], [4, 4], [5, 5]], results[k]


def test_pools_of_different_clients_are_independent(server):
    a, b = hcg.Client(server.address), hcg.Client(server.address)
    try:
        pa = a.create_pool(1, seed=1, max_obstacles=1).pool_id
        pb_ = b.create_pool(1, seed=1, max_obstacles=1).pool_id
        a.reset(pa)
        b.reset(pb_)
        for _ in range(3):
            a.step(pa, np.full((1, 6), 0.01, np.float32))
        # b's env did not move while a stepped; a bad request from a leaves b alone too.
        assert b.step(pb_, np.zeros((1, 6), np.float32)).info["step"].tolist() == [1]
        with pytest.raises(hcg.HcgError) as e:
            a.step(pa, np.full((1, 6), np.nan, np.float32))
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
        assert "env 0" in e.value.message and "action[0]" in e.value.message, e.value.message
        assert b.step(pb_, np.zeros((1, 6), np.float32)).info["step"].tolist() == [2]
        # The refused step moved nothing: a's pool steps on from its third step.
        assert a.step(pa, np.zeros((1, 6), np.float32)).info["step"].tolist() == [4]
        a.close_pool(pa)
        b.close_pool(pb_)
    finally:
        a.close()
        b.close()


CLIENT_THAT_VANISHES = textwrap.dedent(
    """
    import os, sys, numpy as np, hcg
    client = hcg.Client(sys.argv[1])
    pool = client.create_pool(2, seed=5, max_obstacles=2).pool_id
    client.reset(pool)
    stream = client.stream()
    stream.step(pool, np.zeros((2, 6), np.float32))
    for _ in range(3):  # requests in flight when the process dies
        stream.send(pool, np.zeros((2, 6), np.float32))
    print(pool, flush=True)
    os._exit(0)  # no close, no goodbye: like a crashed training script
    """
)


def test_a_client_that_disconnects_mid_stream_frees_its_pool(start_server):
    server = start_server("--threads", "2")
    with hcg.Client(server.address) as watcher:
        out = subprocess.run(
            [sys.executable, "-c", CLIENT_THAT_VANISHES, server.address],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stderr
        pool = out.stdout.strip()
        assert wait_until(lambda: watcher.info().pools_open == 0), server.log_text()
        assert server.wait_for_log("client disconnected"), server.log_text()
        try:
            watcher.reset(pool)
            raise AssertionError("the vanished client's pool is still open")
        except hcg.HcgError as e:
            assert e.code.name == "NOT_FOUND"
        # The server serves on.
        env = hcg.make_vec(server.address, 1, seed=0, max_obstacles=1)
        env.reset()
        env.step(np.zeros((1, 6), np.float32))
        env.close()
    assert server.alive()


def test_a_killed_client_frees_its_pool(start_server):
    server = start_server()
    script = textwrap.dedent(
        """
        import sys, time, hcg
        client = hcg.Client(sys.argv[1])
        client.create_pool(1, max_obstacles=1)
        print("ready", flush=True)
        time.sleep(600)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, server.address], stdout=subprocess.PIPE, text=True
    )
    try:
        assert readline(proc.stdout).strip() == "ready"
        with hcg.Client(server.address) as watcher:
            assert watcher.info().pools_open == 1
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
            assert wait_until(lambda: watcher.info().pools_open == 0), server.log_text()
    finally:
        proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()


def test_idle_pools_are_closed(start_server):
    server = start_server("--idle-timeout-s", "1")
    with hcg.Client(server.address) as client:
        pool = client.create_pool(1, max_obstacles=1).pool_id
        client.reset(pool)
        assert wait_until(lambda: client.info().pools_open == 0, timeout_s=6)
        try:
            client.step(pool, np.zeros((1, 6), np.float32))
            raise AssertionError("an idle pool was kept")
        except hcg.HcgError as e:
            assert e.code.name == "NOT_FOUND" and pool in e.message
    assert server.wait_for_log("idle timeout"), server.log_text()


def test_sigterm_shuts_down_gracefully_with_a_stream_open(start_server):
    server = start_server("--grace-s", "2")
    client = hcg.Client(server.address)
    pool = client.create_pool(1, max_obstacles=1).pool_id
    client.reset(pool)
    stream = client.stream()
    stream.step(pool, np.zeros((1, 6), np.float32))
    # The open stream does not hold the server past --grace-s: it says so and stops anyway
    # (stop's own bound only catches a hang).
    assert server.stop(timeout_s=15) == 0
    log = server.log_text()
    assert "SIGTERM" in log and "stopped" in log, log
    assert "streams still open after the grace period; stopping anyway grace_s=2.0" in log, log
    client.close()


def test_sigint_stops_an_idle_server(start_server):
    server = start_server()
    server.proc.send_signal(signal.SIGINT)
    assert server.proc.wait(timeout=10) == 0
