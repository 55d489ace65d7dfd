"""Env-subset Step and EnvPool-style asynchronous stepping (SendStep / RecvStep) against the real
server: every env sent comes back exactly once, first finished first, with the observations a
synchronous step gives for the same seeds and actions; a subset's rows equal a full step's;
refusals name what is wrong; a client that vanishes with envs in flight leaves the server
healthy. See docs/server.md#asynchronous-steps and docs/envs.md#asynchronous-stepping."""

from __future__ import annotations

import time

import grpc
import numpy as np
import pytest

import hcg
from hcg.v1 import sim_pb2 as pb

N = 4
STEPS = 8
SEED = 11
OPTIONS = {"max_obstacles": 2, "num_points": 512, "max_target_points": 128}
# The same with the server's PointNet++ grouping: each row's groups come with it.
GROUPED = {**OPTIONS, "grouping": ((64, 0.1, 16), (16, 0.2, 8))}


def action(env: int, t: int) -> tuple[np.ndarray, bool]:
    """A fixed action for env `env`'s step `t` (down and a little aside; env 1 grasps at step 3,
    ending its episode, so the next step resets it)."""
    rng = np.random.default_rng(1000 * env + t)
    a = rng.uniform(-0.02, 0.02, 6).astype(np.float32)
    a[2] = -0.03
    return a, (env == 1 and t == 3)


def rows_of(batch: hcg.Batch) -> dict[int, tuple]:
    """Each row's observation and info, by env id, as bytes (compared bit for bit)."""
    out = {}
    for k, i in enumerate(batch.env_ids.tolist()):
        info = tuple(batch.info[f][k].tobytes() for f in sorted(batch.info))
        groups = None if batch.groups is None else batch.groups[k].tobytes()
        out[i] = (batch.points[k].tobytes(), batch.joints[k].tobytes(), batch.remaining[k], info)
        out[i] += (groups,)
    return out


def synchronous_rows(client: hcg.Client, options: dict) -> dict[int, list]:
    pool = client.create_pool(N, seed=SEED, **options).pool_id
    client.reset(pool)
    rows: dict[int, list] = {i: [] for i in range(N)}
    for t in range(STEPS):
        acts = [action(i, t) for i in range(N)]
        batch = client.step(pool, np.stack([a for a, _ in acts]), np.array([g for _, g in acts]))
        assert batch.env_ids.tolist() == list(range(N)), "a whole pool's rows are 0..N-1"
        for i, r in rows_of(batch).items():
            rows[i].append(r)
    client.close_pool(pool)
    return rows


def refusal(call, *args, **kwargs) -> hcg.HcgError:
    with pytest.raises(hcg.HcgError) as e:
        call(*args, **kwargs)
    return e.value


def test_the_server_lists_its_capabilities_and_require_names_a_missing_one(client):
    assert {"step_env_subset", "async_step"} <= set(client.capabilities())
    client.require("async_step")
    e = refusal(client.require, "teleportation")
    assert e.code == grpc.StatusCode.FAILED_PRECONDITION
    version = client.info().server_version
    assert "'teleportation'" in e.message and f"hcg-server {version}" in e.message


@pytest.mark.parametrize("options", [OPTIONS, GROUPED], ids=["plain", "grouped"])
def test_send_recv_returns_every_env_once_with_the_synchronous_observations(client, options):
    expected = synchronous_rows(client, options)
    created = client.create_pool(N, seed=SEED, batch_size=2, **options)
    assert created.batch_size == 2
    pool = created.pool_id
    client.reset(pool)
    rows: dict[int, list] = {i: [] for i in range(N)}
    sent = [0] * N

    def send(ids):
        acts = [action(i, sent[i]) for i in ids]
        for i in ids:
            sent[i] += 1
        return client.send(
            pool, np.stack([a for a, _ in acts]), np.array([g for _, g in acts]), env_ids=ids
        )

    assert send(list(range(N))) == N
    while any(len(r) < STEPS for r in rows.values()):
        batch = client.recv(pool)
        ids = batch.env_ids.tolist()
        assert len(ids) == 2 and len(set(ids)) == 2
        for i, r in rows_of(batch).items():
            rows[i].append(r)
            assert len(rows[i]) == sent[i], f"env {i} came back once per send"
        send(ids)  # past STEPS too, so that batch_size envs stay in flight
    while sum(sent) > sum(len(r) for r in rows.values()):
        for i, r in rows_of(client.recv(pool)).items():
            rows[i].append(r)
    assert [len(r) for r in rows.values()] == sent
    for i in range(N):
        assert rows[i][:STEPS] == expected[i], f"env {i} differs from synchronous stepping"
        assert (rows[i][0][-1] is None) == ("grouping" not in options)
    # Nothing in flight: the synchronous calls work again.
    client.reset(pool)
    client.close_pool(pool)


def test_on_one_thread_envs_finish_in_the_order_they_were_sent(start_server):
    server = start_server("--threads", "1")
    with hcg.Client(server.address) as c:
        pool = c.create_pool(3, seed=SEED, batch_size=1, **OPTIONS).pool_id
        c.reset(pool)
        c.send(pool, np.zeros((3, 6), np.float32), env_ids=[2, 0, 1])
        # One worker runs the envs one after the other: first sent, first finished.
        assert [c.recv(pool).env_ids.tolist() for _ in range(3)] == [[2], [0], [1]]


@pytest.mark.parametrize("options", [OPTIONS, GROUPED], ids=["plain", "grouped"])
def test_a_subset_step_gives_the_rows_of_a_full_step(client, options):
    expected = synchronous_rows(client, options)
    pool = client.create_pool(N, seed=SEED, **options).pool_id
    client.reset(pool)
    for t in range(STEPS):
        for ids in ([2, 0], [3], [1]):
            acts = [action(i, t) for i in ids]
            batch = client.step(
                pool, np.stack([a for a, _ in acts]), np.array([g for _, g in acts]), env_ids=ids
            )
            assert batch.env_ids.tolist() == ids, "rows in the order given"
            assert batch.points.shape[0] == len(ids)
            for i, r in rows_of(batch).items():
                assert r == expected[i][t], f"env {i} step {t}"
    # The stream steps subsets too.
    stream = client.stream()
    batch = stream.step(pool, np.zeros((1, 6), np.float32), env_ids=[3])
    assert batch.env_ids.tolist() == [3]
    stream.close()
    client.close_pool(pool)


def test_bad_requests_are_refused_naming_the_field_or_the_env(client):
    for bad in (0, 3):
        e = refusal(client.create_pool, 2, batch_size=bad, **OPTIONS)
        assert e.code == grpc.StatusCode.INVALID_ARGUMENT and e.field == "batch_size", e
    pool = client.create_pool(2, seed=1, batch_size=1, **OPTIONS).pool_id
    client.reset(pool)
    one = np.zeros((1, 6), np.float32)
    for call in (client.step, client.send):
        e = refusal(call, pool, np.zeros((2, 6), np.float32), env_ids=[1, 1])
        assert e.code == grpc.StatusCode.INVALID_ARGUMENT and e.field == "env_ids", e
        assert "twice" in e.message
        e = refusal(call, pool, one, env_ids=[2])
        assert e.field == "env_ids" and "out of range" in e.message
        e = refusal(call, pool, np.zeros((2, 6), np.float32), env_ids=[0])
        assert e.field == "actions", e
    e = refusal(client.recv, pool)
    assert e.code == grpc.StatusCode.FAILED_PRECONDITION and "0 envs in flight" in e.message
    assert client.send(pool, one, env_ids=[1]) == 1
    e = refusal(client.send, pool, one, env_ids=[1])
    assert e.code == grpc.StatusCode.FAILED_PRECONDITION and "env 1" in e.message
    for call, args in (
        (client.step, (pool, np.zeros((2, 6), np.float32))),
        (client.step, (pool, one, None, [0])),
        (client.reset, (pool,)),
        (client.render, (pool,)),
    ):
        e = refusal(call, *args)
        assert e.code == grpc.StatusCode.FAILED_PRECONDITION and "in flight" in e.message, e
    # Another connection sees no such pool.
    with hcg.Client(client.address) as other:
        for call, args in ((other.send, (pool, one)), (other.recv, (pool,))):
            assert refusal(call, *args).code == grpc.StatusCode.NOT_FOUND
    assert client.recv(pool).env_ids.tolist() == [1]
    client.close_pool(pool)
    # Asynchronous replies carry no images.
    pool = client.create_pool(1, images=("depth",), **OPTIONS).pool_id
    client.reset(pool)
    e = refusal(client.send, pool, one)
    assert e.code == grpc.StatusCode.FAILED_PRECONDITION and "images" in e.message
    client.close_pool(pool)


def test_a_recv_past_its_deadline_fails_then_and_takes_nothing(start_server):
    server = start_server("--threads", "1")
    with hcg.Client(server.address) as c:
        big = c.create_pool(16, seed=SEED, **OPTIONS).pool_id
        pool = c.create_pool(2, seed=SEED, **OPTIONS).pool_id
        c.reset(pool)
        # The server's only thread builds 16 scenes (about 0.3 s or more) ...
        busy = c.stub.Reset.future(pb.ResetRequest(pool_id=big))
        time.sleep(0.02)
        # ... so these envs wait behind it, and the recv runs into its deadline.
        c.send(pool, np.zeros((2, 6), np.float32))
        started = time.monotonic()
        with pytest.raises(grpc.RpcError) as e:
            c.stub.RecvStep(pb.RecvStepRequest(pool_id=pool), timeout=0.05)
        # The client's deadline, or the server's reading of it (tonic says CANCELLED).
        assert e.value.code() in (grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.CANCELLED)
        assert time.monotonic() - started < 5
        assert not busy.done(), "the reset ended too soon for this test to mean anything"
        busy.result()
        # Both envs are still there for the next recv.
        assert sorted(c.recv(pool).env_ids.tolist()) == [0, 1]


def test_a_client_that_vanishes_with_envs_in_flight_leaves_the_server_healthy(start_server):
    server = start_server("--threads", "2")
    with hcg.Client(server.address) as watcher:
        gone = hcg.Client(server.address)
        pool = gone.create_pool(N, seed=SEED, batch_size=2, **OPTIONS).pool_id
        gone.reset(pool)
        gone.send(pool, np.zeros((N, 6), np.float32))
        waiting = gone.stub.RecvStep.future(pb.RecvStepRequest(pool_id=pool))
        # Envs still in flight and a recv waiting: the connection drops now.
        gone.close()
        del waiting
        deadline = time.monotonic() + 60
        while (watcher.info().pools_open, watcher.info().envs_in_use) != (0, 0):
            assert time.monotonic() < deadline, server.log_text()
            time.sleep(0.05)
        assert server.wait_for_log("client disconnected"), server.log_text()
        # The server serves on, asynchronously too.
        again = watcher.create_pool(N, seed=SEED, batch_size=N, **OPTIONS).pool_id
        watcher.reset(again)
        watcher.send(again, np.zeros((N, 6), np.float32))
        assert sorted(watcher.recv(again).env_ids.tolist()) == list(range(N))
        watcher.close_pool(again)
    assert server.alive()


def test_step_async_overlaps_two_pools_and_gives_the_same_batches(client):
    pools = [client.create_pool(2, seed=SEED, **OPTIONS).pool_id for _ in range(2)]
    for p in pools:
        client.reset(p)
    acts = np.stack([action(i, 0)[0] for i in range(2)])
    handles = [client.step_async(p, acts) for p in pools]
    first, second = (h.result() for h in handles)
    assert rows_of(first) == rows_of(second)
    bad = client.step_async(pools[0], acts, env_ids=[0])
    assert refusal(bad.result).field == "actions"
    for p in pools:
        client.close_pool(p)


def test_the_vector_env_sends_and_receives_and_steps_when_nothing_is_in_flight(server):
    env = hcg.make_vec(server.address, N, seed=SEED, batch_size=2, **OPTIONS)
    try:
        env.reset()
        env.send(np.zeros((N, 6), np.float32))
        assert env.in_flight == N
        with pytest.raises(RuntimeError, match="in flight"):
            env.step(np.zeros((N, 6), np.float32))
        for round_ in range(2):  # every env once per send; round 2's were sent per batch
            seen, batches = [], []
            for _ in range(N // 2):
                obs, reward, terminated, truncated, info = env.recv()
                assert obs["points"].shape == (2, 512, 4) and reward.shape == (2,)
                assert terminated.shape == truncated.shape == (2,)
                assert info["env_id"].shape == (2,) and info["_env_id"].all()
                seen += info["env_id"].tolist()
                batches.append(info["env_id"])
            assert sorted(seen) == list(range(N)) and env.in_flight == 0
            if round_ == 0:
                for ids in batches:
                    env.send(np.zeros((2, 6), np.float32), env_id=ids)
        obs, *_ = env.step(np.zeros((N, 6), np.float32))
        assert obs["points"].shape == (N, 512, 4)
    finally:
        env.close()
