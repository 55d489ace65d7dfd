"""Branching env state (SaveState / RestoreState, capability ``env_state``) against the real
server: a state saved at step k and restored into an env of another pool continues bit for bit
as the original for the same actions, a grasp from a branched state included; the expert plans
the same from a restored state (a branch makes the same Plan calls as the original, since a plan
leaves the IK's scratch data where it planned, which later steps read to the last bit); the
vector env returns what ``reset`` would; damaged, foreign and incompatible blobs are refused
with a clear status and change nothing; another connection cannot touch the pool. See
docs/server.md#env-state and docs/envs.md#branching."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

import hcg

OPTIONS = {"max_obstacles": 3, "num_points": 512, "max_target_points": 128}
PREFIX = 3
MORE = 6


def action(t: int) -> np.ndarray:
    """A fixed, gentle action for step ``t`` (down and a little aside)."""
    rng = np.random.default_rng(500 + t)
    a = rng.uniform(-0.01, 0.01, 6).astype(np.float32)
    a[2] = -0.02
    return a


def row(batch: hcg.Batch, k: int = 0) -> tuple:
    """Row ``k``'s observation and info as bytes (compared bit for bit)."""
    info = tuple((f, batch.info[f][k].tobytes()) for f in sorted(batch.info))
    return (batch.points[k].tobytes(), batch.joints[k].tobytes(), int(batch.remaining[k]), info)


def refusal(call, *args, **kwargs) -> hcg.HcgError:
    with pytest.raises(hcg.HcgError) as e:
        call(*args, **kwargs)
    return e.value


def prefix_pool(client: hcg.Client, num_envs: int = 2, seed: int = 3) -> tuple[str, hcg.Batch]:
    """A pool whose envs took the PREFIX steps; the last batch."""
    pool = client.create_pool(num_envs, seed=seed, **OPTIONS).pool_id
    client.reset(pool)
    batch = None
    for t in range(PREFIX):
        batch = client.step(pool, np.stack([action(t)] * num_envs))
    return pool, batch


def step_env(client, pool, env, t, grasp=False) -> hcg.Batch:
    return client.step(pool, action(t)[None], np.array([grasp]), env_ids=[env])


def test_a_restored_env_of_another_pool_continues_bit_for_bit(client):
    assert "env_state" in client.capabilities()
    pool, at_save = prefix_pool(client)
    states = client.save_state(pool)
    assert len(states) == 2 and all(isinstance(s, bytes) for s in states)
    assert states[0][:8] == b"HCGSTATE"
    one = client.save_state(pool, env_ids=[1])
    assert one == [states[1]], "saving moves nothing: the same env saves the same bytes"
    (plan,) = client.plan(pool, env_ids=[0], planning_iterations=40)
    original = []
    for t in range(PREFIX, PREFIX + MORE):
        batch = step_env(client, pool, 0, t)
        original.append(row(batch))
        if batch.info["done"][0]:
            break
    assert len(original) >= 2, "the continuation ended at once; pick gentler actions"

    other = client.create_pool(3, seed=77, **OPTIONS).pool_id
    client.reset(other)
    restored = client.restore_state(other, [states[0], states[1]], env_ids=[2, 0])
    assert restored.env_ids.tolist() == [2, 0]
    assert row(restored, 0) == row(at_save, 0), "the restored env's observation and info"
    assert row(restored, 1) == row(at_save, 1)
    # The expert plans from the restored state what it planned from the saved one.
    (replanned,) = client.plan(other, env_ids=[2], planning_iterations=40)
    assert replanned["found"] == plan["found"] and replanned["failure"] == plan["failure"]
    for key in ("world_from_hand", "joint_path", "actions"):
        np.testing.assert_array_equal(replanned[key], plan[key])
    branch = [row(step_env(client, other, 2, t)) for t in range(PREFIX, PREFIX + len(original))]
    assert branch == original
    # The same env, restored to its own earlier state and planned on as the original was,
    # replays it too.
    client.restore_state(pool, [states[0]], env_ids=[0])
    client.plan(pool, env_ids=[0], planning_iterations=40)
    again = [row(step_env(client, pool, 0, t)) for t in range(PREFIX, PREFIX + len(original))]
    assert again == original
    client.close_pool(pool)
    client.close_pool(other)


def test_a_grasp_from_a_branched_state_equals_a_plain_envs(client):
    plain, _ = prefix_pool(client, num_envs=1, seed=21)
    grasped = step_env(client, plain, 0, PREFIX, grasp=True)
    assert grasped.info["grasp_attempted"][0] and grasped.info["done"][0]

    source, _ = prefix_pool(client, num_envs=1, seed=21)
    (state,) = client.save_state(source)
    # The source goes on elsewhere; a branch from its saved state grasps where the plain one did.
    for t in range(PREFIX, PREFIX + 2):
        step_env(client, source, 0, t)
    branch = client.create_pool(2, seed=5, **OPTIONS).pool_id
    client.reset(branch)
    client.restore_state(branch, [state], env_ids=[1])
    assert row(step_env(client, branch, 1, PREFIX, grasp=True)) == row(grasped)
    # A finished env restored to a mid-episode state steps on from it (no auto-reset).
    client.restore_state(plain, [state])
    continued = step_env(client, plain, 0, PREFIX)
    assert not continued.info["was_reset"][0] and continued.info["step"][0] == PREFIX + 1
    for p in (plain, source, branch):
        client.close_pool(p)


def test_the_vector_env_saves_and_restores_in_its_own_conventions(server):
    env = hcg.make_vec(server.address, 2, seed=9, **OPTIONS)
    twin = hcg.make_vec(server.address, 2, seed=40, **OPTIONS)
    try:
        env.reset()
        twin.reset()
        actions = np.stack([action(0), action(1)])
        obs, *_ = env.step(actions)
        states = env.save_state()
        later = [env.step(np.stack([action(t)] * 2)) for t in range(2, 5)]
        robs, rinfo = twin.restore_state(states)
        assert set(robs) == set(obs)
        for key in obs:
            np.testing.assert_array_equal(robs[key], obs[key])
        assert not rinfo["was_reset"].any()
        for t, (o, r, term, trunc, _) in zip(range(2, 5), later, strict=True):
            to, tr, tterm, ttrunc, _ = twin.step(np.stack([action(t)] * 2))
            for key in o:
                np.testing.assert_array_equal(to[key], o[key])
            np.testing.assert_array_equal(tr, r)
            np.testing.assert_array_equal(tterm, term)
            np.testing.assert_array_equal(ttrunc, trunc)
        # One env: its row alone, with its id.
        sobs, sinfo = env.restore_state(states[1:], env_ids=[0])
        assert sobs["points"].shape[0] == 1 and sinfo["env_id"].tolist() == [0]
        np.testing.assert_array_equal(sobs["points"][0], obs["points"][1])
    finally:
        env.close()
        twin.close()


def test_damaged_foreign_and_incompatible_states_are_refused_and_change_nothing(client):
    pool, _ = prefix_pool(client, num_envs=1, seed=8)
    (state,) = client.save_state(pool)
    before = row(client.restore_state(pool, [state]))
    flipped = bytearray(state)
    flipped[len(state) // 2] ^= 0x04
    truncated = state[: len(state) - 10]
    foreign = bytearray(state)
    foreign[8:12] = (99).to_bytes(4, "little")
    cases = [
        (bytes(flipped), "corrupted"),
        (truncated, "truncated"),
        (bytes(foreign), "format version 99"),
        (b"hello", "magic"),
    ]
    for blob, words in cases:
        e = refusal(client.restore_state, pool, [blob])
        assert e.code == grpc.StatusCode.INVALID_ARGUMENT, e
        assert words in e.message and "env 0" in e.message, e.message
    e = refusal(client.restore_state, pool, [state, state])
    assert e.code == grpc.StatusCode.INVALID_ARGUMENT and "states" in e.message, e.message
    # Another pool's options: FAILED_PRECONDITION, and the blob is still good where it fits.
    small = client.create_pool(1, seed=8, **{**OPTIONS, "num_points": 256}).pool_id
    client.reset(small)
    e = refusal(client.restore_state, small, [state])
    assert e.code == grpc.StatusCode.FAILED_PRECONDITION, e
    assert "incompatible pool" in e.message and "num_points" in e.message, e.message
    assert row(client.restore_state(pool, [state])) == before
    # Both pools step on; an env never reset has no state to save.
    client.step(pool, action(0)[None])
    client.step(small, action(0)[None])
    fresh = client.create_pool(1, seed=1, **OPTIONS).pool_id
    e = refusal(client.save_state, fresh)
    assert e.code == grpc.StatusCode.FAILED_PRECONDITION and "reset it first" in e.message
    for p in (pool, small, fresh):
        client.close_pool(p)


def test_states_wait_for_envs_in_flight_and_a_save_reply_is_byte_budgeted(client, start_server):
    pool = client.create_pool(2, seed=2, batch_size=1, **OPTIONS).pool_id
    client.reset(pool)
    (state, _) = client.save_state(pool)
    client.send(pool, action(0)[None], env_ids=[0])
    for call, args in [(client.save_state, (pool,)), (client.restore_state, (pool, [state]))]:
        e = refusal(call, *args)
        assert e.code == grpc.StatusCode.FAILED_PRECONDITION and "in flight" in e.message, e
    client.recv(pool)
    client.restore_state(pool, [state], env_ids=[1])
    client.close_pool(pool)
    # 8 envs' states may take more than a 1 MB reply: refused before any work, naming the flag.
    small = start_server("--threads", "1", "--max-reply-mb", "1")
    with hcg.Client(small.address) as c:
        pool = c.create_pool(8, seed=2, **OPTIONS).pool_id
        c.reset(pool)
        e = refusal(c.save_state, pool)
        assert e.code == grpc.StatusCode.RESOURCE_EXHAUSTED, e
        assert "SaveState reply of 8 envs" in e.message and "--max-reply-mb" in e.message
        assert len(c.save_state(pool, env_ids=[0, 1])) == 2


def test_another_connection_can_neither_save_nor_restore_your_pool(client, server):
    pool, _ = prefix_pool(client, num_envs=1, seed=4)
    (state,) = client.save_state(pool)
    with hcg.Client(server.address) as stranger:
        for call, args in [
            (stranger.save_state, (pool,)),
            (stranger.restore_state, (pool, [state])),
        ]:
            assert refusal(call, *args).code == grpc.StatusCode.NOT_FOUND
        # The stranger's own pool takes the state: a blob is not bound to its pool.
        own = stranger.create_pool(1, seed=6, **OPTIONS).pool_id
        stranger.reset(own)
        stranger.restore_state(own, [state])
    assert client.step(pool, action(PREFIX)[None]).info["step"][0] == PREFIX + 1
    client.close_pool(pool)
