"""Smoke tests of ``python -m hcg diagnose ...``: each diagnostic runs for real, through the
command line, on a tiny run (freshly initialised networks marked trained, a few expert
episodes) against the real server, and writes the numbers it prints as JSON; and the agent
modes the diagnostics compare (``prior_mean``, ``oracle_best_of_n``) play whole episodes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hcg import config as cfg
from hcg.agent.modes import MODES
from hcg.data.collect import collect
from hcg.eval.sets import set_plan
from hcg.models.networks import NAMES, save_networks, seeded_networks

TINY = [
    "eval.obstacle_counts=[3]",
    "eval.validation_scenes_per_count=2",
    "eval.validation_runs=1",
    "eval.envs=2",
    "collect.num_points=512",
]
PHASES = ("policy", "bc", "single", "critic", "classifier")


def hcg_cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "hcg", *args]


@pytest.fixture(scope="module")
def tiny_run(server, tmp_path_factory):
    """A run folder: config.json, untrained networks saved as trained, 2 clutter episodes."""
    run = tmp_path_factory.mktemp("diagnose-run")
    config = cfg.load("cpu-small", TINY)
    config.save(run / "config.json")
    nets = seeded_networks(config.model_config(), config.seed)
    save_networks(nets, run / "models.pt", {p: True for p in PHASES})
    collect(
        server.address,
        run / "data" / "clutter",
        scenes=2,
        seed=0,
        options=config.scene_options(obstacles=(3, 3)),
        rollout={"perturb_probability": 0.0, "noise_seed": 0},
        envs=2,
        progress=False,
    )
    return run


def run_cli(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    done = subprocess.run(hcg_cli(*args), capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr
    return done


def test_sampler_gap_runs_every_row_on_the_same_validation_scenes(server, tiny_run):
    rows = "no_option,prior_mean,oracle_best_of_n,expert_plan"
    out = tiny_run / "gap.json"
    done = run_cli(
        "diagnose",
        "sampler-gap",
        server.address,
        "--run",
        str(tiny_run),
        "--rows",
        rows,
        "--out",
        str(out),
    )
    summary = json.loads(out.read_text())
    assert list(summary["rows"]) == rows.split(",") and summary["reference"] == "no_option"
    config = cfg.load(tiny_run / "config.json")
    plan = set_plan(config, "validation")
    seeds = sorted(s for k in plan.obstacle_counts for s in plan.seeds(k, 0))
    for row, r in summary["rows"].items():
        assert sorted(e["seed"] for e in r["episodes"]) == seeds, row  # paired: same scenes
        assert all(e["steps"] >= 1 for e in r["episodes"])
        assert 0.0 <= r["lo"] <= r["hi"] <= 1.0
        assert (r["vs_reference"] is None) == (row == "no_option")
    assert "prior_mean" in done.stdout and "everything is in" in done.stdout


def test_sampler_gap_refuses_unknown_rows_naming_the_known_modes(tiny_run):
    done = subprocess.run(
        hcg_cli("diagnose", "sampler-gap", "--run", str(tiny_run), "--rows", "oracle_8"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 1
    assert "unknown rows ['oracle_8']" in done.stderr and "oracle_best_of_n" in done.stderr


def test_imitation_gap_compares_the_policy_with_its_expert_step_by_step(server, tiny_run):
    run_cli("diagnose", "imitation-gap", server.address, "--run", str(tiny_run), "--scenes", "2")
    summary = json.loads((tiny_run / "imitation_gap.json").read_text())
    assert len(summary["episodes"]) == 2 and sum(summary["endings"].values()) == 2
    assert {r["part"] for r in summary["actions"]} <= {"translation (m)", "rotation (rad)"}
    assert all(r["n"] >= 1 and r["expert"] > 0 for r in summary["actions"])
    assert 0.0 <= summary["label_switch_rate"] <= 1.0


def test_label_fit_scores_the_policy_on_its_own_datasets(tiny_run):
    out = tiny_run / "fit.json"
    done = run_cli(
        "diagnose",
        "label-fit",
        "--run",
        str(tiny_run),
        "--data",
        "clutter",
        "--lag",
        "2",
        "--steps",
        "50",
        "--out",
        str(out),
    )
    summary = json.loads(out.read_text())
    assert 0 < summary["steps"] <= 50 and summary["lag"] == 2
    assert {r["output"] for r in summary["rows"]} == {"action", "goal"}
    assert "plans up to 2 steps earlier" in done.stdout
    missing = subprocess.run(
        hcg_cli("diagnose", "label-fit", "--run", str(tiny_run)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert missing.returncode == 1 and "no dataset folders" in missing.stderr


def test_every_mode_names_networks_the_run_holds():
    for name, m in MODES.items():
        assert set(m.needs) <= set(NAMES), name
        assert (m.networks == "none") == (m.actor == "expert"), name


def test_latent_ceiling_plays_every_candidate_from_the_branched_states(server, tiny_run):
    out = tiny_run / "ceiling.json"
    args = ["--steps", "0,3", "--scales", "0.25,1", "--set", "online.num_latents=3"]
    args += ["--twins", "0.01"]
    done = run_cli(
        "diagnose",
        "latent-ceiling",
        server.address,
        "--run",
        str(tiny_run),
        "--out",
        str(out),
        "--quiet",
        *args,
    )
    result = json.loads(out.read_text())
    config = cfg.load(tiny_run / "config.json", ["online.num_latents=3"])
    plan = set_plan(config, "validation")
    seeds = sorted(s for k in plan.obstacle_counts for s in plan.seeds(k, 0))
    states = result["states"]
    assert sorted(s["seed"] for s in states if s["step"] == 0) == seeds
    for s in states:
        assert set(s["scales"]) == {"0.25", "1"}
        for c in s["scales"].values():
            assert len(c["success"]) == len(c["q"]) == 3
            assert c["pick"] == max(range(3), key=lambda j: c["q"][j])
        assert s["prior_mean"]["steps"] > s["step"]
    summary = result["summary"]["0"]["scales"]["1"]
    wins = [s["scales"]["1"]["success"] for s in states if s["step"] == 0]
    assert summary["best"]["successes"] == sum(any(w) for w in wins)
    assert summary["mixed_states"] == sum(any(w) and not all(w) for w in wins)
    assert "best/3" in done.stdout
    # Each candidate's twin: its own outcome, counted against the candidate's.
    twins = [s["scales"]["1"]["twin_success"] for s in states if s["step"] == 0]
    assert all(len(t) == 3 for t in twins)
    pairs = [p for ws, ts in zip(wins, twins, strict=True) for p in zip(ws, ts, strict=True)]
    assert summary["twins"]["twin_agreement"] == pytest.approx(
        sum(w == t for w, t in pairs) / len(pairs)
    )
    replayed = sum(any(w) and t[w.index(True)] for w, t in zip(wins, twins, strict=True))
    assert summary["twins"]["best_replayed"]["successes"] == replayed
    assert "replayed" in done.stdout

    # A continuation from the state saved at step 0 is the episode played from the reset.
    import numpy as np
    import torch

    import hcg
    from hcg.agent.agent import observe
    from hcg.agent.branching import HeldLatent, play_out
    from hcg.diagnose.trained import load_trained_run

    _, nets, _ = load_trained_run(tiny_run, "critic", ["online.num_latents=3"])
    first = next(s for s in states if s["step"] == 0)
    k, batch = first["obstacles"], seeds[:2]  # the first 2 scenes branch together
    options = config.scene_options((k, k), plan.spec.object_set, plan.spec.split, grouping=True)
    size = 2 * (1 + 3 * 2) * 2  # their branch pool (each candidate and its twin): the same size
    trunk = hcg.make_vec(server.address, 2, seed=plan.seed, **options)
    env = hcg.make_vec(server.address, size, seed=plan.seed, **options)
    try:
        # The prior's mean from the same batch as the diagnostic's (the closed loop can turn
        # a last-bit difference of the latent into another episode).
        obs, _ = trunk.reset(seed=batch)
        cpu = torch.device("cpu")
        with torch.no_grad():
            state = nets.sampler.encode_state(observe(nets, obs, cpu, np.arange(2)))
            z = nets.sampler.decode_prior_mean(state)[batch.index(first["seed"])]
            obs, info = env.reset(seed=[first["seed"]] * size)
            actor = HeldLatent(nets, config, size, cpu, 0)
            actor.hold(z.expand(size, -1))
            ends = play_out(env, actor, obs, info, np.arange(size) == 0)
    finally:
        trunk.close()
        env.close()
    mine = first["prior_mean"]
    assert (ends[0]["termination"], ends[0]["steps"]) == (mine["termination"], mine["steps"])
