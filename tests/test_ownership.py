"""A pool belongs to the connection that created it: nobody else can step, reset, render, plan,
save or restore its envs' states, or close it, or learn that it exists; ids cannot be predicted
from other ids; logs and GetServerInfo give no ids away."""

from __future__ import annotations

import os
import re

import grpc
import numpy as np
import pytest

import hcg
from hcg.v1 import sim_pb2 as pb

ZERO = np.zeros((1, 6), np.float32)


def refusal(call, *args) -> hcg.HcgError:
    with pytest.raises(hcg.HcgError) as e:
        call(*args)
    return e.value


def test_a_second_connection_cannot_touch_a_first_connections_pool(server):
    owner, other = hcg.Client(server.address), hcg.Client(server.address)
    try:
        pool = owner.create_pool(1, seed=3, max_obstacles=1).pool_id
        owner.reset(pool)
        owner.step(pool, ZERO)
        (state,) = owner.save_state(pool)
        unknown = "pool-" + "0" * 32
        attempts = {
            "Step": lambda p: other.step(p, ZERO),
            "StepStream": lambda p: other.stream().step(p, ZERO),
            "Reset": lambda p: other.reset(p),
            "Render": lambda p: other.render(p),
            "Plan": lambda p: other.plan(p, time_budget_s=0.1),
            "SaveState": lambda p: other.save_state(p),
            "RestoreState": lambda p: other.restore_state(p, [state]),
            "ClosePool": lambda p: other.close_pool(p),
        }
        for method, attempt in attempts.items():
            theirs = refusal(attempt, pool)
            never = refusal(attempt, unknown)
            assert theirs.code == grpc.StatusCode.NOT_FOUND, (method, theirs)
            # The same answer as for an id that never existed: ids are not an oracle.
            assert theirs.message.replace(pool, "ID") == never.message.replace(unknown, "ID")
        # Nothing the other connection tried moved, reset or closed the owner's pool, and the
        # refusals logged no full id.
        assert owner.step(pool, ZERO).info["step"].tolist() == [2]
        assert server.wait_for_log("stream step refused") and pool not in server.log_text()
        owner.close_pool(pool)
    finally:
        owner.close()
        other.close()


def test_pool_ids_are_unpredictable_and_never_logged_in_full(start_server):
    server = start_server("--threads", "1")
    with hcg.Client(server.address) as client:
        ids = []
        for _ in range(1000):
            pool = client.create_pool(1, image_size=64).pool_id
            ids.append(pool)
            client.close_pool(pool)
        info = client.info()
    assert all(re.fullmatch(r"pool-[0-9a-f]{32}", i) for i in ids), ids[:3]
    assert len(set(ids)) == 1000
    # No prefix beyond "pool-" repeats: consecutive ids in sorted order share few hex digits
    # (10 shared digits among 1000 random ids has odds of 5e-7; a counter or a per-run secret
    # shows as long shared runs).
    ranked = sorted(i[5:] for i in ids)
    pairs = zip(ranked, ranked[1:], strict=False)
    shared = max(len(os.path.commonprefix([a, b])) for a, b in pairs)
    assert shared < 10, shared
    # No counter: each id's bits are balanced, and the creation order is not the sorted order.
    bits = np.unpackbits(np.frombuffer(bytes.fromhex("".join(i[5:] for i in ids)), np.uint8))
    assert abs(bits.mean() - 0.5) < 0.01
    assert ranked != [i[5:] for i in ids]
    # GetServerInfoResponse has totals only: no string of it names a pool.
    assert info.pools_open == 0 and "pool-" not in str(info)
    # The short prefix is enough to follow a pool (the log is read by another thread: wait
    # for the last pool's lines).
    closed_last = f'pool="{ids[-1][:13]}" envs=1 reason="closed by client"'
    assert server.wait_for_log(closed_last), server.log_text()[-2000:]
    log = server.log_text()
    assert not any(i in log for i in ids), "a full pool id was logged"


def test_server_info_counts_every_clients_pools_but_lists_none(server):
    a, b = hcg.Client(server.address), hcg.Client(server.address)
    try:
        before = b.info()
        pool = a.create_pool(2, max_obstacles=1).pool_id
        info = b.info()
        assert (info.pools_open, info.envs_in_use) == (
            before.pools_open + 1,
            before.envs_in_use + 2,
        )
        assert info.memory_in_use_mb > before.memory_in_use_mb
        assert pool not in info.SerializeToString().decode("latin-1")
        a.close_pool(pool)
    finally:
        a.close()
        b.close()


def test_a_huge_pool_id_gets_a_short_error(client):
    huge = "p" * (1 << 20)
    e = refusal(client.reset, huge)
    assert e.code == grpc.StatusCode.NOT_FOUND
    assert len(e.message) < 400 and "(1048576 bytes)" in e.message, e.message[:200]
    assert isinstance(client.info(), pb.GetServerInfoResponse)
