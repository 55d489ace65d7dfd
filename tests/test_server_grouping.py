"""PointNet++ grouping computed by the server (the ``grouping`` pool option): its indices equal
``hcg.models.pointnet2.sample_groups`` on the same observations, over seeds and steps, for
cpu_small's levels and the paper's; the spaces describe them; bad specs are refused by field;
and the torch ball query matches a brute-force reference on random clouds."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
import torch

import hcg
from hcg.client.connection import options_dict
from hcg.client.errors import HcgError
from hcg.models.pointnet2 import (
    ball_query,
    grouping_levels,
    pack_groups,
    sample_groups,
    unpack_groups,
)
from hcg.models.sizes import PointNet2Config


def small_moves(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.uniform(-1, 1, size=(n, 6)).astype(np.float32)
    a[:, :3] *= 0.02
    a[:, 2] = np.abs(a[:, 2])
    a[:, 3:] *= 0.1
    return a


def torch_groups(config: PointNet2Config, points: np.ndarray) -> np.ndarray:
    """What the encoder samples from the observation's xyz, packed (B, G) as int64."""
    xyz = torch.from_numpy(np.ascontiguousarray(points[..., :3]))
    return pack_groups(sample_groups(config, xyz)).long().numpy()


def assert_same_groups(config: PointNet2Config, obs: dict, where: str) -> None:
    want = torch_groups(config, obs["points"])
    got = obs["groups"].astype(np.int64)
    bad = np.flatnonzero((got != want).any(axis=1))
    assert bad.size == 0, (
        f"{where}: envs {bad.tolist()} differ at {int((got != want).sum())} of {got.size} indices"
    )


@pytest.mark.parametrize(
    ("preset", "num_points", "envs", "steps"),
    [("cpu_small", 512, 4, 12), ("paper", 4096, 2, 4)],
)
def test_server_groups_equal_torchs_on_real_observations(server, preset, num_points, envs, steps):
    config = getattr(PointNet2Config, preset)()
    levels = grouping_levels(config, num_points)
    for seed in (0, 7, 31):
        env = hcg.make_vec(server.address, envs, seed=seed, num_points=num_points, grouping=levels)
        try:
            size = sum(s * (1 + k) for s, _, k in levels)
            assert env.single_observation_space["groups"].shape == (size,)
            obs, _ = env.reset()
            assert obs["groups"].dtype == np.uint16 and obs["groups"].shape == (envs, size)
            assert env.observation_space.contains(obs)
            assert_same_groups(config, obs, f"{preset} seed {seed} reset")
            rng = np.random.default_rng(seed)
            for t in range(steps):
                obs, *_ = env.step(small_moves(rng, envs))
                assert_same_groups(config, obs, f"{preset} seed {seed} step {t + 1}")
        finally:
            env.close()


def test_the_unary_step_and_a_single_env_carry_groups_too(server):
    config = PointNet2Config.cpu_small()
    levels = grouping_levels(config, 512)
    env = hcg.make_vec(
        server.address, 2, seed=3, num_points=512, grouping=levels, transport="unary"
    )
    single = hcg.HcgEnv(server.address, num_points=512, grouping=levels)
    try:
        env.reset()
        obs, *_ = env.step(np.zeros((2, 6), np.float32))
        assert_same_groups(config, obs, "unary step")
        # The uint16 row unpacks into the encoder's groups as they are.
        unpacked = unpack_groups(config, torch.tensor(obs["groups"]), 512)
        xyz = torch.from_numpy(obs["points"][..., :3].copy())
        for (c, b), (want_c, want_b) in zip(unpacked, sample_groups(config, xyz), strict=True):
            assert torch.equal(c, want_c) and torch.equal(b, want_b)
        one, _ = single.reset(seed=5)
        assert single.observation_space.contains(one)
        assert_same_groups(config, {k: v[None] for k, v in one.items()}, "single env")
        # The pool echoes the option, so another pool opens like it.
        assert options_dict(env.pool_options)["grouping"] == levels
    finally:
        env.close()
        single.close()


def test_a_pool_without_the_option_sends_no_groups(server):
    env = hcg.make_vec(server.address, 1, seed=0, num_points=512)
    try:
        obs, _ = env.reset()
        assert "groups" not in obs and "groups" not in env.single_observation_space.spaces
    finally:
        env.close()


@pytest.mark.parametrize(
    ("levels", "field"),
    [
        ((), "options.grouping.levels"),
        (((64, 0.1, 16),) * 5, "options.grouping.levels"),
        (((600, 0.1, 16),), "options.grouping.levels.npoint"),
        (((64, 0.1, 16), (128, 0.2, 16)), "options.grouping.levels.npoint"),
        (((64, 0.1, 129),), "options.grouping.levels.nsample"),
        (((64, 0.0, 16),), "options.grouping.levels.radius_m"),
        (((64, float("inf"), 16),), "options.grouping.levels.radius_m"),
        (((512, 0.1, 128),) * 4, "options.grouping.levels"),
    ],
)
def test_bad_specs_are_refused_naming_the_field(client, levels, field):
    with pytest.raises(HcgError) as e:
        client.create_pool(1, num_points=512, grouping=levels)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert str(e.value).count(field) >= 1, str(e.value)


def brute_force_ball_query(radius_m, nsample, xyz, centres):
    """Per centre, in float64 from the float32 values' direct squared differences rounded to
    float32 as the kernel sums them: the lowest in-radius indices, padded with the first."""
    out = np.empty((*centres.shape[:2], nsample), np.int64)
    r2 = np.float32(radius_m * radius_m)
    for b in range(xyz.shape[0]):
        for s in range(centres.shape[1]):
            d = centres[b, s] - xyz[b]
            d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
            inside = np.flatnonzero(d2 <= r2)[:nsample]
            first = inside[0] if inside.size else int(np.argmin(d2))
            row = np.full(nsample, first)
            row[: inside.size] = inside
            out[b, s] = row
    return out


@pytest.mark.parametrize("coarse", [False, True])
def test_direct_distance_ball_query_matches_a_brute_force_reference(coarse, monkeypatch):
    rng = np.random.default_rng(5)
    b, n, s = 3, 700, 40
    if coarse:
        # A 1 cm grid: many points exactly at the radius and many equal distances.
        xyz = (rng.integers(0, 10, (b, n, 3)) * 0.01).astype(np.float32)
    else:
        xyz = rng.uniform(-0.2, 0.2, (b, n, 3)).astype(np.float32)
    centres = np.concatenate(
        [xyz[:, :s], rng.uniform(-0.3, 0.3, (b, 8, 3)).astype(np.float32)], axis=1
    )
    # Small chunks, so the chunked path is the one tested.
    monkeypatch.setattr("hcg.models.pointnet2.BALL_QUERY_CHUNK_ELEMENTS", b * n * 7)
    for radius, k in ((0.03, 16), (0.05, 64), (0.001, 4)):
        got = ball_query(radius, k, torch.from_numpy(xyz), torch.from_numpy(centres)).numpy()
        assert np.array_equal(got, brute_force_ball_query(radius, k, xyz, centres)), (radius, k)
