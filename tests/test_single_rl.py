"""``python -m hcg train single-rl``: the single-object policy fine-tuned by TD3 with a BC term
against the real server. The stage trains the single policy alone (every other network as it
was), keeps its critic in its own checkpoint, logs, and gives the same tensors on a second
call; the actions it stores are the noisy ones it sent, and replayed on the same scene they
give the same episode; with no RL term the critic cannot steer the actor, with one it does;
bad arguments and folders are refused before anything runs."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

import hcg
from hcg import config as cfg
from hcg import seeds
from hcg.agent.agent import Agent
from hcg.data.collect import collect
from hcg.envs.vector import HcgVectorEnv
from hcg.models.critic import ActionCritic
from hcg.models.networks import (
    NAMES,
    load_checkpoint,
    load_networks,
    save_networks,
    seeded_networks,
)
from hcg.train.replay import Replay
from hcg.train.single_rl import (
    FIELDS,
    Settings,
    SingleRL,
    load_demonstrations,
    play_wave,
    target_groups,
    wave_seeds,
)

PHASES = ("policy", "bc", "single", "critic", "classifier")
CPU = torch.device("cpu")
HORIZON = 20  # the in-process tests' episodes: short, as the stage's are (its policy grasps)


@pytest.fixture(scope="module")
def tiny_run(server, tmp_path_factory):
    """A run folder with seeded networks marked trained and two single-object demonstrations."""
    run = tmp_path_factory.mktemp("single_rl") / "run"
    run.mkdir()
    config = cfg.load("cpu-small", ["dagger.single_rounds=0"])
    config.save(run / "config.json")
    nets = seeded_networks(config.model_config(), config.seed)
    save_networks(nets, run / "models.pt", {p: True for p in PHASES})
    save_networks(nets, run.parent / "start.pt", {p: True for p in PHASES})  # kept as it is
    collect(
        server.address,
        run / "data" / "single",
        scenes=2,
        seed=seeds.SINGLE_DATA,
        options=config.scene_options(single=True),
        rollout={"perturb_probability": 0.0, "noise_seed": 0},
        envs=2,
        progress=False,
    )
    return run, config


def single_rl(address: str, run, *extra: str) -> subprocess.CompletedProcess:
    args = ["--env-steps", "150", "--envs", "2", "--updates-per-step", "1", "--log-every", "50"]
    cmd = [sys.executable, "-m", "hcg", "train", "single-rl", address, "--run", str(run)]
    done = subprocess.run(
        cmd + args + list(extra) + ["--quiet"], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    return done


def states(run, config):
    nets, trained = load_networks(config.model_config(), run / "models.pt", CPU)
    return nets.state_dict(), trained


def test_the_stage_trains_the_single_policy_alone_and_repeats(server, tiny_run):
    run, config = tiny_run
    before, _ = states(run, config)
    done = single_rl(server.address, run)
    assert "single-object RL: " in done.stdout
    after, trained = states(run, config)
    assert trained["single_rl"] and (run / "checkpoints" / "before_single_rl.pt").exists()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith("single.") for k in moved), sorted(moved)[:5]
    assert any(k.startswith("single.encoder.") for k in moved)  # the actor's encoder too
    assert set(NAMES) == {k.split(".")[0] for k in after} - {"critic_target"}  # layout as is

    ckpt = load_checkpoint(run / "checkpoints" / "single_rl.pt")
    assert ckpt["settings"]["env_steps"] == 150 and ckpt["settings"]["envs"] == 2
    assert ckpt["critic_updates"] > 0 and ckpt["actor_updates"] == ckpt["critic_updates"] // 2
    fresh = ActionCritic(config.model_config()).state_dict()
    assert set(ckpt["critic"]) == set(fresh)
    assert any(not torch.equal(ckpt["critic"][k], ckpt["critic_target"][k]) for k in fresh)

    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    ours = [r for r in records if r["phase"] == "single_rl"]
    assert [r["step"] // 50 for r in ours[:3]] == [1, 2, 3]
    assert ours[-1]["step"] >= 150 and ours[-1]["critic_updates"] == ckpt["critic_updates"]
    assert any("critic_loss" in r and "bc_loss" in r and "rl_loss" in r for r in ours)
    assert all(0 <= r["success_rate"] <= 1 for r in ours if "success_rate" in r)
    assert sum(r.get("episodes_ended", 0) for r in ours) == ckpt["episodes"]

    # A second call starts from the same networks and ends on the same tensors.
    single_rl(server.address, run)
    again, _ = states(run, config)
    assert all(torch.equal(after[k], again[k]) for k in after)
    again_ckpt = load_checkpoint(run / "checkpoints" / "single_rl.pt")
    assert all(torch.equal(ckpt["critic"][k], again_ckpt["critic"][k]) for k in fresh)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r for r in records if r["phase"] == "single_rl"] == ours


def recording_env(monkeypatch):
    """Every action array an ``HcgVectorEnv.step`` is sent, in order."""
    sent: list[np.ndarray] = []
    step = HcgVectorEnv.step

    def on_step(self, actions, grasp=None):
        sent.append(np.array(actions, np.float32))
        return step(self, actions, grasp=grasp)

    monkeypatch.setattr(HcgVectorEnv, "step", on_step)
    return sent


def test_stored_actions_are_the_noisy_ones_sent_and_replay_the_episode(
    server, tiny_run, monkeypatch
):
    run, config = tiny_run
    nets, _ = load_networks(config.model_config(), run.parent / "start.pt", CPU)
    options = config.scene_options(single=True)
    sent = recording_env(monkeypatch)
    env = hcg.make_vec(server.address, 2, seed=seeds.SINGLE_RL, horizon=HORIZON, **options)
    try:
        bound = env.single_action_space.high
        agent = Agent(nets.eval(), "single", config, 2, CPU, 0)
        rng = np.random.default_rng(0)
        episodes = play_wave(env, agent, wave_seeds(0, 2), 0.3, rng, config.online.gamma)
        assert len(episodes) == 2
        quiet = play_wave(env, agent, wave_seeds(0, 2), 0.0, rng, config.online.gamma)
    finally:
        env.close()
    wave = sent[: max(len(r["action"]) for r, _ in episodes)]  # the noisy wave's steps
    for i, (rows, _) in enumerate(episodes):
        actions = rows["action"]
        assert np.array_equal(actions, np.stack([a[i] for a in wave[: len(actions)]]))
        assert (np.abs(actions) <= bound).all()
    # The noise moved the actions: the noise-free wave's first actions differ.
    assert not np.array_equal(episodes[0][0]["action"][0], quiet[0][0]["action"][0])

    # The stored actions (and grasp requests), replayed on the same scene, give the episode.
    monkeypatch.undo()
    for seed, (rows, success) in zip(wave_seeds(0, 2), episodes, strict=True):  # env order
        env = hcg.make_vec(server.address, 1, seed=seed, horizon=HORIZON, **options)
        try:
            obs, _ = env.reset(seed=[seed])
            for t, (action, grasp) in enumerate(zip(rows["action"], rows["grasp"], strict=True)):
                assert np.array_equal(obs["points"][0], rows["points"][t])
                obs, _, term, trunc, info = env.step(action[None], grasp=np.array([grasp]))
            assert term[0] or trunc[0]
            assert bool(info["success"][0]) == success
        finally:
            env.close()


def test_without_the_rl_term_the_critic_cannot_steer_the_actor(server, tiny_run):
    run, config = tiny_run
    path = run.parent / "start.pt"
    demos = load_demonstrations(run, config)
    options = config.scene_options(single=True)
    env = hcg.make_vec(server.address, 2, seed=seeds.SINGLE_RL, horizon=HORIZON, **options)
    try:
        nets, _ = load_networks(config.model_config(), path, CPU)
        bound = env.single_action_space.high
        probe = target_groups(nets, np.zeros((1, config.collect.num_points, 4), np.float32))
        replay = Replay(1000, config.collect.num_points, 0, probe.shape[1], fields=FIELDS)
        agent = Agent(nets.eval(), "single", config, 2, CPU, 0)
        for rows, _ in play_wave(env, agent, wave_seeds(0, 2), 0.3, np.random.default_rng(0), 0.99):
            rows.update(
                groups=target_groups(nets, rows["points"]),
                next_groups=target_groups(nets, rows["next_points"]),
            )
            replay.add_episode(rows)
    finally:
        env.close()

    def actor_after(rl_weight: float, critic_seed: int) -> dict:
        nets, _ = load_networks(config.model_config(), path, CPU)
        learner = SingleRL(nets, config, Settings(rl_weight=rl_weight), demos, bound)
        with torch.no_grad():  # another critic: its weights drawn from another seed
            other = torch.Generator().manual_seed(critic_seed)
            for p in learner.critic.parameters():
                p.add_(torch.randn(p.shape, generator=other) * 0.1)
            learner.critic_target.load_state_dict(learner.critic.state_dict())
        rng = np.random.default_rng(1)
        for _ in range(2):  # the second critic update brings the actor's (POLICY_DELAY)
            learner.update(replay, rng)
        return {k: v.clone() for k, v in nets.single.state_dict().items()}

    bc_only = actor_after(0.0, 1)
    assert all(torch.equal(bc_only[k], v) for k, v in actor_after(0.0, 2).items())
    steered, other = actor_after(1.0, 1), actor_after(1.0, 2)
    assert any(not torch.equal(steered[k], other[k]) for k in steered)
    assert any(not torch.equal(steered[k], bc_only[k]) for k in steered)


def test_bad_arguments_and_folders_are_refused(tmp_path):
    cmd = [sys.executable, "-m", "hcg", "train", "single-rl", "127.0.0.1:1", "--run"]

    def refused(folder, *args: str) -> str:
        done = subprocess.run(
            cmd + [str(folder), *args], capture_output=True, text=True, timeout=120
        )
        assert done.returncode == 1, (done.stdout, done.stderr)
        return done.stderr

    assert "no models.pt" in refused(tmp_path)
    assert not (tmp_path / "config.json").exists()  # nothing written to a folder it refused
    config = cfg.load("cpu-small")
    config.save(tmp_path / "config.json")
    nets = seeded_networks(config.model_config(), config.seed)
    save_networks(nets, tmp_path / "models.pt", {"policy": True})
    assert "single-object policy is not trained" in refused(tmp_path)
    save_networks(nets, tmp_path / "models.pt", {"single": True})
    assert "no single-object expert dataset" in refused(tmp_path)
    assert not (tmp_path / "checkpoints").exists()
    assert "noise must be in [0, 1]" in refused(tmp_path, "--noise", "2")  # through the CLI
    for bad, says in (
        ({"envs": 0}, "envs must be an integer in 1..64"),
        ({"env_steps": 0}, "env_steps must be an integer"),
        ({"updates_per_step": 0.0}, "updates_per_step must be > 0"),
        ({"rl_weight": -1.0}, "rl_weight must be in"),
        ({"bc_weight": 0.0, "rl_weight": 0.0}, "both 0"),
        ({"bc_weight": float("nan")}, "bc_weight must be in"),
        ({"log_every": -1}, "log_every must be"),
    ):
        with pytest.raises(ValueError, match=re.escape(says)):
            Settings(**bad).check()
    Settings().check()
