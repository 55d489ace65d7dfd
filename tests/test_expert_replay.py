"""The online stage's demonstration replay (``online.expert_fraction``,
``hcg.train.expert_replay``) on real expert episodes collected from the real server: its
latents are the frozen plan encoder's embeddings of the stored plans, the learner's critic
batches hold the configured share of its steps, a fraction of 0 leaves the updates as they
were, and a resumed online stage builds the same replay."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from hcg import config as cfg
from hcg.data import ExpertDataset
from hcg.data.collect import collect
from hcg.models.networks import save_networks, seeded_networks
from hcg.models.plan_encoder import resample_plan
from hcg.train.expert_replay import build_expert_replay, episode_rows, expert_folders
from hcg.train.online import Learner, OnlineLearning, replay_groups
from hcg.train.replay import Replay, episode_targets, stored_cloud

CPU = torch.device("cpu")
TINY = [
    "online.batch_size=16",
    "online.expert_fraction=0.25",
    "online.warmup_steps=1000000",  # the resume test's advance writes a checkpoint, no update
    "online.checkpoint_every=10",
    "dagger.rounds=1",
]


@pytest.fixture(scope="module")
def run(server, tmp_path_factory):
    """A run folder: config.json, untrained networks (policies marked trained), 3 clutter
    expert episodes, and the same folder again as the run's DAgger round 1."""
    run = tmp_path_factory.mktemp("expert-replay")
    config = cfg.load("cpu-small", TINY)
    config.save(run / "config.json")
    nets = seeded_networks(config.model_config(), config.seed)
    save_networks(nets, run / "models.pt", {"policy": True, "single": True, "bc": True})
    collect(
        server.address,
        run / "data" / "clutter",
        scenes=3,
        seed=0,
        options=config.scene_options(obstacles=(3, 3)),
        rollout={"perturb_probability": 0.0, "noise_seed": 0},
        envs=3,
        progress=False,
    )
    shutil.copytree(run / "data" / "clutter", run / "data" / "dagger_clutter_r1")
    return run


def config_of(run, *overrides: str):
    torch.set_num_threads(1)
    return cfg.load(run / "config.json", list(overrides))


def test_the_demonstration_replay_holds_each_stored_step_with_its_plans_latent(run):
    config = config_of(run)
    folders = expert_folders(run, config)
    assert folders == [run / "data" / "clutter", run / "data" / "dagger_clutter_r1"]
    nets = seeded_networks(config.model_config(), config.seed)
    replay = build_expert_replay(nets, folders, config, CPU)
    dataset = ExpertDataset(folders[0])
    episodes = sorted(dataset.episodes(), key=lambda e: int(e["scene_seed"]))
    steps = sum(len(e["reward"]) for e in episodes)
    assert steps > 0 and replay.size == 2 * steps  # every step has a plan here, both folders
    # A step in the middle of the second episode, embedded alone as the agent embeds a plan.
    ep, t = episodes[1], len(episodes[1]["reward"]) // 2
    row = len(episodes[0]["reward"]) + t
    frame, length = resample_plan(
        ep["ee_from_plan"][t], int(ep["plan_length"][t]), config.offline.plan_steps
    )
    with torch.no_grad():
        z = nets.plan_encoder(
            torch.as_tensor(ep["points"][t : t + 1]),
            torch.as_tensor(frame[None]),
            torch.as_tensor([length]),
        )[0]
    assert torch.allclose(torch.as_tensor(replay.data["z"][row]), z, atol=1e-5)
    data = {k: v[: replay.size] for k, v in replay.data.items()}
    assert np.array_equal(data["points"][row], stored_cloud(ep["points"][t]).astype(np.float16))
    assert np.array_equal(data["next_points"][row], data["points"][row + 1])
    assert data["remaining"][row] == ep["remaining"][t] and data["reward"][row] == ep["reward"][t]
    targets = episode_targets(ep["reward"], ep["termination"] == "success", config.online.gamma)
    assert data["mc_return"][row] == targets["mc_return"][t]
    assert data["success"][row] == targets["success"][t]
    ends = np.cumsum([len(e["reward"]) for e in episodes]) - 1
    assert data["done"][ends].all() and data["done"][:steps].sum() == len(episodes)
    assert not data["switched"].any() and not data["option_mask"].any()
    # The second folder's steps are the first's again, in the same order.
    assert np.array_equal(data["z"][:steps], data["z"][steps:])


def test_steps_without_a_plan_keep_the_last_plans_latent(run):
    """A plan-less step follows the episode's last earlier plan; leading ones are left out."""
    config = config_of(run)
    nets = seeded_networks(config.model_config(), config.seed)
    ep = dict(ExpertDataset(run / "data" / "clutter").episode(0))
    n = len(ep["reward"])
    full = episode_rows(nets, ep, config.offline.plan_steps, 0.99, CPU)
    ep["plan_length"] = ep["plan_length"].copy()
    ep["plan_length"][[0, 3]] = 0
    cut = episode_rows(nets, ep, config.offline.plan_steps, 0.99, CPU)
    assert len(cut["reward"]) == n - 1 and list(cut["step"]) == list(range(1, n))
    assert np.array_equal(cut["z"][2], cut["z"][1])  # step 3 keeps step 2's latent
    assert np.allclose(cut["z"][1], full["z"][2], atol=1e-5)
    assert np.allclose(cut["z"][3:], full["z"][4:], atol=1e-5)
    assert np.array_equal(cut["mc_return"], full["mc_return"][1:])


def online_replay(run, config, nets, group_size: int, marker: int) -> Replay:
    """An online replay of one real episode's steps, each with ``remaining`` = ``marker``."""
    ep = ExpertDataset(run / "data" / "clutter").episode(1)
    rows = episode_rows(nets, ep, config.offline.plan_steps, config.online.gamma, CPU)
    rows.pop("step")
    rows["remaining"] = np.full(len(rows["reward"]), marker)
    if group_size:
        rows["groups"] = replay_groups(nets, rows["points"], CPU)
        rows["next_groups"] = replay_groups(nets, rows["next_points"], CPU)
    replay = Replay(64, config.collect.num_points, config.model_config().z_dim, group_size)
    replay.add_episode(rows)
    return replay


@pytest.mark.parametrize("fraction,rows", [(0.25, 4), (0.5, 8), (1.0, 16)])
def test_the_learners_batches_hold_the_configured_share_of_expert_steps(run, fraction, rows):
    config = config_of(run, f"online.expert_fraction={fraction}")
    learning = OnlineLearning(run, config, CPU, progress=False)
    learning.close()
    nets, expert = learning.nets, learning.expert_replay
    marker = 999  # no stored step has this many steps left
    replay = online_replay(run, config, nets, learning.group_size, marker)
    learner = learning.learner
    assert learner.expert_rows == rows
    rng = np.random.default_rng(0)
    for _ in range(5):
        b, is_expert = learner.batch(replay, rng, expert)
        assert len(b["z"]) == config.online.batch_size and int(is_expert.sum()) == rows
        assert torch.equal(b["remaining"] != marker, is_expert)  # the marker counts the rows
        # The expert rows are the demonstration replay's own transitions.
        stored = torch.as_tensor(expert.data["z"][: expert.size])
        assert all((stored == z).all(dim=1).any() for z in b["z"][is_expert])
    out = learner.update(replay, rng, expert)
    assert out["expert_share"] == rows / config.online.batch_size
    assert ("q_online" in out) == (rows < config.online.batch_size) and "q_expert" in out


def test_a_fraction_of_0_leaves_the_updates_unchanged(run):
    """With ``expert_fraction`` 0 no demonstration replay is built, and an update given one
    anyway draws the same batch as today's: the same logs and the same tensors."""
    config = config_of(run, "online.expert_fraction=0")
    assert OnlineLearning(run, config, CPU, progress=False).expert_replay is None
    expert = build_expert_replay(
        seeded_networks(config.model_config(), config.seed),
        expert_folders(run, config),
        config,
        CPU,
    )
    results = []
    for given in (None, expert):
        nets = seeded_networks(config.model_config(), config.seed)
        replay = online_replay(run, config, nets, 0, 5)
        learner = Learner(nets, config, CPU)
        rng = np.random.default_rng(1)
        torch.manual_seed(2)
        logs = [learner.update(replay, rng, given) for _ in range(3)]
        results.append((logs, nets.critic.state_dict(), rng.random()))
    (logs0, critic0, draw0), (logs1, critic1, draw1) = results
    assert logs0 == logs1 and "expert_share" not in logs0[0] and draw0 == draw1
    assert all(torch.equal(critic0[k], critic1[k]) for k in critic0)


def test_a_resumed_online_stage_builds_the_same_demonstration_replay(run, tmp_path):
    """Rebuilt from the same folders on a resume (not checkpointed): every array equal; with
    a cap, the same whole episodes are chosen."""
    work = tmp_path / "run"
    shutil.copytree(run, work)
    config = config_of(work, "online.expert_replay_size=40")
    first = OnlineLearning(work, config, CPU, progress=False)
    assert 0 < first.expert_replay.size <= 40
    first.advance(config.online.checkpoint_every)  # writes the checkpoint
    first.close()
    assert first.ckpt_path.exists()
    resumed = OnlineLearning(work, config, CPU, progress=False)
    resumed.close()
    assert resumed.env_steps == config.online.checkpoint_every  # it resumed
    a, b = first.expert_replay, resumed.expert_replay
    assert (a.size, a.capacity) == (b.size, b.capacity)
    for k in a.data:
        assert np.array_equal(a.data[k], b.data[k]), k


def test_a_missing_expert_dataset_is_named(run, tmp_path):
    config = config_of(run)
    with pytest.raises(ValueError, match="no expert dataset at .*train online --data"):
        expert_folders(run, config, tmp_path / "nothing")
