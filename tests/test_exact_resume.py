"""Exact resume: a tiny story killed (SIGKILL, ``hcg.killpoints``) at seeded points of every
stage, after the k-th checkpoint or unit and in the middle of a write, and restarted until it
finishes, ends with the artefacts of an uninterrupted one: the same datasets (per scene
seed, every array), the same networks (every tensor of ``models.pt`` equal, on CPU with the
story's fixed thread counts), the same logged losses and the same evaluation episodes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_progress_logs import TINY_STORY

from hcg.data import ExpertDataset

# test_progress_logs's tiny story, with more online steps and eval scenes for the kills to land in.
TINY = [
    *TINY_STORY,
    "dagger.envs=1",  # two waves: a kill between them leaves one stored
    "online.env_steps=240",
    "online.warmup_steps=40",
    "online.log_every=40",
    "online.checkpoint_every=120",  # 60 steps per actor: each ends an episode (horizon 50)
    "online.exact_resume=true",
    "eval.scenes_per_count=3",  # a row of 3 episodes on 2 envs: a resume must keep its batches
]

# Where the killed story dies, one kill per attempt, in the order the stages meet them (the
# counts are per process: each attempt counts from 1 again).
KILLS = [
    "chunk:1",  # collect: the clutter chunk renamed into place, its index lines not written
    "chunk:1:mid",  # collect again: the clutter chunk torn mid-write
    "offline:1",  # the policy phase's first checkpoint (step 10 of 20)
    "offline:2:mid",  # the single phase's checkpoint torn (the policy phase's last is #1)
    "dagger:1",  # DAgger round 1's first wave stored, its second not played
    "offline:1:mid",  # policy@r1's checkpoint torn
    "dagger:1",  # BC's own round 1: its first wave stored (after bc's checkpoint), its second not
    "offline:1:mid",  # bc@r1's checkpoint torn (bc is trained: this is the first write)
    "online:1",  # the online checkpoint at env step 120 of 240
    "eval:2",  # validation's episode and the first test one written, its row's others not
    "eval:1:mid",  # that row played again whole; its second episode's line torn
]


def story(server, run: Path, kill: str | None, timeout: int = 300) -> int:
    args = [sys.executable, "-m", "hcg", "story", server.address, "--out", str(run)]
    args += ["--config", "cpu-small", "--device", "cpu", "--quiet"]
    args += [x for s in TINY for x in ("--set", s)]
    env = {k: v for k, v in os.environ.items() if k != "HCG_KILL_AT"}
    if kill:
        env["HCG_KILL_AT"] = kill
    with open(run.parent / f"{run.name}.log", "a") as log:
        log.write(f"--- HCG_KILL_AT={kill}\n")
        log.flush()
        done = subprocess.run(args, stdout=log, stderr=subprocess.STDOUT, env=env, timeout=timeout)
    return done.returncode


@pytest.fixture(scope="module")
def uninterrupted(server, tmp_path_factory):
    run = tmp_path_factory.mktemp("resume") / "whole"
    run.mkdir()
    assert story(server, run, None) == 0, (run.parent / "whole.log").read_text()[-3000:]
    return run


def dataset_contents(root: Path) -> dict[int, dict]:
    d = ExpertDataset(root)
    return {int(e["scene_seed"]): e for e in d.episodes()}


def assert_same_datasets(a: Path, b: Path) -> int:
    ea, eb = dataset_contents(a), dataset_contents(b)
    assert sorted(ea) == sorted(eb), (a, sorted(ea), sorted(eb))
    for seed, x in ea.items():
        y = eb[seed]
        assert x.keys() == y.keys()
        for k in x:
            assert np.array_equal(np.asarray(x[k]), np.asarray(y[k])), (a.name, seed, k)
    return len(ea)


def episodes(run: Path, name: str) -> dict:
    lines = (run / "eval" / name / "episodes.jsonl").read_text().splitlines()
    out = {}
    for line in lines:
        ep = json.loads(line)
        ep.pop("network_ms")  # a timing
        key = (ep["mode"], ep["seed"])
        assert key not in out, f"{name}: {key} twice"
        out[key] = ep
    return out


def metrics(run: Path) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return sorted((json.loads(line) for line in lines), key=lambda r: (r["phase"], r["step"]))


def test_a_story_killed_in_every_stage_ends_as_an_uninterrupted_one(server, uninterrupted):
    run = uninterrupted.parent / "killed"
    run.mkdir()
    log = run.parent / "killed.log"
    for kill in KILLS:
        code = story(server, run, kill)
        assert code == -signal.SIGKILL, (
            f"{kill}: exited {code}, not killed\n" + log.read_text()[-3000:]
        )
    assert story(server, run, None) == 0, log.read_text()[-3000:]
    text = log.read_text()
    assert "offline/policy: resuming at step 10 of 20" in text
    assert "online: resuming at env step" in text

    # Datasets: the same episodes per scene seed, every array equal.
    for name in ("clutter", "single", "dagger_clutter_r1", "dagger_bc_r1"):
        assert assert_same_datasets(uninterrupted / "data" / name, run / "data" / name) > 0
    # Networks: every tensor equal.
    a = torch.load(uninterrupted / "models.pt", weights_only=True)
    b = torch.load(run / "models.pt", weights_only=True)
    assert a["trained"] == b["trained"]
    assert a["state"].keys() == b["state"].keys()
    differ = [k for k in a["state"] if not torch.equal(a["state"][k], b["state"][k])]
    assert not differ, f"{len(differ)} of {len(a['state'])} tensors differ: {differ[:5]}"
    # The logged losses and rates, step by step (each step once).
    ma, mb = metrics(uninterrupted), metrics(run)
    assert [(r["phase"], r["step"]) for r in ma] == [(r["phase"], r["step"]) for r in mb]
    assert ma == mb
    # Evaluation: the same episodes, each once.
    for name in ("test", "validation", "household"):
        ea, eb = episodes(uninterrupted, name), episodes(run, name)
        assert ea == eb, name
    assert len(episodes(run, "test")) == 3


def test_online_without_exact_resume_restarts_its_actors_at_the_resume(server, uninterrupted):
    """Without ``online.exact_resume`` (the default) a resume is bounded, not exact: the
    episodes in flight at the checkpoint are lost and the actors start on new scenes, which
    an uninterrupted run of that mode never does. Killed after its first checkpoint and
    resumed, such a run ends exactly as the story's ``exact_resume`` run (which restarts its
    actors at every checkpoint alike): the resume is a restart of the actors, nothing else."""
    run = uninterrupted.parent / "online-default"
    run.mkdir()
    config = json.loads((uninterrupted / "config.json").read_text())
    assert config["online"]["exact_resume"] is True
    config["online"]["exact_resume"] = False
    (run / "config.json").write_text(json.dumps(config))
    # The story's networks before its online stage: the critic and classifier as initialised.
    from hcg import config as cfg
    from hcg.models.networks import seeded_networks

    fresh = seeded_networks(cfg.load(uninterrupted / "config.json").model_config(), 0)
    whole = torch.load(uninterrupted / "models.pt", weights_only=True)
    state = dict(whole["state"])
    for k, v in fresh.state_dict().items():
        if k.split(".")[0] in ("critic", "critic_target", "classifier"):
            state[k] = v
    trained = {k: v for k, v in whole["trained"].items() if k not in ("critic", "classifier")}
    torch.save({"state": state, "trained": trained}, run / "models.pt")
    args = [sys.executable, "-m", "hcg", "train", "online", server.address, "--run", str(run)]
    args.append("--quiet")
    env = {k: v for k, v in os.environ.items() if k != "HCG_KILL_AT"}
    killed = subprocess.run(args, env={**env, "HCG_KILL_AT": "online:1"}, capture_output=True)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    resumed = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "online: resuming at env step 120 of 240" in resumed.stderr
    mine = torch.load(run / "models.pt", weights_only=True)["state"]
    differ = [k for k in mine if not torch.equal(mine[k], whole["state"][k])]
    assert not differ, f"{len(differ)} tensors differ: {differ[:5]}"


NOISY_POLICY = '''
import numpy as np


class Noisy:
    """Descends toward the target with noise drawn per call for the whole batch: an env's
    actions depend on which envs share its batch, as a sampling policy's do."""

    name = "noisy"

    def __init__(self, num_envs, seed):
        self.num_envs, self.rng = num_envs, np.random.default_rng(seed)

    def act(self, obs):
        points = obs["points"]
        actions = np.zeros((self.num_envs, 6), np.float32)
        noise = self.rng.normal(0, 0.03, (self.num_envs, 3))
        for i in range(self.num_envs):
            target = points[i][points[i][:, 3] < 0.5, :3]
            if len(target):
                goal = target.mean(axis=0) - np.array([0, 0, 0.1]) + noise[i]
                actions[i, :3] = np.clip(goal, -0.05, 0.05)
        return actions


def make(num_envs, observation_space, action_space, seed=0):
    return Noisy(num_envs, seed)
'''


def test_a_resumed_evaluation_plays_its_rows_in_the_uninterrupted_batches(server, tmp_path):
    """A policy whose actions depend on its batch (noise drawn for all envs at once), 6 scenes
    on 3 envs, killed after its second episode and resumed: the same 6 episodes. (Playing
    the 4 seeds left in a new batch, as before, changed 4 of them.)"""
    policy = tmp_path / "noisy.py"
    policy.write_text(NOISY_POLICY)
    sizes = ["eval.obstacle_counts=[3]", "eval.scenes_per_count=6", "eval.runs=1", "eval.envs=3"]
    env = {k: v for k, v in os.environ.items() if k != "HCG_KILL_AT"}

    def scored(out: Path, kill: str | None) -> int:
        args = [sys.executable, "-m", "hcg", "eval-policy", server.address, "--policy"]
        args += [f"{policy}:make", "--out", str(out), "--sets", "test", "--quiet"]
        args += [x for s in sizes for x in ("--set", s)]
        done = subprocess.run(
            args, env={**env, **({"HCG_KILL_AT": kill} if kill else {})}, capture_output=True
        )
        return done.returncode

    assert scored(tmp_path / "whole", None) == 0
    assert scored(tmp_path / "killed", "eval:2") == -signal.SIGKILL
    assert len((tmp_path / "killed" / "test" / "episodes.jsonl").read_text().splitlines()) == 2
    assert scored(tmp_path / "killed", None) == 0

    def played(out: Path) -> dict:
        lines = (out / "test" / "episodes.jsonl").read_text().splitlines()
        eps = [json.loads(line) for line in lines]
        for ep in eps:
            ep.pop("network_ms")
        assert len({ep["seed"] for ep in eps}) == len(eps) == 6
        return {ep["seed"]: ep for ep in eps}

    assert played(tmp_path / "whole") == played(tmp_path / "killed")
