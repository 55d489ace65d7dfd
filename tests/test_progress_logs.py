"""Logs a cluster job can read: with stderr not a terminal (a file, a pipe) a progress bar
never redraws, it writes a line every ``HCG_PROGRESS_INTERVAL_S`` and one when it ends; a
collection and a tiny story with their output in a file stay small, and the story says each
stage's start (with what it resumes from) and end (with its seconds); run again after one of
its DAgger rounds' chunks rotted, it redoes that chunk's episodes."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys

import pytest

from hcg import progress

STAGES = ("collect", "train offline", "dagger", "train bc", "train online", "eval")
TINY_STORY = [
    "collect.clutter_scenes=4",
    "collect.single_scenes=2",
    "collect.envs=2",
    "offline.policy_steps=20",
    "offline.bc_steps=5",
    "offline.single_steps=5",
    "offline.log_every=5",
    "offline.checkpoint_every=10",
    "offline.val_fraction=0.25",
    "dagger.rounds=1",
    "dagger.episodes=2",
    "dagger.single_rounds=0",
    "dagger.envs=2",
    "dagger.finetune_steps=5",
    "dagger.bc_rounds=1",
    "dagger.bc_episodes=2",
    "dagger.bc_finetune_steps=5",
    "online.envs=2",
    "online.env_steps=60",
    "online.warmup_steps=20",
    "online.updates_per_step=0.25",
    "online.log_every=20",
    "online.checkpoint_every=30",
    "eval.obstacle_counts=[3]",
    "eval.scenes_per_count=1",
    "eval.runs=1",
    "eval.envs=2",
    'eval.rows=["hcg"]',
    "eval.household_rows=[]",
    "eval.validation_scenes_per_count=1",
    "eval.validation_runs=1",
    "eval.household_scenes_per_count=1",
    "eval.household_runs=1",
    'eval.validation_rows=["hcg"]',
    "eval.diversity_scenes=0",
    "eval.video_episodes=0",
]


def test_a_bar_in_a_log_writes_a_line_per_interval_and_one_at_the_end(monkeypatch):
    log = io.StringIO()
    monkeypatch.setattr(sys, "stderr", log)
    monkeypatch.setenv("HCG_PROGRESS_INTERVAL_S", "3600")
    bar = progress.progress_bar(True, total=1000, desc="work", unit="step")
    assert isinstance(bar, progress.LogLines)
    for _ in range(1000):
        bar.update(1)
        bar.set_postfix({"loss": "0.5"})
    bar.close()
    bar.close()
    assert log.getvalue().count("\n") == 1 and "\r" not in log.getvalue()
    assert re.fullmatch(
        r"work: 1000/1000 steps, .* s \(.* step/s\); loss=0.5 \(done\)\n", log.getvalue()
    )

    every = progress.LogLines(io.StringIO(), total=3, initial=1, desc="d", interval_s=0.0)
    every.update(1)
    every.update(1)
    every.close()
    lines = every.stream.getvalue().splitlines()
    assert len(lines) == 3 and lines[0].startswith("d: 2/3 its") and "resumed at 1" in lines[0]

    done = progress.LogLines(io.StringIO(), total=4, initial=4, desc="c", unit="episode")
    done.close()
    assert done.stream.getvalue() == "c: 4/4 episodes already done, nothing left to do\n"
    assert isinstance(progress.progress_bar(False, total=3), progress._Silent)


def test_a_bad_interval_is_an_error_naming_it(monkeypatch):
    monkeypatch.setenv("HCG_PROGRESS_INTERVAL_S", "soon")
    with pytest.raises(ValueError, match="HCG_PROGRESS_INTERVAL_S"):
        progress.interval_s()


def run_logged(args: list[str], log_path, timeout: int) -> str:
    """``python -m hcg ARGS`` with stdout and stderr in one file (no terminal)."""
    env = {**os.environ, "HCG_PROGRESS_INTERVAL_S": "3600"}
    with open(log_path, "w") as log:
        done = subprocess.run(
            [sys.executable, "-m", "hcg", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            timeout=timeout,
        )
    text = log_path.read_text()
    assert done.returncode == 0, text[-3000:]
    assert "\r" not in text, "a bar redrew in a log"
    return text


def test_collect_into_a_log_writes_one_progress_line(server, tmp_path):
    common = ["collect", server.address, "--out", str(tmp_path / "d"), "--scenes", "4"]
    common += ["--num-points", "128", "--obstacles", "0-1", "--envs", "2"]
    text = run_logged(common, tmp_path / "collect.log", 300)
    lines = text.splitlines()
    assert len(lines) == 2 and len(text) < 1000, text
    assert re.match(r"collect: 4/4 episodes, .* \(done\)$", lines[0]), text
    again = run_logged(common, tmp_path / "again.log", 300)
    assert again.splitlines()[0] == "collect: 4/4 episodes already done, nothing left to do"


def test_a_tiny_story_logs_each_stage_and_what_it_resumed_from(server, tmp_path):
    run = tmp_path / "run"
    args = ["story", server.address, "--out", str(run), "--config", "cpu-small"]
    args += ["--device", "cpu", *[x for s in TINY_STORY for x in ("--set", s)]]
    first = run_logged(args, tmp_path / "story.log", 600)
    assert len(first) < 30_000, f"{len(first)} bytes of log"
    for name in STAGES:
        assert re.search(rf"^== {name}: started .*; resumes from: ", first, re.M), name
        assert re.search(rf"^== {name}: done .* in [0-9.]+ s$", first, re.M), name
    assert "== collect: started" in first and "resumes from: nothing (a fresh start)" in first
    # Every bar wrote one line (the interval is an hour), each naming its loop.
    bars = [line for line in first.splitlines() if line.endswith("(done)")]
    descs = [line.split(":")[0] for line in bars]
    assert len(descs) == len(set(descs)), bars
    assert {"collect clutter", "collect single", "offline/policy", "online", "eval"} <= set(descs)

    # A DAgger round's chunk rots meanwhile: the story's second run redoes its episodes.
    chunk = run / "data" / "dagger_clutter_r1" / "chunks" / "chunk_000000.npz"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    second = run_logged(args, tmp_path / "again.log", 600)
    assert f"{chunk}: corrupted" in second and "are collected again" in second, second[-3000:]
    verify = subprocess.run(
        [sys.executable, "-m", "hcg", "verify", str(run)], capture_output=True, text=True
    )
    assert verify.returncode == 0 and verify.stdout.count("  ok") == 4, verify.stdout
    resumed = dict(re.findall(r"^== (.+?): started .*; resumes from: (.*)$", second, re.M))
    assert resumed["collect"] == "data/clutter 4/4 episodes; data/single 2/2 episodes"
    assert resumed["train offline"] == "trained policy, single"
    assert resumed["dagger"] == "data/dagger_clutter_r1 2 episodes; trained policy@r1"
    assert resumed["train bc"] == "data/dagger_bc_r1 2 episodes; trained bc, bc@r1"
    assert resumed["train online"] == "trained classifier, critic"
    assert resumed["eval"].startswith("eval/household 1 episodes")
