"""DAgger against the real server: a round stores the states the learner visited, each labelled
with exactly the plan the server's expert makes from that state (checked by replaying the
stored actions on the same scene and asking the expert again), in the dataset format, with
its provenance, and resumably."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import hcg  # noqa: E402
from hcg import config as cfg  # noqa: E402
from hcg.data import ExpertDataset  # noqa: E402
from hcg.models.networks import save_networks, seeded_networks  # noqa: E402
from hcg.train.dagger import acting_modes, dagger_round, expert_label  # noqa: E402


@pytest.fixture
def tiny_run(tmp_path):
    config = cfg.load(
        "cpu-small",
        [
            "dagger.episodes=3",
            "dagger.single_episodes=2",
            "dagger.envs=2",
            "collect.obstacles=[3,4]",
            # The server's own approach corridor (the preset widens it; the test below does).
            "dagger.approach_rad=null",
            "dagger.approach_lateral_m=null",
            # No learned grasp requests: a replay then needs only the stored actions.
            "online.grasp_threshold=2.0",
        ],
    )
    run = tmp_path / "run"
    run.mkdir()
    config.save(run / "config.json")
    save_networks(seeded_networks(config.model_config(), 0), run / "models.pt", {"policy": True})
    return run, config


def replay_and_compare(address, config, kind, episode, **corridor) -> int:
    """Replays ``episode``'s executed actions on its scene; at each stored step the expert's
    plan from the replayed state (with the approach ``corridor``) must give the stored labels.
    Returns the steps compared."""
    env = hcg.make_vec(address, 1, seed=0, **config.scene_options(single=kind == "single"))
    try:
        obs, info = env.reset(seed=[int(episode["scene_seed"])])
        compared = 0
        for t in range(len(episode["remaining"])):
            if int(obs["remaining"][0]) != int(episode["remaining"][t]):
                break  # a step without a plan was executed but not stored: stop here
            np.testing.assert_array_equal(obs["points"][0], episode["points"][t])
            # A generous budget: the plan is the same however long the search may take, and
            # a loaded machine must not make the replay miss the plan the round found.
            plan = env.expert_plan(time_budget_s=5.0, **corridor)[0]
            assert plan["found"]
            label = expert_label(np.asarray(info["world_from_ee"][0]), plan)
            np.testing.assert_allclose(
                episode["expert_action"][t], label["expert_action"], atol=1e-6
            )
            np.testing.assert_allclose(episode["expert_goal"][t], label["expert_goal"], atol=1e-6)
            assert bool(episode["expert_grasp"][t]) == label["expert_grasp"]
            k = int(episode["plan_length"][t])
            assert k == label["plan_length"]
            np.testing.assert_allclose(
                episode["ee_from_plan"][t][:k], label["ee_from_plan"], atol=1e-5
            )
            compared += 1
            obs, _, term, trunc, info = env.step(episode["executed_action"][t][None])
            if term[0] or trunc[0]:
                break
        return compared
    finally:
        env.close()


def test_dagger_round_labels_are_the_experts_plans(server, tiny_run):
    run, config = tiny_run
    out = dagger_round(server.address, run, config, torch.device("cpu"), "clutter", 1, False)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["source"] == "dagger" and meta["rollout"]["round"] == 1
    assert meta["rollout"]["acting"] == "expert_plan"
    assert meta["rollout"]["corridor"] == {}  # the server's own
    assert meta["policy"]["phases_trained"] == ["policy"]
    data = ExpertDataset(out)
    index = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(e["scene_seed"] for e in index) == [2_100_000, 2_100_001, 2_100_002]
    assert len(data) >= 1
    compared = sum(
        replay_and_compare(server.address, config, "clutter", data.episode(i))
        for i in range(len(data))
    )
    assert compared >= 3
    # The learner's own actions were executed, not the expert's.
    ep = data.episode(0)
    assert not np.allclose(ep["executed_action"], ep["expert_action"])
    # A rerun finds every seed stored and adds nothing.
    lines = (out / "episodes.jsonl").read_text()
    dagger_round(server.address, run, config, torch.device("cpu"), "clutter", 1, False)
    assert (out / "episodes.jsonl").read_text() == lines


def test_widened_corridor_labels_are_the_widened_experts_plans(server, tiny_run):
    run, _ = tiny_run
    corridor = {"approach_rad": 0.6, "approach_lateral_m": 0.04}
    config = cfg.load(run / "config.json", [f"dagger.{k}={v}" for k, v in corridor.items()])
    out = dagger_round(server.address, run, config, torch.device("cpu"), "clutter", 1, False)
    assert json.loads((out / "meta.json").read_text())["rollout"]["corridor"] == corridor
    data = ExpertDataset(out)
    compared = sum(
        replay_and_compare(server.address, config, "clutter", data.episode(i), **corridor)
        for i in range(len(data))
    )
    assert compared >= 3


def test_single_object_round_has_no_obstacles(server, tiny_run):
    run, config = tiny_run
    out = dagger_round(server.address, run, config, torch.device("cpu"), "single", 1, False)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["rollout"]["acting"] == "single"
    assert meta["options"]["max_obstacles"] == 0
    data = ExpertDataset(out)
    assert len(data) >= 1
    ep = data.episode(0)
    assert (ep["points"][..., 3] < 0.5).all()  # every point is on the target


def test_sampled_episodes_are_spread_over_the_round_and_labelled_alike(server, tiny_run):
    run, config = tiny_run
    seeds = list(range(128))
    quarter = cfg.load("cpu-small", ["dagger.sampled_fraction=0.25"])
    quarter = acting_modes(quarter, "clutter", seeds)
    picked = [s for s in seeds if quarter[s] == "sampled"]
    assert len(picked) == 32 and picked[:3] == [3, 7, 11]  # every fourth, not the first 32
    assert set(acting_modes(config, "clutter", seeds).values()) == {"expert_plan"}
    half = cfg.load("cpu-small", ["dagger.sampled_fraction=0.5"])
    assert set(acting_modes(half, "single", seeds).values()) == {"single"}
    for bad in ("1.5", "-0.1", "NaN"):
        with pytest.raises(ValueError, match="sampled_fraction"):
            acting_modes(cfg.load("cpu-small", [f"dagger.sampled_fraction={bad}"]), "clutter", [0])
    # A round with the sampler acting on the second of its 3 episodes: each episode's mode is in
    # the index, and the sampled one's labels are still the expert's plans from its states.
    config.dagger.sampled_fraction = 0.5
    out = dagger_round(server.address, run, config, torch.device("cpu"), "clutter", 2, False)
    index = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert {e["scene_seed"]: e["acting"] for e in index} == {
        2_200_000: "expert_plan",
        2_200_001: "sampled",
        2_200_002: "expert_plan",
    }
    assert json.loads((out / "meta.json").read_text())["rollout"]["sampled_fraction"] == 0.5
    data = ExpertDataset(out)
    sampled = [i for i in range(len(data)) if data.episode(i)["scene_seed"] == 2_200_001]
    assert sampled, "the sampled episode stored no labelled state"
    ep = data.episode(sampled[0])
    assert replay_and_compare(server.address, config, "clutter", ep) >= 1
