"""HCG training end to end through the real server: a tiny collect, offline training killed
mid-phase and resumed, online critic/classifier updates, and the evaluation's tables and
pictures. Learning is checked where a tiny run can show it: on held-out expert steps the
trained plan-conditioned policy beats both the untrained networks and the zero latent."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import matplotlib  # noqa: F401  (the train extra; setup.sh installs it)
import numpy as np
import pytest
import torch

from hcg import config as cfg  # noqa: E402
from hcg.eval.stats import wilson_interval  # noqa: E402
from hcg.models.networks import load_networks, seeded_networks  # noqa: E402
from hcg.train.batches import load_expert_steps, split_episodes  # noqa: E402
from hcg.train.offline import imitation_loss  # noqa: E402
from hcg.video import read_frames  # noqa: E402

TINY = [
    "collect.clutter_scenes=24",
    "collect.single_scenes=4",
    "offline.policy_steps=160",
    "offline.bc_steps=10",
    "offline.single_steps=10",
    "offline.log_every=10",
    "offline.checkpoint_every=20",
    "offline.val_fraction=0.25",
    "online.envs=4",
    # 4 envs x the 50-step horizon: every actor has ended an episode (filled the replay) by 200.
    "online.env_steps=240",
    "online.warmup_steps=40",
    "online.updates_per_step=0.25",
    "online.log_every=40",
    "online.checkpoint_every=60",
    "eval.obstacle_counts=[3]",
    "eval.scenes_per_count=2",
    "eval.runs=1",
    "eval.envs=2",
    'eval.rows=["hcg","zero_latent","open_loop_expert"]',
    "eval.household_rows=[]",  # household runs the test rows
    "eval.validation_scenes_per_count=1",
    "eval.validation_runs=1",
    "eval.household_scenes_per_count=1",
    "eval.household_runs=1",
    'eval.validation_rows=["hcg","zero_latent"]',
    "eval.diversity_scenes=2",
    "eval.video_episodes=1",
]


def hcg_cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "hcg", *args]


def sets(items: list[str]) -> list[str]:
    return [x for item in items for x in ("--set", item)]


@pytest.fixture(scope="module")
def datasets(server, tmp_path_factory):
    root = tmp_path_factory.mktemp("hcg-data")
    common = ["--num-points", "512", "--envs", "2", "--perturb", "0.2"]
    for name, extra in (
        ("clutter", ["--scenes", "24", "--obstacles", "3-5"]),
        ("single", ["--scenes", "4", "--seed", "1000000", "--obstacles", "0"]),
    ):
        subprocess.run(
            hcg_cli("collect", server.address, "--out", str(root / name), *extra, *common),
            check=True,
            capture_output=True,
            timeout=300,
        )
    return root / "clutter", root / "single"


def test_config_presets_and_errors(tmp_path):
    small, paper = cfg.load("cpu-small"), cfg.load("paper")
    assert small.model == "cpu_small" and paper.model == "paper"
    assert paper.collect.num_points == 4096 and small.collect.num_points == 512
    # cpu-long is cpu-small's recipe with more data and training, evaluated on the same scenes.
    long = cfg.load("cpu-long")
    assert long.model == small.model and long.model_options == small.model_options
    assert long.eval == small.eval and long.collect.num_points == small.collect.num_points
    assert long.collect.clutter_scenes == 2 * small.collect.clutter_scenes
    assert long.dagger.rounds > small.dagger.rounds
    assert long.offline.policy_steps == 2 * small.offline.policy_steps
    # A file laid over a preset ("base") holds only what differs from it.
    (tmp_path / "short.json").write_text('{"base": "cpu-small", "offline": {"policy_steps": 7}}')
    short = cfg.load(tmp_path / "short.json").to_dict()
    assert short == cfg.load("cpu-small", ["offline.policy_steps=7"]).to_dict()
    assert cfg.load("cpu-small", ["offline.policy_steps=7"]).offline.policy_steps == 7
    with pytest.raises(ValueError, match="offline.polcy_steps"):
        cfg.load("cpu-small", ["offline.polcy_steps=7"])
    with pytest.raises(ValueError, match="unknown preset"):
        cfg.load("gpu-huge")
    # One model option is laid over the preset's others; a whole dict replaces them.
    one = cfg.load("cpu-small", ["model_options.plan_poses=false"]).model_options
    assert one == {**small.model_options, "plan_poses": False}
    whole = cfg.load("cpu-small", ['model_options={"plan_poses": false}']).model_options
    assert whole == {"plan_poses": False}
    small.save(tmp_path / "c.json")
    assert cfg.load(tmp_path / "c.json").to_dict() == small.to_dict()
    # A latent scale that is not a finite number >= 0 is refused when an agent is made.
    from hcg.agent.agent import Agent

    nets = seeded_networks(small.model_config(), 0)
    for bad in ("-0.5", "NaN", '"big"'):
        config = cfg.load("cpu-small", [f"online.latent_scale={bad}"])
        with pytest.raises(ValueError, match="online.latent_scale"):
            Agent(nets, "hcg", config, 2, torch.device("cpu"))
    # Acting greedily draws at the scale (0: the prior's mean, 8 equal latents); exploring, as
    # the online phase does, draws from the whole prior.
    zero = cfg.load("cpu-small", ["online.latent_scale=0"])
    rng = np.random.default_rng(0)
    obs = {
        "points": rng.normal(0, 0.2, (2, 512, 4)).astype(np.float32),
        "joints": rng.normal(0, 0.5, (2, 9)).astype(np.float32),
        "remaining": np.array([50, 30]),
    }
    obs["points"][..., 3] = (rng.random((2, 512)) < 0.3).astype(np.float32)
    device = torch.device("cpu")
    greedy = Agent(nets.eval(), "hcg", zero, 2, device).choose_latents(obs, np.arange(2))[1]
    torch.testing.assert_close(greedy, greedy[:, :1].expand_as(greedy))
    exploring = Agent(nets, "hcg", zero, 2, device, explore=True).choose_latents(obs, np.arange(2))
    assert (exploring[1] - exploring[1][:, :1]).abs().amax() > 1e-4
    # The ``sampled`` mode (DAgger's second acting mode) holds one draw at the scale: at 0 the
    # critic's 8 candidates all equal it; at the unit scale it is a fresh draw per env.
    sampled = Agent(nets, "sampled", zero, 2, device).draw_latents(obs, np.arange(2))
    torch.testing.assert_close(sampled, greedy[:, 0])
    unit = Agent(nets, "sampled", small, 2, device, seed=3)
    assert (unit.draw_latents(obs, np.arange(2)) - sampled).abs().amax() > 1e-4
    # Online training before offline training is a clear error, not a traceback.
    result = subprocess.run(
        hcg_cli("train", "online", "127.0.0.1:1", "--run", str(tmp_path / "empty"), "--quiet"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1 and "run `train offline` first" in result.stderr


def test_train_resume_and_evaluate(server, datasets, tmp_path):
    clutter, single = datasets
    run = tmp_path / "run"
    offline = hcg_cli(
        "train",
        "offline",
        "--run",
        str(run),
        "--data",
        str(clutter),
        "--single-data",
        str(single),
        "--config",
        "cpu-small",
        "--quiet",
        *sets(TINY),
    )
    # Kill the first attempt once the policy phase has checkpointed, then resume it.
    proc = subprocess.Popen(offline, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = run / "checkpoints" / "offline_policy.pt"
    deadline = time.monotonic() + 240
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    proc.kill()
    proc.wait(timeout=30)
    assert ckpt.exists(), "no checkpoint before the kill"
    first_step = torch.load(ckpt, weights_only=True)["step"]
    assert first_step < 160
    # Continuing needs no --config; another config is refused.
    resumed = subprocess.run(
        hcg_cli(
            "train",
            "offline",
            "--run",
            str(run),
            "--data",
            str(clutter),
            "--single-data",
            str(single),
            "--quiet",
        ),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming at step {first_step} of 160" in resumed.stderr
    other = subprocess.run(
        hcg_cli(
            "train",
            "offline",
            "--run",
            str(run),
            "--data",
            str(clutter),
            "--quiet",
            "--set",
            "offline.policy_steps=5",
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert other.returncode == 1 and "another config" in other.stderr
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in records if r["phase"] == "offline/policy"]
    assert steps == list(range(10, 161, 10)), steps  # nothing lost, nothing twice
    assert {r["phase"] for r in records} >= {f"offline/{p}" for p in ("bc", "single")}
    # The sampler is trained inside the policy phase (Algorithm 1): its losses are logged there.
    policy_records = [r for r in records if r["phase"] == "offline/policy"]
    assert all({"kl", "recon", "sampled_action_loss"} <= set(r) for r in policy_records)

    # Learning: held-out steps, trained vs untrained networks and vs the zero latent.
    config = cfg.load(run / "config.json")
    device = torch.device("cpu")
    nets, trained = load_networks(config.model_config(), run / "models.pt", device)
    assert all(trained[p] for p in ("policy", "bc", "single"))
    _, val = split_episodes(
        load_expert_steps(clutter, config.offline.plan_steps),
        config.offline.val_fraction,
        config.seed,
    )
    b = val.batch(torch.arange(min(len(val), 256)), device)
    fresh = seeded_networks(config.model_config(), config.seed + 1)
    with torch.no_grad():

        def loss(n, zero=False):
            z = n.plan_encoder(b["points"], b["ee_from_plan"], b["plan_length"])
            return imitation_loss(n.policy, torch.zeros_like(z) if zero else z, b, config)[0]

        trained_loss, untrained_loss, zero_loss = loss(nets), loss(fresh), loss(nets, True)
    assert trained_loss < 0.5 * untrained_loss, (trained_loss, untrained_loss)
    assert trained_loss < zero_loss, (trained_loss, zero_loss)

    online = subprocess.run(
        hcg_cli("train", "online", server.address, "--run", str(run), "--quiet"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert online.returncode == 0, online.stderr
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    online_records = [r for r in records if r["phase"] == "online"]
    assert online_records and any("critic_loss" in r for r in online_records)
    assert (run / "learning_curves.png").stat().st_size > 10_000
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))

    result = subprocess.run(
        hcg_cli("eval", server.address, "--run", str(run), "--quiet"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    out = run / "eval"
    results = json.loads((out / "results.json").read_text())
    assert list(results["sets"]) == ["validation", "test", "household", "test_paper_rule"]
    # The paper's test rule: its one row, on the test set's scenes, in 70-step episodes.
    paper = results["sets"]["test_paper_rule"]
    assert [r["key"] for r in paper["rows"]] == ["hcg_paper_rule"]
    assert (
        paper["protocol"]["horizon"] == 70
        and paper["protocol"]["seed"] == (results["sets"]["test"]["protocol"]["seed"])
    )
    assert not any("horizon" in d for d in results["protocol"]["differs"])
    rows = {r["key"]: r for r in results["sets"]["test"]["rows"]}
    assert list(rows) == ["hcg", "zero_latent", "open_loop_expert"]
    for r in rows.values():
        e = r["endings"]
        assert r["episodes"] == 2 and set(r["by_obstacles"]) == {"3"}
        assert sum(v["count"] for v in e.values()) == 2
        assert r["success"]["count"] == e["success"]["count"]
        assert r["collision"]["count"] == e["collision"]["count"]
        expected_reward = (r["success"]["count"] - r["collision"]["count"]) / 2
        assert r["reward"]["mean"] == pytest.approx(expected_reward)
        assert (r["success"]["lo"], r["success"]["hi"]) == wilson_interval(r["success"]["count"], 2)
    assert rows["open_loop_expert"]["success"]["count"] >= 1  # the expert grasps these scenes
    assert rows["open_loop_expert"]["network_ms_per_step"] is None
    assert rows["hcg"]["network_ms_per_step"] > 0
    spread = rows["hcg"]["latent_spread"]
    assert spread["scenes"] == 2 and spread["latents"] == 8 and spread["end_spread_m"] >= 0
    episodes = [json.loads(x) for x in (out / "test" / "episodes.jsonl").read_text().splitlines()]
    # Every row ran on the same scenes.
    assert len({frozenset(e["seed"] for e in episodes if e["mode"] == m) for m in rows}) == 1
    assert "| HCG (full) |" in (out / "results.md").read_text()
    for png in ("eval_bars.png", "latent_plans.png", "test/eval_bars.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # A video per row of the test set: its first scene, a frame per observation, the outcome
    # held for a second; it decodes to exactly those frames.
    for key in rows:
        summary = json.loads((out / "test" / "videos" / f"{key}.json").read_text())
        (ep,) = summary["episodes"]
        assert ep["seed"] == min(e["seed"] for e in episodes if e["mode"] == key)
        assert summary["frames"] == ep["steps"] + summary["fps"]
        assert len(read_frames(out / "test" / "videos" / f"{key}.mp4")) == summary["frames"]
    assert not (out / "validation" / "videos").exists()
    # A second eval reuses every recorded episode and gives the same tables.
    again = subprocess.run(
        hcg_cli("eval", server.address, "--run", str(run), "--quiet"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert again.returncode == 0, again.stderr
    for name, count in (("validation", 2), ("test", 6), ("household", 3), ("test_paper_rule", 2)):
        assert len((out / name / "episodes.jsonl").read_text().splitlines()) == count, name
    second = json.loads((out / "results.json").read_text())
    for name in results["sets"]:
        assert second["sets"][name]["rows"] == results["sets"][name]["rows"], name
