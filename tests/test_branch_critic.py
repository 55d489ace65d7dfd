"""``python -m hcg train branch-critic``: labels from branched continuations on the run's own
training objects, each what a plain env does when it holds that latent from that state, and
the critic fitted to them, again the same on a second call; more scenes add to the labels."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

import hcg
from hcg import config as cfg
from hcg import seeds
from hcg.agent.branching import HeldLatent, play_out
from hcg.models.networks import load_networks, save_networks, seeded_networks
from hcg.train.branch_critic import held_out, label_seeds, mixed_auc

TINY = [
    "eval.obstacle_counts=[3]",
    "collect.num_points=512",
    "online.num_latents=3",
]
PHASES = ("policy", "bc", "single", "critic", "classifier")


def branch_critic(address: str, run, scenes: int = 10) -> subprocess.CompletedProcess:
    args = ["--scenes", str(scenes), "--updates", "30", "--steps", "0", "--scales", "1"]
    args.append("--quiet")
    cmd = [sys.executable, "-m", "hcg", "train", "branch-critic", address, "--run", str(run)]
    done = subprocess.run(cmd + args, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    return done


def test_labels_are_plain_continuations_and_the_fit_repeats(server, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    config = cfg.load("cpu-small", TINY)
    config.save(run / "config.json")
    nets = seeded_networks(config.model_config(), config.seed)
    save_networks(nets, run / "models.pt", {p: True for p in PHASES})

    done = branch_critic(server.address, run)
    assert "10 labelled states (1 held out)" in done.stdout
    labels = dict(np.load(run / "data" / "branch_labels" / "k3_s0-10.npz"))
    assert labels["seed"].tolist() == label_seeds(3, 10)
    assert held_out(labels).tolist() == [False] * 9 + [True]
    assert labels["z"].shape[:2] == labels["success"].shape == (10, 1 + 3)
    # A return is the discounted success: nonzero exactly where the continuation succeeded.
    assert ((labels["ret"] > 0) == labels["success"]).all() and (labels["ret"] <= 1).all()
    assert min(label_seeds(3, 10)) >= seeds.BRANCH_LABELS

    # Each label is what a plain env does holding that latent from the reset (step 0's state),
    # in a pool of the branch pool's size (2 scenes x 4 candidates).
    size = 2 * (1 + 3)
    options = config.scene_options((3, 3), grouping=True)
    env = hcg.make_vec(server.address, size, seed=config.seed, **options)
    try:
        for state, candidate in ((0, 0), (1, 2), (4, 3)):
            obs, info = env.reset(seed=[int(labels["seed"][state])] * size)
            actor = HeldLatent(nets.eval(), config, size, torch.device("cpu"), 0)
            actor.hold(torch.as_tensor(labels["z"][state, candidate]).expand(size, -1))
            with torch.no_grad():
                ends = play_out(env, actor, obs, info, np.arange(size) == 0)
            assert ends[0]["success"] == bool(labels["success"][state, candidate])
    finally:
        env.close()

    fitted, trained = load_networks(config.model_config(), run / "models.pt", torch.device("cpu"))
    assert trained["branch_critic"] and (run / "checkpoints" / "before_branch_critic.pt").exists()
    before = nets.critic.state_dict()
    after = fitted.critic.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    target = fitted.critic_target.state_dict()
    assert all(torch.equal(after[k], target[k]) for k in after)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in records if r["phase"] == "branch_critic"]
    assert steps[0] == 0 and steps[-1] == 30

    # A second call reads the same labels and fits the same critic from the same start.
    stamp = (run / "data" / "branch_labels" / "k3_s0-10.npz").stat().st_mtime_ns
    branch_critic(server.address, run)
    assert (run / "data" / "branch_labels" / "k3_s0-10.npz").stat().st_mtime_ns == stamp
    again, _ = load_networks(config.model_config(), run / "models.pt", torch.device("cpu"))
    assert all(torch.equal(after[k], again.critic.state_dict()[k]) for k in after)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["phase"] == "branch_critic"] == steps

    # More scenes add to the labels there: scenes 10 and 11 only are played.
    done = branch_critic(server.address, run, scenes=12)
    assert "12 labelled states (1 held out)" in done.stdout
    added = dict(np.load(run / "data" / "branch_labels" / "k3_s10-12.npz"))
    assert added["seed"].tolist() == label_seeds(3, 12)[10:]
    assert (run / "data" / "branch_labels" / "k3_s0-10.npz").stat().st_mtime_ns == stamp


def test_mixed_auc_counts_pairs_within_disagreeing_states():
    q = np.array([[0.9, 0.1, 0.5], [0.2, 0.3, 0.4], [0.5, 0.5, 0.1], [0.1, 0.3, 0.2]])
    wins = np.array([[1, 0, 0], [1, 1, 1], [1, 0, 0], [1, 1, 0]], bool)
    # State 0: 2 of 2 pairs right; state 1 has no failure; state 2: one right, one tie;
    # state 3: 1 of 2 right.
    assert mixed_auc(q, wins) == pytest.approx((1 + 0.75 + 0.5) / 3)
    assert mixed_auc(q[1:2], wins[1:2]) is None


def test_a_folder_without_a_trained_critic_is_refused(tmp_path):
    cmd = [sys.executable, "-m", "hcg", "train", "branch-critic", "127.0.0.1:1", "--run"]
    empty = subprocess.run(cmd + [str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert empty.returncode == 1 and "no models.pt" in empty.stderr
    assert not (tmp_path / "config.json").exists()  # nothing written to a folder it refused
    config = cfg.load("cpu-small", TINY)
    config.save(tmp_path / "config.json")
    nets = seeded_networks(config.model_config(), config.seed)
    save_networks(nets, tmp_path / "models.pt", {"policy": True})
    untrained = subprocess.run(cmd + [str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert untrained.returncode == 1 and "critic is not trained" in untrained.stderr
    for bad, says in ((["--scales", "0,1"], "scales > 0"), (["--scenes", "101"], "1..100 scenes")):
        done = subprocess.run(
            cmd + [str(tmp_path), *bad], capture_output=True, text=True, timeout=120
        )
        assert done.returncode == 1 and says in done.stderr, done.stderr
