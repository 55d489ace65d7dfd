"""The training pieces that need no server: plan resampling, Monte-Carlo targets, the replay
ring, the metrics log's resume truncation, and the agent's replanning and option switch on
synthetic observations."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_hand_geometry import DOCUMENTED_HAND  # noqa: E402  (hcg_core's hand)

from hcg.agent.agent import Agent  # noqa: E402
from hcg.agent.imagine import imagine_latent_plans  # noqa: E402
from hcg.config import load  # noqa: E402
from hcg.models.losses import pose6_to_matrix  # noqa: E402
from hcg.models.networks import seeded_networks  # noqa: E402
from hcg.models.observation import Observation  # noqa: E402
from hcg.models.plan_encoder import resample_plan  # noqa: E402
from hcg.train.batches import ExpertSteps, split_episodes  # noqa: E402
from hcg.train.replay import Replay, episode_targets  # noqa: E402
from hcg.train.runlog import RunLog  # noqa: E402


def poses(n: int) -> np.ndarray:
    out = np.broadcast_to(np.eye(4, dtype=np.float32), (n, 4, 4)).copy()
    out[:, 0, 3] = np.arange(n)  # pose k sits at x = k
    return out


def test_resample_plan_keeps_first_and_grasp():
    frames, length = resample_plan(poses(30), 30, 12)
    assert length == 12 and frames[0, 0, 3] == 0 and frames[11, 0, 3] == 29
    assert np.all(np.diff(frames[:12, 0, 3]) > 0)
    frames, length = resample_plan(poses(5), 5, 12)
    assert length == 5 and np.allclose(frames[5:], np.eye(4))
    frames, length = resample_plan(poses(3), 0, 12)
    assert length == 0 and np.allclose(frames, np.eye(4))


def blank_steps(points, episode, step, plan_length) -> ExpertSteps:
    """Expert steps with these clouds and episode bookkeeping, every label zero (plans of 3
    identity poses)."""
    n = len(points)
    return ExpertSteps(
        points=points,
        joints=torch.zeros(n, 9),
        remaining=torch.zeros(n, dtype=torch.int64),
        action=torch.zeros(n, 6),
        executed=torch.zeros(n, 6),
        goal=torch.zeros(n, 6),
        grasp=torch.zeros(n),
        steps_to_go=torch.zeros(n),
        ee_from_plan=torch.eye(4).expand(n, 3, 4, 4).clone(),
        plan_length=plan_length,
        episode=episode,
        step=step,
    )


def test_held_latents_come_from_earlier_steps_of_the_same_episode():
    # Episodes of 5, 30 and 12 steps; the policy's plan encoder reads a step up to 11 before.
    lengths = [5, 30, 12]
    n = sum(lengths)
    episode = torch.cat([torch.full((k,), i) for i, k in enumerate(lengths)])
    step = torch.cat([torch.arange(k) for k in lengths])
    points = torch.arange(n, dtype=torch.float32)[:, None, None].expand(n, 8, 4).clone()
    steps = blank_steps(points, episode, step, plan_length=torch.arange(n))
    train, val = split_episodes(steps, 1 / 3, seed=0)
    g = torch.Generator().manual_seed(0)
    for part in (train, val):
        idx = torch.arange(len(part)).repeat(20)
        src = part.earlier(idx, 11, g)
        assert torch.equal(part.episode[src], part.episode[idx])
        lag = part.step[idx] - part.step[src]
        assert lag.min() == 0 and lag.max() <= 11
        b = part.batch(idx, torch.device("cpu"), src)
        # The plan encoder's inputs are the earlier step's; the policy's are the step's own.
        assert torch.equal(b["plan_length"], part.plan_length[src])
        assert torch.equal(b["plan_points"][:, 0, 0], part.points[src][:, 0, 0])
        assert torch.equal(b["points"], part.points[idx])
        # The sampler encodes the state where the agent replanned: the earlier step's.
        assert torch.equal(b["plan_joints"], part.joints[src])
        assert torch.equal(b["plan_remaining"], part.remaining[src])
        assert (lag > 0).any() and (lag <= part.step[idx]).all()


def test_a_held_latent_comes_with_the_hand_motion_since_it_was_chosen():
    # One episode of 6 steps, each commanding 1 cm along x and a tenth of a radian about z.
    n = 6
    steps = blank_steps(
        torch.zeros(n, 8, 4), torch.zeros(n, dtype=torch.int64), torch.arange(n), torch.ones(n)
    )
    steps.executed[:, 0], steps.executed[:, 5] = 0.01, 0.1
    idx, start = torch.tensor([4, 4, 2, 5]), torch.tensor([4, 1, 0, 0])
    motion = steps.hand_motion(start, idx)
    want = np.eye(4)
    for lag, got in zip((idx - start).tolist(), motion.numpy(), strict=True):
        pose = np.eye(4)
        for _ in range(lag):  # each step moves in the frame the previous one reached
            c, s = np.cos(0.1), np.sin(0.1)
            step = np.array([[c, -s, 0, 0.01], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
            pose = pose @ step
        np.testing.assert_allclose(got, pose, atol=1e-6)
    assert torch.equal(motion[0], torch.eye(4)) and not np.allclose(motion[1].numpy(), want)
    # A batch carries it: identity without a held latent, the composition with one.
    b = steps.batch(idx, torch.device("cpu"), start)
    torch.testing.assert_close(b["latent_from_ee"], motion)
    assert torch.equal(
        steps.batch(idx, torch.device("cpu"))["latent_from_ee"], torch.eye(4).expand(4, 4, 4)
    )


def test_the_agent_composes_its_actions_since_each_latent(monkeypatch):
    config = load("cpu-small", ["online.replan_every=3", "online.option_threshold=2.0"])
    nets = seeded_networks(config.model_config(), 0).eval()
    agent = Agent(nets, "hcg", config, 2, torch.device("cpu"), seed=1)
    agent.reset(np.ones(2, bool))
    motion = np.eye(4)
    for t in range(4):
        actions, _ = agent.act(synthetic_obs(2, seed=t), {}, env=None)
        if t % 3 == 0:
            motion = np.eye(4)  # a new latent on this step: the hand has not moved since
        motion = motion @ pose6_to_matrix(torch.as_tensor(actions[0], dtype=torch.float64)).numpy()
        np.testing.assert_allclose(agent.latent_from_ee[0], motion, atol=1e-5)
    agent.reset(np.array([True, False]))
    assert np.array_equal(agent.latent_from_ee[0], np.eye(4))
    assert not np.allclose(agent.latent_from_ee[1], np.eye(4))


def test_networks_of_an_older_layout_are_refused_with_what_to_do(tmp_path):
    import dataclasses

    from hcg.models.networks import load_networks, save_networks

    config = load("cpu-small").model_config()
    flags = {"plan_poses": not config.plan_poses, "policy_odometry": not config.policy_odometry}
    older = dataclasses.replace(config, **flags)
    save_networks(seeded_networks(older, 0), tmp_path / "models.pt", {"policy": True})
    # The message names the layout asked for: the preset and its model options.
    wanted = "another layout than this hcg's cpu_small preset with sampler_learned_prior=True"
    with pytest.raises(ValueError, match=wanted):
        load_networks(config, tmp_path / "models.pt", torch.device("cpu"))
    # The run's model_options (what the message says to add to its config.json) give that
    # layout back.
    again = load("cpu-small", [f"model_options.{k}={json.dumps(v)}" for k, v in flags.items()])
    again = again.model_config()
    assert again == older
    nets, trained = load_networks(again, tmp_path / "models.pt", torch.device("cpu"))
    assert trained == {"policy": True}
    with pytest.raises(ValueError, match="unknown model option 'plan_pose'"):
        load("cpu-small", ['model_options={"plan_pose": false}']).model_config()
    # Networks with the learned prior, asked for without it: the message says which option.
    standard = dataclasses.replace(config, sampler_learned_prior=False)
    save_networks(seeded_networks(config, 0), tmp_path / "prior.pt", {"policy": True})
    with pytest.raises(ValueError, match='"sampler_learned_prior": true or false'):
        load_networks(standard, tmp_path / "prior.pt", torch.device("cpu"))


def test_episode_targets_by_hand():
    t = episode_targets(np.array([0.0, 0.0, 1.0], np.float32), True, 0.9)
    np.testing.assert_allclose(t["mc_return"], [0.81, 0.9, 1.0], rtol=1e-6)
    np.testing.assert_array_equal(t["success"], [1.0, 1.0, 1.0])
    t = episode_targets(np.array([0.0, -1.0], np.float32), False, 0.5)
    np.testing.assert_allclose(t["mc_return"], [-0.5, -1.0])
    assert not t["success"].any()


def episode(n: int, value: float, switched_from: int | None = None) -> dict:
    switched = np.zeros(n, bool)
    if switched_from is not None:
        switched[switched_from:] = True
    return {
        "points": np.full((n, 8, 4), value, np.float32),
        "joints": np.zeros((n, 9), np.float32),
        "remaining": np.arange(n),
        "z": np.zeros((n, 4), np.float32),
        "reward": np.zeros(n, np.float32),
        "done": np.zeros(n, np.float32),
        "mc_return": np.zeros(n, np.float32),
        "next_points": np.zeros((n, 8, 4), np.float32),
        "next_joints": np.zeros((n, 9), np.float32),
        "next_remaining": np.arange(n),
        "switched": switched,
        "option_mask": switched.copy(),
        "success": np.zeros(n, np.float32),
    }


def test_replay_ring_and_filtered_sampling():
    replay = Replay(capacity=10, num_points=8, z_dim=4)
    rng = np.random.default_rng(0)
    assert replay.sample(4, rng, torch.device("cpu")) is None
    replay.add_episode(episode(6, 1.0))
    assert replay.sample(4, rng, torch.device("cpu"), where="option_mask") is None
    replay.add_episode(episode(6, 2.0, switched_from=4))  # wraps: 2 rows overwrite episode 1
    assert replay.size == 10 and replay.next == 2
    assert replay.count("option_mask") == 2
    batch = replay.sample(64, rng, torch.device("cpu"), where="option_mask")
    assert batch["option_mask"].all() and torch.all(batch["points"] == 2.0)
    assert batch["points"].dtype == torch.float32
    state = replay.state_dict()
    copy = Replay(capacity=10, num_points=8, z_dim=4)
    copy.load_state_dict(state)
    assert copy.size == 10 and np.array_equal(copy.data["points"], replay.data["points"])


def test_online_updates_from_the_replays_groups_equal_updates_that_sample_them():
    """The online learner's updates read the groups the replay sampled once per transition:
    the same indices as sampling them in every update, so the same critic and classifier, bit
    for bit."""
    from hcg.config import TrainConfig
    from hcg.models.networks import seeded_networks
    from hcg.models.sizes import HCGConfig
    from hcg.train.online import Learner, replay_groups

    torch.set_num_threads(1)
    config = TrainConfig()
    config.online.batch_size = 8
    model = HCGConfig.cpu_small()
    rng = np.random.default_rng(0)
    rows = episode(12, 0.0, switched_from=9)
    for key in ("points", "next_points"):
        cloud = rng.normal(0.0, 0.1, (12, 128, 4)).astype(np.float32)
        cloud[..., 3] = rng.random((12, 128)) < 0.7
        rows[key] = cloud
    rows["z"] = rng.normal(size=(12, model.z_dim)).astype(np.float32)
    rows["reward"][-1] = 1.0
    rows["success"][:] = 1.0
    results = []
    for cached in (False, True):
        nets = seeded_networks(model, 0)
        cpu = torch.device("cpu")
        size = replay_groups(nets, rows["points"][:1], cpu).shape[1] if cached else 0
        replay = Replay(capacity=32, num_points=128, z_dim=model.z_dim, group_size=size)
        episode_rows = dict(rows)
        if cached:
            episode_rows["groups"] = replay_groups(nets, rows["points"], cpu)
            episode_rows["next_groups"] = replay_groups(nets, rows["next_points"], cpu)
        replay.add_episode(episode_rows)
        learner = Learner(nets, config, cpu)
        draws = np.random.default_rng(1)
        torch.manual_seed(2)  # the sampler's draws for the critic's target
        logs = [learner.update(replay, draws) for _ in range(3)]
        results.append((logs, nets.critic.state_dict(), nets.classifier.state_dict()))
    (logs0, critic0, classifier0), (logs1, critic1, classifier1) = results
    assert logs0 == logs1 and "option_loss" in logs0[0] and "critic_loss" in logs0[0]
    for state0, state1 in ((critic0, critic1), (classifier0, classifier1)):
        assert all(torch.equal(state0[k], state1[k]) for k in state0)


def test_online_checkpoint_loads_with_weights_only(tmp_path):
    """What the online phase checkpoints (replay, the numpy RNG's state) loads with
    torch.load(weights_only=True), and the RNG carries on where it stopped."""
    from hcg.models.networks import load_checkpoint, save_atomic

    replay = Replay(capacity=10, num_points=8, z_dim=4)
    replay.add_episode(episode(6, 1.0))
    rng = np.random.default_rng(3)
    rng.random(5)
    # Into a folder not made yet (a run's checkpoints/ before its first phase wrote one).
    path = tmp_path / "checkpoints" / "c.pt"
    save_atomic({"replay": replay.state_dict(), "rng": rng.bit_generator.state}, path)
    ckpt = torch.load(path, weights_only=True)
    copy = Replay(capacity=10, num_points=8, z_dim=4)
    copy.load_state_dict(ckpt["replay"])
    for k in replay.data:
        assert np.array_equal(copy.data[k], replay.data[k]), k
    resumed = np.random.default_rng()
    resumed.bit_generator.state = load_checkpoint(path)["rng"]
    assert resumed.random() == rng.random()
    # A file with numpy objects in it is refused with a message, not run.
    torch.save({"rng": rng}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="older hcg"):
        load_checkpoint(tmp_path / "old.pt")


def test_runlog_truncates_a_resumed_phase(tmp_path):
    log = RunLog(tmp_path, tensorboard=False)
    for step in (10, 20, 30):
        log.log("offline/policy", step, loss=1.0 / step)
    log.log("offline/bc", 10, loss=float("nan"))
    log.truncate("offline/policy", 20)
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [(r["phase"], r["step"]) for r in records] == [
        ("offline/policy", 10),
        ("offline/policy", 20),
        ("offline/bc", 10),
    ]
    assert records[-1]["loss"] is None  # NaN is written as null, not as invalid JSON


def synthetic_obs(b: int, p: int = 128, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    points = rng.normal(0, 0.1, (b, p, 4)).astype(np.float32)
    points[..., 2] += 0.3
    points[..., 3] = (np.arange(p) >= p // 4).astype(np.float32)
    return {
        "points": points,
        "joints": rng.normal(0, 0.5, (b, 9)).astype(np.float32),
        "remaining": np.full((b, 1), 50, np.uint32),  # the env's (B, 1)
    }


def test_the_agent_reads_remaining_as_the_env_and_as_datasets_hold_it():
    """The env's ``remaining`` is (B, 1) since 0.4.0, datasets and replays keep (N,): the agent
    (whose critic reads the remaining time when it picks a plan) acts the same on both, bit for
    bit."""
    config = load("cpu-small")
    nets = seeded_networks(config.model_config(), 0).eval()
    acted = []
    for shape in ((2, 1), (2,)):
        obs = synthetic_obs(2)
        obs["remaining"] = np.array([50, 7], np.uint32).reshape(shape)
        agent = Agent(nets, "hcg", config, 2, torch.device("cpu"), seed=1)
        agent.reset(np.ones(2, bool))
        actions, grasp = agent.act(obs, {}, env=None)
        acted.append((actions, grasp, agent.z.clone()))
    (a0, g0, z0), (a1, g1, z1) = acted
    assert a0.tobytes() == a1.tobytes() and np.array_equal(g0, g1) and torch.equal(z0, z1)


def test_agent_replans_every_k_steps_and_switches():
    config = load(
        "cpu-small",
        ["online.replan_every=3", "online.option_threshold=2.0", "online.grasp_threshold=2.0"],
    )
    nets = seeded_networks(config.model_config(), 0).eval()
    agent = Agent(nets, "hcg", config, 2, torch.device("cpu"), seed=1)
    agent.reset(np.ones(2, bool))
    zs = []
    for t in range(7):
        actions, grasp = agent.act(synthetic_obs(2, seed=t), {}, env=None)
        assert actions.shape == (2, 6) and actions.dtype == np.float32 and not grasp.any()
        zs.append(agent.z.clone())
    changed = [not torch.equal(zs[t], zs[t - 1]) for t in range(1, 7)]
    assert changed == [False, False, True, False, False, True]  # new plans at t = 3 and 6
    # Only env 1 starts over: its step count restarts, env 0's goes on.
    agent.reset(np.array([False, True]))
    assert agent.t.tolist() == [7, 0]
    # A threshold below any probability switches to the single-object policy at once, inside
    # the option window (here: every plan step); outside it, never.
    obs = synthetic_obs(2)
    for window, switches in ((1000, True), (-1000, False)):
        config = load(
            "cpu-small", ["online.option_threshold=-1.0", f"online.option_window={window}"]
        )
        agent = Agent(nets, "hcg", config, 2, torch.device("cpu"))
        agent.reset(np.ones(2, bool))
        actions, grasp = agent.act(obs, {}, env=None)
        assert agent.switched.all() == switches and agent.switched.any() == switches
    config = load("cpu-small", ["online.option_threshold=-1.0", "online.option_window=1000"])
    agent = Agent(nets, "hcg", config, 2, torch.device("cpu"))
    agent.reset(np.ones(2, bool))
    actions, grasp = agent.act(obs, {}, env=None)
    with torch.no_grad():
        pts = torch.as_tensor(obs["points"])
        seen = Observation(pts, torch.as_tensor(obs["joints"]), torch.full((2,), 50))
        expected = nets.single(seen)
    np.testing.assert_allclose(actions, expected.action.numpy(), atol=1e-5)
    # The grasp request is the acting policy's own decision (sigmoid of its logit).
    assert np.array_equal(grasp, torch.sigmoid(expected.grasp_logit).numpy() > 0.5)
    always = load("cpu-small", ["online.grasp_threshold=-1.0"])
    _, grasp = Agent(nets, "bc", always, 2, torch.device("cpu")).act(obs, {}, env=None)
    assert grasp.all()
    # The goal rule grasps exactly where the predicted grasp pose is within grasp_goal_m of the
    # hand, whatever the logit says.
    with torch.no_grad():
        bc = nets.bc_policy(seen, nets.zero_z(2, torch.device("cpu")))
    reach = bc.goal[:, :3].norm(dim=1)
    cut = float(reach.mean())
    by_goal = load("cpu-small", ["online.grasp_threshold=2.0", f"online.grasp_goal_m={cut}"])
    _, grasp = Agent(nets, "bc", by_goal, 2, torch.device("cpu")).act(obs, {}, env=None)
    assert grasp.tolist() == (reach <= cut).tolist() and 0 < grasp.sum() < 2
    for bad in ("-0.01", "NaN", "near"):
        with pytest.raises(ValueError, match="online.grasp_goal_m"):
            Agent(nets, "bc", load("cpu-small", [f"online.grasp_goal_m={bad}"]), 2, "cpu")
    # Zero latent and BC never sample plans; envs outside `active` get zeros.
    agent = Agent(nets, "zero_latent", config, 2, torch.device("cpu"))
    agent.reset(np.ones(2, bool))
    actions, _ = agent.act(obs, {}, env=None, active=np.array([True, False]))
    assert torch.all(agent.z == 0) and np.all(actions[1] == 0) and np.any(actions[0] != 0)
    with pytest.raises(ValueError, match="unknown mode"):
        Agent(nets, "oracle", config, 2, torch.device("cpu"))


def test_imagined_latent_plans_shapes():
    config = load("cpu-small")
    nets = seeded_networks(config.model_config(), 0).eval()
    agent = Agent(nets, "hcg", config, 1, torch.device("cpu"))
    world_from_ee = np.eye(4)
    world_from_ee[:3, 3] = (0.4, 0.0, 0.5)
    tcp = DOCUMENTED_HAND.tcp_in_hand_m
    paths, goals, q, chosen = imagine_latent_plans(
        agent, synthetic_obs(1), world_from_ee, 0, 5, tcp_in_hand_m=tcp
    )
    n = config.online.num_latents
    assert paths.shape == (n, 6, 3) and goals.shape == (n, 4, 4) and q.shape == (n,)
    np.testing.assert_allclose(paths[:, 0], [[0.4, 0.0, 0.6034]] * n, atol=1e-5)
    assert 0 <= chosen < n and q[chosen] == q.max()


def test_eval_may_change_eval_settings_of_a_finished_run_but_nothing_trained(tmp_path):
    from argparse import Namespace

    from hcg.cli.training import run_config
    from hcg.eval.sets import set_plan

    run = tmp_path / "run"
    made, _ = run_config(Namespace(run=str(run), config="cpu-small", set=[], device="cpu"))
    saved = (run / "config.json").read_text()
    again = Namespace(run=str(run), config=None, set=["eval.envs=3"], device="cpu")
    config, _ = run_config(again, free=("eval", "threads"))
    assert config.eval.envs == 3 and made.eval.envs != 3
    assert (run / "config.json").read_text() == saved  # the override is not saved
    # Training commands keep refusing any change, and eval refuses a change to training.
    with pytest.raises(ValueError, match="another config"):
        run_config(again)
    trained = Namespace(run=str(run), config=None, set=["offline.policy_steps=7"], device="cpu")
    with pytest.raises(ValueError, match="only eval, threads may change"):
        run_config(trained, free=("eval", "threads"))
    # household_rows picks the household set's rows; empty means the test set's.
    assert set_plan(config, "household").rows == tuple(config.eval.household_rows)
    config.eval.household_rows = ()
    assert set_plan(config, "household").rows == set_plan(config, "test").rows


def test_training_batches_carry_the_groups_of_their_own_steps():
    from hcg.models.pointnet2 import sample_groups, unpack_groups
    from hcg.models.policies import target_only_points
    from hcg.models.sizes import HCGConfig
    from hcg.train.batches import with_groups

    config = HCGConfig.cpu_small().encoder
    gen = torch.Generator().manual_seed(0)
    n = 24
    points = torch.rand(n, 128, 4, generator=gen) * 0.2
    points[..., 3] = (torch.rand(n, 128, generator=gen) < 0.6).float()
    steps = blank_steps(
        points, torch.arange(n) // 6, torch.arange(n) % 6, torch.ones(n, dtype=torch.int64)
    )
    for target_only in (False, True):
        cached = with_groups(steps, config, target_only=target_only, chunk=5)
        idx, src = torch.tensor([3, 7, 20]), torch.tensor([1, 6, 19])
        b = cached.subset(torch.arange(n)).batch(idx, torch.device("cpu"), src)
        for key, rows in (("groups", idx), ("plan_groups", src)):
            cloud = points[rows]
            cloud = target_only_points(cloud) if target_only else cloud
            expected = sample_groups(config, cloud[..., :3])
            got = unpack_groups(config, b[key], 128)
            assert all(
                torch.equal(x, y)
                for e, g in zip(expected, got, strict=True)
                for x, y in zip(e, g, strict=True)
            )
    assert "groups" not in steps.batch(idx, torch.device("cpu"))


def test_grouping_cache_returns_what_sampling_returns_and_tells_clouds_apart(tmp_path):
    """``with_groups``' cache: a second load reads every chunk's groups instead of sampling,
    the same tensors; changed clouds or another encoder are sampled anew."""
    from hcg.models.sizes import HCGConfig
    from hcg.train.batches import with_groups

    config = HCGConfig.cpu_small().encoder
    gen = torch.Generator().manual_seed(1)
    n = 12
    points = torch.rand(n, 128, 4, generator=gen) * 0.2
    steps = blank_steps(
        points, torch.arange(n) // 4, torch.arange(n) % 4, torch.ones(n, dtype=torch.int64)
    )
    fresh = with_groups(steps, config, chunk=5).groups
    cache = tmp_path / "groups"
    first = with_groups(steps, config, chunk=5, cache=cache).groups
    entries = sorted(cache.iterdir())
    assert len(entries) == 3 and torch.equal(first, fresh)
    stamps = [e.stat().st_mtime_ns for e in entries]
    again = with_groups(steps, config, chunk=5, cache=cache).groups
    assert torch.equal(again, fresh)
    assert [e.stat().st_mtime_ns for e in sorted(cache.iterdir())] == stamps  # read, not redone
    moved = points.clone()
    moved[7, 3, 0] += 0.05  # one point of the second chunk
    other = blank_steps(
        moved, torch.arange(n) // 4, torch.arange(n) % 4, torch.ones(n, dtype=torch.int64)
    )
    assert torch.equal(
        with_groups(other, config, chunk=5, cache=cache).groups,
        with_groups(other, config, chunk=5).groups,
    )
    assert len(list(cache.iterdir())) == 4
    paper = HCGConfig.paper().encoder
    assert torch.equal(
        with_groups(steps, paper, chunk=5, cache=cache).groups,
        with_groups(steps, paper, chunk=5).groups,
    )
