"""Unit tests of hcg.models on CPU: PointNet++ sampling and grouping, every HCG network's shapes
and one Adam step, the plan encoder's masking, and the losses. Needs torch, no server."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: E402

from hcg.models.critic import PlanCritic  # noqa: E402
from hcg.models.encoder import StateEncoder  # noqa: E402
from hcg.models.losses import (  # noqa: E402
    critic_target,
    discounted_final_reward,
    gaussian_kl,
    option_loss,
    panda_gripper_points,
    pose6_to_matrix,
    pose_loss,
    rotation_loss,
    rotvec_to_matrix,
    vae_loss,
)
from hcg.models.observation import Observation  # noqa: E402
from hcg.models.option import OptionClassifier  # noqa: E402
from hcg.models.plan_encoder import (  # noqa: E402
    PlanEncoder,
    plan_pose_features,
    points_in_plan_frames,
)
from hcg.models.pointnet2 import (  # noqa: E402
    SetAbstraction,
    ball_query,
    farthest_point_sample,
    gather_points,
    pack_groups,
    sample_groups,
    unpack_groups,
)
from hcg.models.policies import (  # noqa: E402
    PlanConditionedPolicy,
    SingleObjectPolicy,
    target_only_points,
)
from hcg.models.sampler import PlanSampler  # noqa: E402
from hcg.models.sizes import HCGConfig, PointNet2Config  # noqa: E402
from hcg.poses import rotation_vector  # noqa: E402

B, P, K = 2, 256, 5


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """These tensors are tiny: one thread is faster, and steady when other jobs load the CPUs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def config() -> HCGConfig:
    return HCGConfig.cpu_small()


def random_plan(gen: torch.Generator, b: int, k: int) -> torch.Tensor:
    """(b, k, 4, 4) small random ee_from_plan transforms."""
    rotvec = 0.3 * torch.randn(b, k, 3, generator=gen)
    pose = torch.cat([0.05 * torch.randn(b, k, 3, generator=gen), rotvec], dim=-1)
    return pose6_to_matrix(pose)


def make_batch(seed: int = 0, b: int = B, p: int = P, k: int = K) -> dict[str, torch.Tensor]:
    """A random observation batch in the env's conventions, with an identity-padded plan."""
    gen = torch.Generator().manual_seed(seed)
    points = torch.empty(b, p, 4)
    points[..., :3] = torch.rand(b, p, 3, generator=gen) * 0.4 - 0.2
    points[..., 2] += 0.3
    points[..., 3] = (torch.rand(b, p, generator=gen) < 0.7).float()
    points[:, 0, 3] = 0.0  # at least one target point per cloud
    length = torch.tensor([k, 2][:b] + [1] * max(0, b - 2))
    plan = random_plan(gen, b, k)
    pad = torch.arange(k) >= length[:, None]
    plan[pad] = torch.eye(4)
    return {
        "points": points,
        "joints": torch.randn(b, 9, generator=gen),
        "remaining": torch.tensor([50, 7][:b] + [1] * max(0, b - 2), dtype=torch.int64),
        "ee_from_plan": plan,
        "plan_length": length,
        "action": 0.02 * torch.randn(b, 6, generator=gen),
        "goal": 0.1 * torch.randn(b, 6, generator=gen),
    }


# --- PointNet++ primitives -----------------------------------------------------------------


def test_farthest_point_sample_picks_one_point_per_cluster():
    gen = torch.Generator().manual_seed(1)
    centres = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    cloud = (centres[:, None] + 0.01 * torch.randn(4, 64, 3, generator=gen)).reshape(1, 256, 3)
    cloud = cloud[:, torch.randperm(256, generator=gen)]
    idx = farthest_point_sample(cloud, 4)
    assert idx.shape == (1, 4)
    picked = cloud[0, idx[0]]
    cluster = torch.cdist(picked, centres).argmin(-1)
    assert sorted(cluster.tolist()) == [0, 1, 2, 3]


def test_farthest_point_sample_is_distinct_and_spread():
    gen = torch.Generator().manual_seed(2)
    cloud = torch.rand(2, 512, 3, generator=gen)
    idx = farthest_point_sample(cloud, 32)
    assert idx.shape == (2, 32) and idx.dtype == torch.long
    for b in range(2):
        assert len(set(idx[b].tolist())) == 32
        fps = cloud[b, idx[b]]
        rand = cloud[b, torch.randperm(512, generator=gen)[:32]]
        # Covering radius: the farthest any point lies from its nearest sample.
        cover_fps = torch.cdist(cloud[b], fps).min(-1).values.max()
        cover_rand = torch.cdist(cloud[b], rand).min(-1).values.max()
        assert cover_fps < cover_rand
        assert torch.pdist(fps).min() > torch.pdist(rand).min()
    with pytest.raises(ValueError):
        farthest_point_sample(cloud, 513)


def test_ball_query_respects_the_radius():
    gen = torch.Generator().manual_seed(3)
    cloud = torch.rand(2, 300, 3, generator=gen)
    centres = torch.cat([cloud[:, :20], torch.full((2, 1, 3), 5.0)], dim=1)  # last one: empty
    radius, nsample = 0.15, 8
    idx = ball_query(radius, nsample, cloud, centres)
    assert idx.shape == (2, 21, nsample)
    for b in range(2):
        d = torch.cdist(centres[b], cloud[b])  # (21, 300)
        for s in range(20):
            got = set(idx[b, s].tolist())
            inside = set(torch.nonzero(d[s] <= radius).flatten().tolist())
            assert all(d[s, i] <= radius + 1e-6 for i in got)
            if len(inside) <= nsample:
                assert got == inside
            else:
                assert len(got) == nsample
        # An empty ball falls back to the nearest point.
        assert set(idx[b, 20].tolist()) == {int(d[20].argmin())}


@pytest.mark.parametrize("preset", ["cpu_small", "paper"])
def test_sampled_groups_round_trip_and_are_what_the_encoder_samples(preset):
    config = getattr(PointNet2Config, preset)()
    cloud = make_batch(seed=4, p=1024)["points"][..., :3]
    groups = sample_groups(config, cloud)
    assert [tuple(c.shape) for c, _ in groups] == [
        (B, min(level.npoint, n)) for level, n in zip(config.levels, (1024, 512, 256), strict=False)
    ]
    # Level 1 picks among the cloud's points, each later level among the previous centres.
    assert int(groups[0][1].max()) < 1024 and int(groups[1][1].max()) < groups[0][0].shape[1]
    unpacked = unpack_groups(config, pack_groups(groups), 1024)
    for (c0, b0), (c1, b1) in zip(groups, unpacked, strict=True):
        assert torch.equal(c0, c1) and torch.equal(b0, b1)
    with pytest.raises(ValueError, match="expected"):
        unpack_groups(config, pack_groups(groups)[:, :-1], 1024)


def test_networks_given_their_groups_compute_exactly_what_they_compute_alone(config):
    torch.manual_seed(0)
    batch = make_batch(seed=5)
    obs = Observation.of(batch)
    z = torch.randn(B, config.z_dim)
    policy, critic, single = (
        PlanConditionedPolicy(config),
        PlanCritic(config),
        SingleObjectPolicy(config),
    )
    groups = policy.encoder.groups(batch["points"])
    with torch.no_grad():
        assert torch.equal(policy(obs, z).action, policy(obs.with_groups(groups), z).action)
        assert torch.equal(critic(obs, z)[0], critic(obs.with_groups(groups), z)[0])
        target_groups = single.encoder.groups(target_only_points(batch["points"]))
        assert torch.equal(single(obs).action, single(obs, target_groups).action)
        # Someone else's sampling changes the answer: the groups are really used.
        assert not torch.equal(single(obs).action, single(obs, groups).action)


@pytest.mark.parametrize("preset", ["cpu_small", "paper"])
def test_set_abstraction_computes_the_textbook_grid_within_float_rounding(preset):
    """The level lays its grid out neighbours-before-centres for speed: the same numbers as
    the straightforward (B, C, S, K) layout with a max along K, up to the order GroupNorm
    sums in (docs/reports/performance.md#the-torch-side)."""
    config = getattr(PointNet2Config, preset)()
    torch.manual_seed(1)
    level = SetAbstraction(config.levels[0], in_features=3, norm_groups=config.norm_groups)
    cloud = make_batch(seed=6, p=1024)["points"][..., :3]
    features = torch.randn(B, 1024, 3)
    with torch.no_grad():
        centres, out = level(cloud, features)
        centre_idx = farthest_point_sample(cloud, config.levels[0].npoint)
        assert torch.equal(centres, gather_points(cloud, centre_idx))
        ball = ball_query(config.levels[0].radius_m, config.levels[0].nsample, cloud, centres)
        grouped = torch.cat(
            [gather_points(cloud, ball) - centres.unsqueeze(2), gather_points(features, ball)], -1
        )
        textbook = level.mlp(grouped.permute(0, 3, 1, 2).contiguous()).amax(-1).transpose(1, 2)
    assert out.shape == textbook.shape
    torch.testing.assert_close(out, textbook, rtol=1e-5, atol=1e-5)


# --- networks ------------------------------------------------------------------------------


def test_presets_have_the_method_sizes():
    paper = HCGConfig.paper()
    levels = paper.encoder.levels
    assert [lv.npoint for lv in levels] == [512, 256, 128]
    assert [lv.radius_m for lv in levels] == [0.1, 0.2, 0.4]
    assert [lv.nsample for lv in levels] == [64, 64, 64]
    assert [lv.widths for lv in levels] == [(32, 32, 64), (64, 64, 128), (128, 128, 256)]
    assert paper.encoder.global_widths[-1] == 512 and paper.encoder.feature_dim == 1024
    assert (paper.z_dim, paper.latent_dim, paper.critic_hidden[0]) == (64, 2, 256)
    assert HCGConfig.preset("cpu_small") == HCGConfig.cpu_small()
    assert PointNet2Config.cpu_small().feature_dim < 1024
    with pytest.raises(ValueError):
        HCGConfig.preset("huge")


def test_network_output_shapes(config):
    torch.manual_seed(0)
    x = make_batch()
    obs = Observation.of(x)
    z_dim = config.z_dim
    with torch.no_grad():
        s = StateEncoder(config)(obs)
        assert s.shape == (B, config.encoder.feature_dim)
        z = PlanEncoder(config)(x["points"], x["ee_from_plan"], x["plan_length"])
        assert z.shape == (B, z_dim)
        action, goal, grasp_logit, steps_to_go = PlanConditionedPolicy(config)(obs, z)
        assert action.shape == (B, 6) and goal.shape == (B, 6)
        assert grasp_logit.shape == steps_to_go.shape == (B,)
        sampler = PlanSampler(config)
        recon, mu, logvar = sampler(obs, z)
        assert recon.shape == (B, z_dim)
        assert mu.shape == logvar.shape == (B, config.latent_dim)
        assert sampler.sample(obs, 3).shape == (B, 3, z_dim)
        gen = torch.Generator().manual_seed(0)
        drawn = sampler.sample(obs, 4, generator=gen)
        again = sampler.sample_from_state(
            sampler.encode_state(obs), 4, generator=torch.Generator().manual_seed(0)
        )
        torch.testing.assert_close(drawn, again)
        # online.latent_scale: scale 0 decodes the prior's mean for every draw; a smaller
        # scale moves each draw toward it (the same noise, scaled).
        state = sampler.encode_state(obs)
        mean = sampler.decode(state, torch.zeros(B, 1, config.latent_dim))
        at_mean = sampler.sample_from_state(state, 4, torch.Generator().manual_seed(0), 0.0)
        torch.testing.assert_close(at_mean, mean.expand(B, 4, z_dim))
        half = sampler.sample_from_state(state, 4, torch.Generator().manual_seed(0), 0.5)
        c = torch.randn((B, 4, config.latent_dim), generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(half, sampler.decode(state, 0.5 * c))
        assert not torch.allclose(half, drawn) and not torch.allclose(half, at_mean)
        critic = PlanCritic(config)
        q1, q2 = critic(obs, z)
        assert q1.shape == q2.shape == (B,)
        q1n, q2n = critic(obs, z[:, None].expand(B, 3, z_dim))
        assert q1n.shape == q2n.shape == (B, 3)
        torch.testing.assert_close(q1n[:, 0], q1)  # one encoding serves every sample
        assert OptionClassifier(config)(obs).shape == (B,)
        single = SingleObjectPolicy(config)(obs)
        assert single.action.shape == single.goal.shape == (B, 6)
        assert single.grasp_logit.shape == (B,)
    # Other dtypes of `remaining` (the env's uint32) and other cloud sizes work too.
    obs512 = make_batch(p=512)
    rem = torch.from_numpy(np.array([50, 3], dtype=np.uint32))
    assert StateEncoder(config)(Observation(obs512["points"], obs512["joints"], rem)).shape[0] == B


def test_acting_networks_ignore_time_unless_asked(config):
    # Demonstrations end within ~15 of 50 steps: the acting networks see no time by default,
    # so a learned episode still going at step 30 looks like the steps they were trained on.
    torch.manual_seed(0)
    x = make_batch()
    late = x["remaining"].clone() - 30
    z = torch.randn(B, config.z_dim)
    policy, single = PlanConditionedPolicy(config), SingleObjectPolicy(config)
    critic = PlanCritic(config)
    with torch.no_grad():
        a = policy(Observation.of(x), z)
        b = policy(Observation(x["points"], x["joints"], late), z)
        torch.testing.assert_close(a.action, b.action)
        torch.testing.assert_close(
            single(Observation.of(x)).action,
            single(Observation(x["points"], x["joints"], late)).action,
        )
        # The critic's value depends on the time left.
        q_now, _ = critic(Observation.of(x), z)
        q_late, _ = critic(Observation(x["points"], x["joints"], late), z)
        assert not torch.allclose(q_now, q_late)
    timed = dataclasses.replace(config, policy_time=True)
    torch.manual_seed(0)
    policy = PlanConditionedPolicy(timed)
    with torch.no_grad():
        a = policy(Observation.of(x), z)
        b = policy(Observation(x["points"], x["joints"], late), z)
    assert not torch.allclose(a.action, b.action)


@pytest.mark.parametrize("plan_poses", [False, True])
def test_plan_encoder_ignores_padded_steps(config, plan_poses):
    torch.manual_seed(0)
    encoder = PlanEncoder(dataclasses.replace(config, plan_poses=plan_poses))
    x = make_batch(seed=4)
    with torch.no_grad():
        z = encoder(x["points"], x["ee_from_plan"], x["plan_length"])
        junk = x["ee_from_plan"].clone()
        gen = torch.Generator().manual_seed(5)
        pad = torch.arange(K) >= x["plan_length"][:, None]
        junk[pad] = random_plan(gen, 1, int(pad.sum()))[0]
        z_junk = encoder(x["points"], junk, x["plan_length"])
        torch.testing.assert_close(z_junk, z, rtol=0, atol=1e-6)
        # A valid step does matter.
        moved = x["ee_from_plan"].clone()
        moved[1, 0, :3, 3] += 0.1
        assert not torch.allclose(encoder(x["points"], moved, x["plan_length"])[1], z[1])
        length_u32 = torch.from_numpy(x["plan_length"].numpy().astype(np.uint32))
        torch.testing.assert_close(encoder(x["points"], junk, length_u32), z, rtol=0, atol=1e-6)
        empty = encoder(x["points"], x["ee_from_plan"], torch.zeros(B, dtype=torch.long))
        assert torch.equal(empty, torch.zeros_like(empty))


def test_plan_pose_features_name_each_pose_its_time_and_the_grasp():
    x = make_batch(seed=6)
    f = plan_pose_features(x["ee_from_plan"], x["plan_length"], 50)
    assert f.shape == (B, K, 11)
    plan = x["ee_from_plan"]
    torch.testing.assert_close(f[..., 0:3], plan[..., :3, 0])  # the rotation's first column
    torch.testing.assert_close(f[..., 3:6], plan[..., :3, 1])  # and its second
    torch.testing.assert_close(f[..., 6:9], plan[..., :3, 3] / 0.1)
    torch.testing.assert_close(f[0, :, 9], torch.arange(K) / 50.0)
    last = f[..., 10]
    assert last[0].tolist() == [0, 0, 0, 0, 1] and last[1].tolist() == [0, 1, 0, 0, 0]


def test_the_plan_encoder_reads_the_plan_poses_only_with_plan_poses(config, monkeypatch):
    import hcg.models.plan_encoder as hcg_models

    x = make_batch(seed=8)
    real = hcg_models.plan_pose_features
    for flag in (False, True):
        torch.manual_seed(0)
        encoder = PlanEncoder(dataclasses.replace(config, plan_poses=flag))
        with torch.no_grad():
            z = encoder(x["points"], x["ee_from_plan"], x["plan_length"])
            monkeypatch.setattr(
                hcg_models, "plan_pose_features", lambda *a: torch.zeros_like(real(*a))
            )
            z_blind = encoder(x["points"], x["ee_from_plan"], x["plan_length"])
            monkeypatch.setattr(hcg_models, "plan_pose_features", real)
        assert torch.equal(z, z_blind) != flag


def test_the_policy_reads_the_hand_motion_only_with_policy_odometry(config):
    x = make_batch(seed=9)
    z = torch.randn(B, config.z_dim)
    moved = pose6_to_matrix(torch.tensor([[0.03, 0.0, 0.02, 0.0, 0.0, 0.2]] * B))
    for flag in (False, True):
        torch.manual_seed(0)
        policy = PlanConditionedPolicy(dataclasses.replace(config, policy_odometry=flag))
        with torch.no_grad():
            still = policy(Observation.of(x), z)
            same = policy(Observation.of(x), z, torch.eye(4).expand(B, 4, 4))
            after = policy(Observation.of(x), z, moved)
        torch.testing.assert_close(same.action, still.action)
        assert torch.allclose(after.action, still.action) != flag


def test_points_in_plan_frames_applies_the_inverse_plan_poses():
    x = make_batch(seed=12)
    xyz = x["points"][..., :3]
    moved = points_in_plan_frames(xyz, x["ee_from_plan"])
    assert moved.shape == (B, K, P, 3)
    homogeneous = np.concatenate([xyz.numpy(), np.ones((B, P, 1), np.float32)], axis=-1)
    for b in range(B):
        for k in range(K):
            plan_from_ee = np.linalg.inv(x["ee_from_plan"][b, k].numpy().astype(np.float64))
            want = homogeneous[b] @ plan_from_ee.T
            np.testing.assert_allclose(moved[b, k].numpy(), want[:, :3], atol=1e-6)
    # A waypoint 0.1 m ahead along the approach axis sees a point there at its own origin.
    ahead = torch.eye(4).expand(1, 1, 4, 4).clone()
    ahead[0, 0, 2, 3] = 0.1
    origin = points_in_plan_frames(torch.tensor([[[0.0, 0.0, 0.1]]]), ahead)
    assert torch.equal(origin, torch.zeros(1, 1, 1, 3))


def test_target_only_points_keeps_targets():
    x = make_batch(seed=6)
    pts = target_only_points(x["points"])
    assert pts.shape == x["points"].shape
    assert torch.all(pts[..., 3] == 0.0)
    for b in range(B):
        targets = x["points"][b][x["points"][b, :, 3] == 0.0]
        assert (pts[b, :, None] == targets[None]).all(-1).any(-1).all()
    obstacles = x["points"].clone()
    obstacles[..., 3] = 1.0
    assert torch.equal(target_only_points(obstacles), obstacles)


def _policy_step(config, x):
    enc, policy = PlanEncoder(config), PlanConditionedPolicy(config)
    obs = Observation.of(x)

    def loss():
        z = enc(x["points"], x["ee_from_plan"], x["plan_length"])
        action, goal = policy(obs, z)[:2]
        return pose_loss(action, x["action"]) + pose_loss(goal, x["goal"])

    return [enc, policy], loss


def _sampler_step(config, x):
    sampler = PlanSampler(config)
    z = torch.randn(B, config.z_dim, generator=torch.Generator().manual_seed(7))

    def loss():
        recon, mu, logvar = sampler(Observation.of(x), z)
        total, parts = vae_loss(recon, z, mu, logvar)
        assert set(parts) == {"recon", "kl"}
        return total

    return [sampler], loss


def _critic_step(config, x):
    critic = PlanCritic(config)
    z = torch.randn(B, config.z_dim, generator=torch.Generator().manual_seed(8))
    y = critic_target(
        torch.tensor([0.0, 1.0]),
        torch.tensor([False, True]),
        torch.tensor([0.5, 0.0]),
        torch.tensor([0.3, 1.0]),
    )

    def loss():
        q1, q2 = critic(Observation.of(x), z)
        return F.mse_loss(q1, y) + F.mse_loss(q2, y)

    return [critic], loss


def _classifier_step(config, x):
    classifier = OptionClassifier(config)

    def loss():
        logits = classifier(Observation.of(x))
        return option_loss(logits, torch.tensor([1.0, 0.0]), torch.tensor([True, True]))

    return [classifier], loss


def _single_object_step(config, x):
    policy = SingleObjectPolicy(config)

    def loss():
        return pose_loss(policy(Observation.of(x)).action, x["action"])

    return [policy], loss


@pytest.mark.parametrize(
    "build",
    [_policy_step, _sampler_step, _critic_step, _classifier_step, _single_object_step],
    ids=["policy+plan_encoder", "sampler", "critic", "option_classifier", "single_object"],
)
def test_one_adam_step_changes_parameters(config, build):
    torch.manual_seed(0)
    x = make_batch(seed=9)
    nets, loss_fn = build(config, x)
    params = [p for net in nets for p in net.parameters()]
    before = [p.detach().clone() for p in params]
    opt = torch.optim.Adam(params, lr=1e-3)
    loss = loss_fn()
    assert torch.isfinite(loss)
    opt.zero_grad()
    loss.backward()
    grads = [p.grad for p in params]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    with_grad = [i for i, g in enumerate(grads) if g.abs().sum() > 0]
    assert len(with_grad) >= 0.9 * len(params)
    # The gradient reaches the first PointNet layer of every network.
    for net in nets:
        first = next(net.parameters())
        assert first.grad.abs().sum() > 0
    opt.step()
    for i in with_grad:
        assert not torch.equal(params[i], before[i])
    assert torch.isfinite(loss_fn())


# --- losses --------------------------------------------------------------------------------


def test_rotvec_to_matrix_is_a_rotation():
    gen = torch.Generator().manual_seed(10)
    r = torch.randn(16, 3, generator=gen, dtype=torch.float64)
    r = torch.cat([r, torch.zeros(1, 3, dtype=torch.float64), 1e-5 * r[:1]])
    m = rotvec_to_matrix(r)
    eye = torch.eye(3, dtype=torch.float64).expand_as(m)
    torch.testing.assert_close(m @ m.transpose(-1, -2), eye)
    torch.testing.assert_close(torch.linalg.det(m), torch.ones(len(r), dtype=torch.float64))
    for i in range(len(r)):
        if r[i].norm() < math.pi:
            np.testing.assert_allclose(rotation_vector(m[i].numpy()), r[i].numpy(), atol=1e-6)
    zero = torch.zeros(1, 3, requires_grad=True)
    rotvec_to_matrix(zero).sum().backward()
    assert torch.isfinite(zero.grad).all()
    pose = torch.cat([torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64), r[:1]], dim=-1)
    t = pose6_to_matrix(pose)
    assert t.shape == (1, 4, 4)
    torch.testing.assert_close(t[0, :3, 3], pose[0, :3])
    torch.testing.assert_close(t[0, :3, :3], m[0])
    torch.testing.assert_close(t[0, 3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))


def test_pose_loss_is_zero_for_equal_poses():
    gen = torch.Generator().manual_seed(11)
    pose = torch.randn(8, 6, generator=gen)
    assert pose_loss(pose, pose.clone()).item() == 0.0
    assert pose_loss(torch.zeros(1, 6), torch.zeros(1, 6)).item() == 0.0
    points = panda_gripper_points()
    assert points.shape == (7, 3)
    assert pose_loss(pose, pose.clone(), gripper_points=points[:3]).item() == 0.0


def test_pose_loss_grows_with_translation_and_rotation_error():
    target = torch.zeros(1, 6)
    steps = torch.linspace(0.0, 0.2, 11)
    trans = [pose_loss(torch.tensor([[d, 0.0, 0.0, 0.0, 0.0, 0.0]]), target) for d in steps]
    assert all(b > a for a, b in zip(trans, trans[1:], strict=False))
    torch.testing.assert_close(torch.stack(trans), steps)  # every point moves d along x
    angles = torch.linspace(0.0, math.pi / 2, 16)
    for axis in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 2.0, 3.0]):
        a = torch.tensor(axis) / torch.tensor(axis).norm()
        rot = [pose_loss(torch.cat([torch.zeros(3), t * a])[None], target) for t in angles]
        assert all(b > a for a, b in zip(rot, rot[1:], strict=False)), axis
    # Around a non-identity target too.
    base = torch.tensor([[0.05, -0.02, 0.3, 0.4, -0.2, 0.1]])
    errs = [pose_loss(base + torch.tensor([[0, 0, 0, t, 0, 0]]), base) for t in (0.0, 0.1, 0.3)]
    assert errs[0] == 0.0 and errs[1] < errs[2]


def test_rotation_loss_reads_the_turn_alone_and_weighs_every_axis_alike():
    target = torch.tensor([[0.01, 0.02, 0.03, 0.1, -0.2, 0.05]])
    assert rotation_loss(target, target.clone()).item() == 0.0
    moved = target + torch.tensor([[0.04, -0.03, 0.02, 0.0, 0.0, 0.0]])
    assert rotation_loss(moved, target).item() == 0.0  # translation is the point loss's
    for axis in range(3):
        turned = target.clone()
        turned[0, 3 + axis] += 0.2
        torch.testing.assert_close(rotation_loss(turned, target), torch.tensor(0.2))
    # The point loss it complements: a turn about the approach axis (z) costs far less there
    # than the same turn about x, the weakness this term is for.
    about = [
        pose_loss(torch.tensor([[0, 0, 0, *v]]), torch.zeros(1, 6))
        for v in ([0.2, 0, 0], [0, 0, 0.2])
    ]
    assert about[1] < 0.5 * about[0]


def test_pose_loss_has_gradients():
    pred = torch.zeros(2, 6, requires_grad=True)
    pose_loss(pred, torch.tensor([[0.01, 0, 0, 0.1, 0, 0], [0, 0.02, 0, 0, 0.2, 0]])).backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


def test_vae_loss_parts():
    z = torch.randn(4, 8)
    total, parts = vae_loss(z.clone(), z, torch.zeros(4, 2), torch.zeros(4, 2))
    assert total.item() == 0.0 and parts["kl"].item() == 0.0
    mu, logvar = torch.ones(4, 2), torch.zeros(4, 2)
    total, parts = vae_loss(z + 1.0, z, mu, logvar, kl_weight=0.5)
    torch.testing.assert_close(parts["recon"], torch.tensor(8.0))
    torch.testing.assert_close(parts["kl"], torch.tensor(1.0))  # 0.5 * |mu|^2
    torch.testing.assert_close(total, torch.tensor(8.5))


def test_vae_loss_with_a_learned_prior_fits_the_prior_and_leaves_the_elbo_alone():
    z = torch.randn(4, 8)
    mu = torch.full((4, 2), 1.0, requires_grad=True)
    logvar = torch.zeros(4, 2, requires_grad=True)
    elbo, plain = vae_loss(z + 1.0, z, mu, logvar, kl_weight=0.5)
    # The prior where the posterior is: nothing to fit, and the ELBO as without a prior.
    total, parts = vae_loss(
        z + 1.0, z, mu, logvar, kl_weight=0.5, prior=(torch.ones(4, 2), torch.zeros(4, 2))
    )
    assert parts["prior_fit"].item() == 0.0
    torch.testing.assert_close(total, elbo)
    torch.testing.assert_close(parts["kl"], plain["kl"])
    # A prior at 0 with variance e: KL(q || p) per dim 0.5 * (1 + (1 + 1) / e - 1) = 1 / e.
    p_mean = torch.zeros(4, 2, requires_grad=True)
    p_logvar = torch.ones(4, 2, requires_grad=True)
    total, parts = vae_loss(z, z, mu, logvar, kl_weight=0.5, prior=(p_mean, p_logvar))
    torch.testing.assert_close(parts["prior_fit"], torch.tensor(2.0 / math.e))
    torch.testing.assert_close(parts["kl"], torch.tensor(1.0))  # against N(0, I), as before
    torch.testing.assert_close(total, torch.tensor(0.5 * 1.0 + 2.0 / math.e))
    # The posterior feels only the ELBO's KL toward N(0, I); the prior moves toward the
    # posterior.
    total.backward()
    torch.testing.assert_close(mu.grad, torch.full((4, 2), 0.5 * 1.0 / 4))
    torch.testing.assert_close(p_mean.grad, torch.full((4, 2), -(1 / math.e) / 4))
    assert (p_logvar.grad != 0).all()


def test_a_learned_prior_centres_the_draws_and_leaves_the_standard_sampler_as_it_was(config):
    torch.manual_seed(0)
    x = make_batch()
    obs = Observation.of(x)
    standard = PlanSampler(config)
    assert standard.prior is None
    assert not any(k.startswith("prior") for k in standard.state_dict())
    learned = PlanSampler(dataclasses.replace(config, sampler_learned_prior=True))
    assert any(k.startswith("prior.") for k in learned.state_dict())
    with torch.no_grad():
        state = learned.encode_state(obs)
        mean, logvar = learned.prior_params(state)
        assert mean.shape == logvar.shape == (B, config.latent_dim)
        assert mean.abs().sum() > 0  # the head's own mean, not 0
        at_mean = learned.sample_from_state(state, 3, torch.Generator().manual_seed(0), 0.0)
        torch.testing.assert_close(
            at_mean, learned.decode_prior_mean(state)[:, None].expand_as(at_mean)
        )
        eps = torch.randn((B, 3, config.latent_dim), generator=torch.Generator().manual_seed(0))
        c = mean[:, None] + 0.5 * eps * (0.5 * logvar).exp()[:, None]
        half = learned.sample_from_state(state, 3, torch.Generator().manual_seed(0), 0.5)
        torch.testing.assert_close(half, learned.decode(state, c))
        recon, mu, post_logvar, prior = learned.reconstruct(obs, torch.randn(B, config.z_dim))
        torch.testing.assert_close(prior[0], mean)
        torch.testing.assert_close(prior[1], logvar)
        assert recon.shape == (B, config.z_dim)
        assert standard.reconstruct(obs, torch.randn(B, config.z_dim))[3] is None


def test_the_prior_fit_trains_the_state_encoder_only_with_sampler_prior_grad(config):
    x = make_batch()
    obs = Observation.of(x)
    z = torch.randn(B, config.z_dim)
    grads = {}
    for flag in (False, True):
        torch.manual_seed(0)
        sampler = PlanSampler(
            dataclasses.replace(config, sampler_learned_prior=True, sampler_prior_grad=flag)
        )
        _, mu, logvar, (p_mean, p_logvar) = sampler.reconstruct(obs, z)
        fit = gaussian_kl(mu.detach(), logvar.detach(), p_mean, p_logvar).sum()
        fit.backward()
        grads[flag] = [p.grad for p in sampler.encoder.parameters()]
        assert all(p.grad is not None for p in sampler.prior.parameters())
    assert all(g is None for g in grads[False])  # detached: the fit leaves the features be
    assert any(g is not None and g.abs().sum() > 0 for g in grads[True])


def test_critic_target_matches_a_hand_computed_case():
    gamma = 0.9
    reward = torch.tensor([0.0, 1.0, 0.0])
    done = torch.tensor([False, True, False])
    next_q = torch.tensor([2.0, 5.0, -1.0], requires_grad=True)
    mc = discounted_final_reward(torch.tensor([1.0, 1.0, 0.0]), torch.tensor([2, 0, 4]), gamma)
    torch.testing.assert_close(mc, torch.tensor([0.81, 1.0, 0.0]))
    y = critic_target(reward, done, next_q, mc, gamma=gamma)
    # 0.5 * (0 + 0.9 * 2) + 0.5 * 0.81; 0.5 * 1 + 0.5 * 1; 0.5 * (0.9 * -1) + 0.
    torch.testing.assert_close(y, torch.tensor([1.305, 1.0, -0.45]))
    assert not y.requires_grad


def test_option_loss_ignores_masked_out_steps():
    logits = torch.tensor([2.0, -1.0, 0.5, 3.0], requires_grad=True)
    labels = torch.tensor([1.0, 0.0, 1.0, 0.0])
    mask = torch.tensor([False, True, True, False])
    loss = option_loss(logits, labels, mask)
    expected = F.binary_cross_entropy_with_logits(logits[1:3], labels[1:3])
    torch.testing.assert_close(loss, expected)
    other_logits = torch.tensor([float("nan"), -1.0, 0.5, -7.0])
    other_labels = torch.tensor([0.0, 0.0, 1.0, 1.0])
    torch.testing.assert_close(option_loss(other_logits, other_labels, mask), expected)
    loss.backward()
    assert logits.grad[0] == 0.0 and logits.grad[3] == 0.0 and logits.grad[1] != 0.0
    assert option_loss(logits, labels, torch.zeros(4, dtype=torch.bool)).item() == 0.0


def test_hcg_imports_without_torch():
    code = "import sys; sys.modules['torch'] = None; import hcg, hcg.data, hcg.poses"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
