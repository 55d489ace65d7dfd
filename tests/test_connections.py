"""Connections: silent sockets are closed and cannot lock out a client, running out of file
descriptors makes the accept loop wait instead of spin, idle connections are closed, and a
server off loopback is an explicit choice, with a token and TLS."""

from __future__ import annotations

import resource
import select
import socket
import subprocess
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from conftest import BINARY

import hcg

TOKEN = "4f0c1e0e2b6a4c9d8e7f6a5b4c3d2e1f"


@pytest.fixture
def open_files():
    """`open_files(n)` lets this process open `n` files: raises its soft limit (up to the hard
    limit, which an unprivileged process may do) and restores it after the test. Skips the
    test only if the hard limit is below `n` (a failure under CI). The server raises its own
    soft limit to its hard limit at start (service/accept.rs)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)

    def allow(n: int) -> None:
        if hard != resource.RLIM_INFINITY and hard < n:
            pytest.skip(f"the open-file hard limit ({hard}) is below the {n} this test opens")
        if soft != resource.RLIM_INFINITY and soft < n:
            resource.setrlimit(resource.RLIMIT_NOFILE, (n, hard))

    yield allow
    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


def silent_sockets(address: str, n: int) -> list[socket.socket]:
    host, port = address.rsplit(":", 1)
    socks = []
    for _ in range(n):
        s = socket.create_connection((host, int(port)), timeout=5)
        socks.append(s)
    return socks


def closed_by_peer(s: socket.socket) -> bool:
    """Whether the server closed `s`, reading what it sent before (its HTTP/2 settings)."""
    poller = select.poll()  # select() cannot watch descriptors past 1023
    poller.register(s, select.POLLIN)
    while poller.poll(0):
        try:
            if not s.recv(65536):
                return True
        except ConnectionResetError:
            return True
    return False


def wait_until(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.1)
    return predicate()


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / 100  # utime + stime, in clock ticks


def test_1100_silent_sockets_do_not_lock_out_a_client(start_server, open_files):
    open_files(1400)  # 1100 sockets, the clients' and pytest's own
    # A handshake deadline far beyond the client's own: the client can only get in because
    # past the 512-connection cap the oldest silent connection makes room for each new one.
    server = start_server("--handshake-timeout-s", "30")
    socks = silent_sockets(server.address, 1100)
    try:
        with hcg.Client(server.address, timeout_s=15) as client:
            client.info()
            pool = client.create_pool(1, max_obstacles=0, image_size=64).pool_id
            client.reset(pool)
            client.step(pool, np.zeros((1, 6), np.float32))
            client.close_pool(pool)
        assert server.wait_for_log("connection limit reached"), server.log_text()
        # The evicted ones are closed at once (at least those past the cap), every silent
        # socket by its handshake deadline (plus slack for a loaded machine).
        assert wait_until(lambda: sum(map(closed_by_peer, socks)) >= 1100 - 512, 20)
        assert wait_until(lambda: all(closed_by_peer(s) for s in socks), 30 + 60)
    finally:
        for s in socks:
            s.close()
    assert server.alive()


def test_out_of_descriptors_the_accept_loop_waits_instead_of_spinning(start_server, open_files):
    open_files(600)  # 300 sockets and the rest
    server = start_server("--handshake-timeout-s", "3", "--max-connections", "1000")
    pid = server.proc.pid
    # Let the server have 200 descriptors, so 300 silent sockets run it out.
    resource.prlimit(pid, resource.RLIMIT_NOFILE, (200, 200))
    socks = silent_sockets(server.address, 300)
    try:
        assert server.wait_for_log("cannot accept connections"), server.log_text()
        before = cpu_s(pid)
        time.sleep(2)
        assert cpu_s(pid) - before < 0.5, "the accept loop spins"
        # Once the silent sockets time out, descriptors are free again and a client gets in.
        with hcg.Client(server.address, timeout_s=30) as client:
            assert client.info().pools_open == 0
    finally:
        for s in socks:
            s.close()


def test_idle_connections_are_closed_unless_they_hold_a_pool(start_server):
    server = start_server("--connection-idle-s", "1")
    with hcg.Client(server.address) as idle, hcg.Client(server.address) as busy:
        pool = busy.create_pool(1, max_obstacles=0, image_size=64).pool_id
        busy.reset(pool)
        idle.info()
        assert server.wait_for_log("closing an idle connection", timeout_s=10)
        time.sleep(1.5)
        # The idle client reconnects on its next call; the busy one kept its connection, so
        # its pool is still there.
        assert idle.info().pools_open == 1
        assert busy.step(pool, np.zeros((1, 6), np.float32)).info["step"].tolist() == [1]
        busy.close_pool(pool)


def test_a_non_loopback_address_needs_allow_remote_and_warns(start_server, tmp_path):
    refused = subprocess.run(
        [str(BINARY), "serve", "--address", "0.0.0.0:0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert refused.returncode != 0
    assert "not a loopback address" in refused.stderr and "--allow-remote" in refused.stderr
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    server = start_server("--allow-remote", "--token-file", str(token_file), address="0.0.0.0:0")
    assert server.address.startswith("0.0.0.0:"), server.address
    with hcg.Client(f"127.0.0.1:{server.port}", token=TOKEN) as client:
        assert client.info().pools_open == 0
    assert server.stop() == 0, server.log_text()
    err = server.log_text()
    assert "serving beyond this machine" in err and "add TLS" in err, err


def test_a_token_server_refuses_clients_without_the_token(start_server, tmp_path, monkeypatch):
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    server = start_server("--token-file", str(token_file))
    monkeypatch.delenv("HCG_TOKEN", raising=False)
    for token in (None, TOKEN[:-1] + "0"):
        with hcg.Client(server.address, token=token) as client:
            with pytest.raises(hcg.HcgError) as e:
                client.create_pool(1)
            assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
            assert "token" in e.value.message and TOKEN not in e.value.message
    # The token from the environment, as `python -m hcg` and make_vec pick it up.
    monkeypatch.setenv("HCG_TOKEN", TOKEN)
    env = hcg.make_vec(server.address, 1, seed=0, max_obstacles=0, image_size=64)
    env.reset()
    env.step(np.zeros((1, 6), np.float32))
    env.close()
    assert TOKEN not in server.log_text()


def test_tls_serves_clients_that_trust_its_certificate(start_server, tmp_path):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1"]
        + ["-nodes", "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", "/CN=hcg"]
        + ["-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True,
        capture_output=True,
        timeout=60,
    )
    server = start_server("--tls-cert", str(cert), "--tls-key", str(key))
    with hcg.Client(server.address, tls_root_cert=cert) as client:
        pool = client.create_pool(1, max_obstacles=0, image_size=64).pool_id
        assert client.reset(pool).points.shape == (1, 4096, 4)
        client.close_pool(pool)
    # A plaintext client gets no answer from a TLS server.
    with pytest.raises(hcg.HcgError) as e:
        hcg.Client(server.address, timeout_s=2)
    assert e.value.code == grpc.StatusCode.UNAVAILABLE
