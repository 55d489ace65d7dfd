"""Sessions own pools across connections (docs/server.md#sessions): a session's pools survive
the connection that made them and are reached from any connection that sends the secret; two
sessions on one connection (a proxy, or two grpcio channels that share a connection) cannot
touch each other's pools; an expired session's pools are closed."""

from __future__ import annotations

import time

import grpc
import numpy as np
import pytest

import hcg
from hcg.client.connection import SESSION_HEADER
from hcg.client.tensor import encode
from hcg.v1 import sim_pb2 as pb
from hcg.v1 import sim_pb2_grpc as pb_grpc

ZERO = np.zeros((1, 6), np.float32)
UNKNOWN = "pool-" + "0" * 32


def wait_until(predicate, timeout_s: float = 60.0, what: str = "") -> None:
    """Polls `predicate` until it holds (the server frees pools on its own thread)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"not within {timeout_s:g} s: {what}")
        time.sleep(0.05)


def call(stub, method: str, request, secret: str | None = None):
    """One unary call on a raw stub, with the session's metadata when given."""
    metadata = ((SESSION_HEADER, secret),) if secret else ()
    return getattr(stub, method)(request, timeout=60, metadata=metadata)


def refused(fn) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as e:
        fn()
    return e.value


def test_a_session_survives_a_reconnect(server):
    observer = hcg.Client(server.address)
    start = observer.info()
    client = hcg.Client(server.address, session=True)
    try:
        assert "sessions" in client.capabilities()
        assert client.session.startswith("sess-") and len(client.session) == 37
        before = observer.info()
        pool = client.create_pool(1, seed=5, max_obstacles=1).pool_id
        client.reset(pool)
        client.step(pool, ZERO)
        # A pool of the same connection without the secret is the connection's: it goes when
        # the connection does, which shows the server has seen the close.
        call(client.stub, "CreatePool", pb.CreatePoolRequest(num_envs=1))
        assert observer.info().pools_open == before.pools_open + 2
        client.channel.close()
        wait_until(
            lambda: observer.info().pools_open == before.pools_open + 1,
            what="the closed connection's own pool freed",
        )
        # A new channel with the secret reaches the session's pool, which stepped on.
        client.reconnect()
        assert client.step(pool, ZERO).info["step"].tolist() == [2]
        # So does another client joining with the secret, from a connection of its own.
        with hcg.Client(server.address, session=client.session) as joined:
            assert joined.step(pool, ZERO).info["step"].tolist() == [3]
        assert client.renew_session() == 1, "leaving a joined session closes nothing"
        # Without the secret, the pool is unknown, as one that never existed.
        theirs, never = (
            refused(lambda p=p: call(observer.stub, "Reset", pb.ResetRequest(pool_id=p)))
            for p in (pool, UNKNOWN)
        )
        assert theirs.code() == never.code() == grpc.StatusCode.NOT_FOUND
        assert theirs.details().replace(pool, "ID") == never.details().replace(UNKNOWN, "ID")
    finally:
        client.close()
        observer.close()
    # Closing the client that opened the session closes it and its pool.
    with hcg.Client(server.address) as after:
        wait_until(lambda: after.info().pools_open == start.pools_open, what="pool closed")
        assert after.info().sessions_open == start.sessions_open


def test_two_sessions_on_one_connection_cannot_touch_each_others_pools(server):
    # Two grpcio channels with equal options share one connection in a process...
    a_channel, b_channel = (
        grpc.insecure_channel(server.address),
        grpc.insecure_channel(server.address),
    )
    a, b = pb_grpc.SimulatorServiceStub(a_channel), pb_grpc.SimulatorServiceStub(b_channel)
    try:
        shared = call(a, "CreatePool", pb.CreatePoolRequest(num_envs=1)).pool_id
        # ...so without sessions one reaches the other's pool (the connection owns it).
        call(b, "Reset", pb.ResetRequest(pool_id=shared))
        call(b, "ClosePool", pb.ClosePoolRequest(pool_id=shared))
        # With a session each, they are apart.
        sa = call(a, "OpenSession", pb.OpenSessionRequest()).session
        sb = call(b, "OpenSession", pb.OpenSessionRequest(ttl_s=30)).session
        assert sa != sb
        pool = call(a, "CreatePool", pb.CreatePoolRequest(num_envs=1), sa).pool_id
        call(a, "Reset", pb.ResetRequest(pool_id=pool), sa)
        step = pb.StepRequest(pool_id=pool, actions=encode(ZERO, np.float32))
        attempts = {
            "Reset": pb.ResetRequest(pool_id=pool),
            "Step": step,
            "Render": pb.RenderRequest(pool_id=pool),
            "SaveState": pb.SaveStateRequest(pool_id=pool),
            "ClosePool": pb.ClosePoolRequest(pool_id=pool),
        }
        for method, req in attempts.items():
            never = type(req)()
            never.CopyFrom(req)
            never.pool_id = UNKNOWN
            expected = refused(lambda m=method, r=never: call(b, m, r, sb))
            # The other session, and the same connection without a secret, from either channel.
            for stub, secret in ((b, sb), (a, None), (b, None)):
                e = refused(lambda s=stub, m=method, r=req, k=secret: call(s, m, r, k))
                assert e.code() == grpc.StatusCode.NOT_FOUND, (method, secret, e)
                assert e.details().replace(pool, "ID") == expected.details().replace(UNKNOWN, "ID")
        # The owner's pool moved once, by its own step, and is still there.
        reply = call(b, "Step", step, sa)
        assert hcg.Batch.from_reply(reply).info["step"].tolist() == [1]
        # A secret the server does not know is refused as such, on any call.
        forged = "sess-" + "f" * 32
        for method, req in (
            ("Reset", pb.ResetRequest(pool_id=pool)),
            ("GetServerInfo", pb.GetServerInfoRequest()),
        ):
            e = refused(lambda m=method, r=req: call(a, m, r, forged))
            assert e.code() == grpc.StatusCode.UNAUTHENTICATED
            assert "no open session" in e.details() and forged[13:] not in e.details()
        closed = call(a, "CloseSession", pb.CloseSessionRequest(), sa)
        assert closed.pools_closed == 1
        assert refused(lambda: call(a, "Reset", pb.ResetRequest(pool_id=pool), sa)).code() == (
            grpc.StatusCode.UNAUTHENTICATED
        )
        call(b, "CloseSession", pb.CloseSessionRequest(), sb)
    finally:
        a_channel.close()
        b_channel.close()


def test_an_expired_session_frees_its_pools(server):
    observer = hcg.Client(server.address)
    client = hcg.Client(server.address, session=True, session_ttl_s=2, renew_session=False)
    try:
        assert client.session_ttl_s == 2.0
        before = observer.info()
        pool = client.create_pool(2, max_obstacles=1).pool_id
        assert client.renew_session() == 1
        info = observer.info()
        assert (info.pools_open, info.envs_in_use) == (
            before.pools_open + 1,
            before.envs_in_use + 2,
        )
        # No call for its ttl: the server closes the session's pool on its own.
        wait_until(
            lambda: observer.info().pools_open == before.pools_open,
            what="the expired session's pool freed",
        )
        info = observer.info()
        assert info.envs_in_use == before.envs_in_use
        assert info.sessions_open == before.sessions_open - 1
        assert server.wait_for_log("session expired"), server.log_text()[-2000:]
        with pytest.raises(hcg.HcgError) as e:
            client.step(pool, np.zeros((2, 6), np.float32))
        assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
        assert "no open session" in e.value.message and "expired" in e.value.message
        with pytest.raises(hcg.HcgError) as e:
            hcg.Client(server.address, session=client.session)
        assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
        assert client.session not in server.log_text(), "a full secret was logged"
    finally:
        client.close()
        observer.close()


def test_a_vector_env_in_a_session_keeps_its_pool_across_a_reconnect(server):
    with hcg.Client(server.address) as observer:
        start = observer.info()
        env = hcg.make_vec(server.address, num_envs=2, seed=1, max_obstacles=1, session=True)
        try:
            assert env.client.session is not None
            env.reset(seed=3)
            env.step(np.zeros((2, 6), np.float32))  # on the env's StepStream
            env.reconnect()
            obs, reward, terminated, truncated, info = env.step(np.zeros((2, 6), np.float32))
            assert info["step"].tolist() == [2, 2]
            assert observer.info().pools_open == start.pools_open + 1
        finally:
            env.close()
        # Closing the env ends its session, and so its pool.
        wait_until(lambda: observer.info().pools_open == start.pools_open, what="pool closed")
        assert observer.info().sessions_open == start.sessions_open


def test_the_background_renewal_keeps_an_idle_session(server):
    with hcg.Client(server.address, session=True, session_ttl_s=3) as client:
        pool = client.create_pool(1, max_obstacles=1).pool_id
        client.reset(pool)
        time.sleep(5.0)  # past the ttl without a call of its own; renewed every 1 s
        assert client.step(pool, ZERO).info["step"].tolist() == [1]


def test_sessions_are_bounded_and_their_ttls_checked(start_server):
    server = start_server("--threads", "1", "--max-sessions", "2", "--max-session-ttl-s", "60")
    with hcg.Client(server.address) as plain:
        with pytest.raises(hcg.HcgError) as e:
            plain.open_session(ttl_s=0.5)
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and e.value.field == "ttl_s"
        with pytest.raises(hcg.HcgError) as e:
            plain.open_session(ttl_s=61)
        assert e.value.field == "ttl_s" and "--max-session-ttl-s" in e.value.message
        assert plain.info().max_sessions == 2
        first = hcg.Client(server.address, session=True, renew_session=False)
        second = hcg.Client(server.address, session=True, renew_session=False)
        with pytest.raises(hcg.HcgError) as e:
            hcg.Client(server.address, session=True)
        assert e.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "--max-sessions" in e.value.message
        assert plain.info().sessions_open == 2
        first.close()
        third = hcg.Client(server.address, session=True, renew_session=False)
        # RenewSession and CloseSession need a session to name.
        with pytest.raises(hcg.HcgError) as e:
            plain.renew_session()
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
        assert e.value.field == SESSION_HEADER
        second.close()
        third.close()
        assert plain.info().sessions_open == 0
