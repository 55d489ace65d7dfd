"""Scoring any policy on the protocol through the real server: ``evaluate_policy`` with the HCG
agent and BC plays the same episodes as ``hcg eval``'s rows on the same scenes, and its row is
paired with the rows already in the folder; a policy written in a file outside the package runs
through ``python -m hcg eval-policy``; results record the protocol and what produced them;
the protocol's digest is guarded by its version; bad policies and bad specs get clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hcg import config as cfg
from hcg.eval import api, baselines, protocol, report
from hcg.eval import policy as policies
from hcg.eval.evaluate import evaluate
from hcg.eval.report import read_episodes
from hcg.eval.sets import set_plan
from hcg.models.networks import save_networks, seeded_networks

SMALL = [
    "eval.obstacle_counts=[3]",
    "eval.validation_scenes_per_count=3",
    "eval.validation_runs=1",
    "eval.envs=3",
    "eval.video_episodes=0",
    "eval.diversity_scenes=0",
]
OUTCOME = ("success", "collision", "reward", "steps", "termination", "obstacles_real")

# A policy written outside the package (the docs' example).
OUTSIDE_POLICY = Path(__file__).resolve().parents[1] / "examples" / "descend_policy.py"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run folder of cpu-small's networks, freshly seeded (their acting is as deterministic
    as trained ones')."""
    folder = tmp_path_factory.mktemp("policy-run") / "run"
    config = cfg.load("cpu-small", SMALL)
    folder.mkdir()
    config.save(folder / "config.json")
    nets = seeded_networks(config.model_config(), 7)
    save_networks(nets, folder / "models.pt", {"offline": True})
    return folder


def outcomes(path: Path, row: str) -> dict[int, tuple]:
    return {
        seed: tuple(ep.get(k) for k in OUTCOME)
        for (mode, seed), ep in read_episodes(path).items()
        if mode == row
    }


def test_evaluate_policy_plays_hcg_eval_s_episodes_and_pairs_with_its_rows(server, run, tmp_path):
    config = cfg.for_run(run)
    out = tmp_path / "eval"
    evaluate(
        server.address,
        run,
        config,
        torch.device("cpu"),
        rows=["hcg", "bc"],
        out_dir=out,
        progress=False,
        sets=["validation"],
    )
    for mode in ("hcg", "bc"):
        results = api.evaluate_policy(
            baselines.agent,
            server.address,
            sets=["validation"],
            out_dir=out,
            name=f"{mode}_api",
            config=config,
            policy_kwargs={"run": str(run), "mode": mode},
            progress=False,
        )
    log = out / "validation" / "episodes.jsonl"
    for mode in ("hcg", "bc"):
        by_eval, by_api = outcomes(log, mode), outcomes(log, f"{mode}_api")
        assert len(by_eval) == 3 and by_api == by_eval, mode
    rows = {r["key"]: r for r in results["sets"]["validation"]["rows"]}
    assert list(rows) == ["hcg", "bc", "hcg_api", "bc_api"]  # in the order they were played
    # Every row is paired with every other on the same three scenes; equal rows disagree nowhere.
    pair = rows["bc_api"]["paired"]["bc"]
    assert pair["scenes"] == 3 and pair["only_reference"] == pair["only_this"] == 0
    assert set(rows["bc_api"]["paired"]) == {"hcg", "bc", "hcg_api"}
    assert rows["bc_api"]["paired_vs_hcg"] == rows["bc_api"]["paired"]["hcg"]
    assert not rows["bc_api"]["privileged"] and not rows["hcg"]["privileged"]
    md = (out / "results.md").read_text()
    assert "bc_api paired with each other row" in md
    # What produced it: the protocol (these sizes are not its standard ones) and provenance.
    p, v = results["protocol"], results["provenance"]
    assert (p["name"], p["version"]) == (protocol.NAME, protocol.VERSION)
    assert not p["conforms"] and any("validation sizes" in d for d in p["differs"])
    assert v["eval_envs"] == 3 and v["torch_threads"] == config.eval.threads
    assert v["server_version"] and v["mujoco_version"] and v["cpu_model"]
    assert len(v["config_sha256"]) == 64 and v["hcg_version"]
    history = results["provenance_history"]  # eval, then one call per mode, each logged
    assert [c["played"] for c in history] == [{"hcg": 3, "bc": 3}, {"hcg_api": 3}, {"bc_api": 3}]


def test_a_policy_file_outside_the_package_runs_through_the_cli(server, tmp_path):
    path = OUTSIDE_POLICY
    out = tmp_path / "scored"
    command = [
        sys.executable,
        "-m",
        "hcg",
        "eval-policy",
        server.address,
        "--policy",
        f"{path}:make",
        "--arg",
        "step_m=0.04",
        "--out",
        str(out),
        "--sets",
        "validation",
        "--rows",
        "open_loop_expert",
        "--quiet",
        *[x for item in [*SMALL, "eval.video_episodes=1"] for x in ("--set", item)],
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    results = json.loads((out / "results.json").read_text())
    rows = {r["key"]: r for r in results["sets"]["validation"]["rows"]}
    assert list(rows) == ["descend", "open_loop_expert"]  # the policy's name names the row
    assert rows["descend"]["episodes"] == 3 and not rows["descend"]["privileged"]
    assert rows["open_loop_expert"]["privileged"]  # it plans from the true state
    assert rows["descend"]["paired"]["open_loop_expert"]["scenes"] == 3
    videos = out / "validation" / "videos"
    assert (videos / "descend.mp4").stat().st_size > 0
    assert "descend" in done.stdout  # the table is printed
    # A rerun reads the episodes back and plays none again.
    lines = (out / "validation" / "episodes.jsonl").read_text().splitlines()
    again = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert (out / "validation" / "episodes.jsonl").read_text().splitlines() == lines


def test_bad_policy_specs_and_rows_are_clear_errors(server, tmp_path):
    def eval_policy(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "hcg", "eval-policy", server.address, *args],
            capture_output=True,
            text=True,
            timeout=120,
        )

    bad = eval_policy("--policy", "no_colon_here")
    assert bad.returncode == 1 and "module:factory" in bad.stderr
    missing = eval_policy("--policy", str(tmp_path / "nope.py") + ":make")
    assert missing.returncode == 1 and "does not exist" in missing.stderr
    nets = eval_policy("--policy", "hcg.eval.baselines:random_policy", "--rows", "bc")
    assert nets.returncode == 1 and "--run" in nets.stderr
    clash = eval_policy("--policy", "hcg.eval.baselines:random_policy", "--name", "hcg")
    assert clash.returncode == 1 and "not be an agent mode" in clash.stderr


def test_policies_act_through_the_keywords_they_name():
    b = 3
    seen = {}

    class ObsOnly:
        def act(self, obs):
            return np.ones((b, 6), np.float32)

    class Privileged:
        def act(self, obs, *, env, active):
            seen.update(env=env, active=active)
            return np.ones((b, 6), np.float32), np.array([True, True, False])

    active = np.array([True, False, True])
    actions, grasp = policies.act(ObsOnly(), {}, {}, "ENV", active)
    assert (actions[1] == 0).all() and (actions[0] == 1).all() and not grasp.any()
    actions, grasp = policies.act(Privileged(), {}, {}, "ENV", active)
    assert seen["env"] == "ENV" and grasp.tolist() == [True, False, False]
    assert policies.extras_of(ObsOnly()) == () and policies.is_privileged(Privileged())

    class NotFinite:
        def act(self, obs):
            return np.full((b, 6), np.nan, np.float32)

    with pytest.raises(ValueError, match="not finite for envs \\[0, 2\\]"):
        policies.act(NotFinite(), {}, {}, None, active)
    with pytest.raises(ValueError, match="must be \\(4, 6\\), got \\(3, 6\\)"):
        policies.act(ObsOnly(), {}, {}, None, np.ones(4, bool))


def test_the_protocol_digest_is_guarded_by_its_version(monkeypatch):
    lock = protocol.read_lock()
    assert lock["name"] == protocol.NAME
    released = lock["digests"].get(protocol.VERSION)
    assert released == protocol.digest(), (
        f"the protocol's definition changed: bump VERSION in hcg/eval/protocol.py (now "
        f"{protocol.VERSION}) and freeze it again (python -m hcg protocol --freeze ADDRESS)"
    )
    # Any change to what it fixes moves the digest, and the lock refuses it for this version.
    monkeypatch.setitem(protocol.ENV_RULES, "horizon", 51)
    assert protocol.digest() != released
    with pytest.raises(ValueError, match="bump VERSION"):
        protocol.write_lock(lock["expert_solved"], lock.get("expert_solved_by", {}))
    monkeypatch.setitem(protocol.ENV_RULES, "horizon", 50)
    # Each set's frozen expert-solved scenes are scenes of that set.
    standard = protocol.standard_config()
    for name, seeds in lock["expert_solved"].items():
        plan = set_plan(standard, name)
        scenes = {
            s for k in plan.obstacle_counts for r in range(plan.runs) for s in plan.seeds(k, r)
        }
        assert seeds == sorted(set(seeds)) and set(seeds) <= scenes


def test_protocol_1_0_is_kept_beside_2_0():
    lock = protocol.read_lock()
    assert protocol.VERSION == "2.1" and protocol.versions() == ["1.0", "2.0", "2.1"]
    # 1.0 keeps the digest it was released with, and its definition and lists still give it.
    assert lock["digests"]["1.0"].startswith("81da8a3ba367")
    old = protocol.released_definition("1.0")
    assert protocol.definition("1.0") == old["definition"]
    assert {k: len(v) for k, v in old["expert_solved"].items()} == {
        "validation": 106,
        "test": 255,
        "household": 98,
    }
    # What 2.0 changed: validation on held-out objects, training on fit, fresh seed ranges,
    # household as it was (2.1 keeps all of 2.0's: test_protocol_2_1_only_adds_the_paper_rule).
    new = protocol.released_definition("2.0")["definition"]
    assert lock["definition"] == protocol.definition()  # kept for the next bump's history
    assert old["definition"]["sets"]["validation"]["split"] == "train"
    assert new["sets"]["validation"]["split"] == "validation"
    assert new["training"] == {"object_set": "procedural", "split": "fit"}
    assert [old["definition"]["sets"][s]["seed_offset"] for s in ("test", "validation")] == [
        0,
        200_000,
    ]
    assert [new["sets"][s]["seed_offset"] for s in ("test", "validation")] == [300_000, 400_000]
    assert new["sets"]["household"] == old["definition"]["sets"]["household"]
    assert new["env"]["grasp_trigger_points"] == protocol.GRASP_TRIGGER_POINTS == 30
    with pytest.raises(ValueError, match="keeps no version '0.9'"):
        protocol.definition("0.9")
    # A run trained on protocol 1.0's objects does not conform to 2.0.
    config = cfg.load("cpu-small", ["collect.split=train"])
    differs = protocol.conformance(config, ["test"], None)["differs"]
    assert any("split train" in d for d in differs)


def test_an_evaluation_killed_mid_line_resumes_to_the_same_results(server, tmp_path):
    out = tmp_path / "torn"
    config = cfg.load("cpu-small", SMALL)

    def score():
        return api.evaluate_policy(
            baselines.random_policy,
            server.address,
            ["validation"],
            out,
            config=config,
            progress=False,
        )

    first = score()["sets"]["validation"]["rows"]
    log = out / "validation" / "episodes.jsonl"
    lines = log.read_text().splitlines(keepends=True)
    # Killed while writing its last episode: that line half written, no newline.
    log.write_text("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])
    assert len(report.read_episodes(log)) == len(lines) - 1  # the torn line is left out
    again = score()["sets"]["validation"]["rows"]
    assert log.read_text().splitlines(keepends=True) == lines  # played again, appended whole
    assert again == first
    # Any other line that is not an episode is an error naming the file and line.
    log.write_text(lines[0] + "{not json\n" + "".join(lines[1:]))
    with pytest.raises(ValueError, match="line 2, is not an episode"):
        report.read_episodes(log)
