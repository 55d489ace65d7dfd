"""The paper's test rule as one extra row (docs/evaluation.md#the-papers-test-rule): the mode
``hcg_paper_rule`` replans and switches by the env's steps left exactly as its table entry says
(a new latent every 12 steps while more than 28 of 70 are left, the switch on G with under 15
left, forced with under 5), on a real server's observation; the set ``test_paper_rule`` plays
the test set's scenes in 70-step pools, its rows paired with the test set's; the protocol
(2.1) accepts that set's horizon and no other, and keeps 2.0's sets, rows and frozen lists."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hcg import config as cfg
from hcg.agent.agent import Agent
from hcg.agent.modes import MODES, AgentMode
from hcg.eval import api, protocol
from hcg.eval.runner import eval_env
from hcg.eval.sets import set_plan
from hcg.models.networks import seeded_networks

TINY = [
    "eval.obstacle_counts=[3]",
    "eval.scenes_per_count=2",
    "eval.runs=1",
    "eval.envs=2",
    "eval.video_episodes=0",
    "eval.diversity_scenes=0",
]
HORIZON = 70


def acted_steps(mode: str, config, obs: dict, info: dict, env) -> tuple[list[int], int | None]:
    """Acts ``mode`` on the same real observation for a whole 70-step episode, its steps left
    counting down as the env's do: the steps it chose a latent at, and the first step at
    which every env had switched to the single-object policy (None: never)."""
    nets = seeded_networks(config.model_config(), 3)
    agent = Agent(nets, mode, config, env.num_envs, torch.device("cpu"), seed=1)
    agent.reset(np.ones(env.num_envs, bool))
    replanned, switched = [], None
    for t in range(HORIZON):
        seen = dict(obs, remaining=np.full_like(np.asarray(obs["remaining"]), HORIZON - t))
        before = agent.z.clone()
        agent.act(seen, info, env)
        if not torch.equal(before, agent.z):
            replanned.append(t)
        if switched is None and agent.switched.all():
            switched = t
        assert agent.switched.all() or not agent.switched.any()  # the same rule for each env
    return replanned, switched


def test_the_paper_rule_replans_and_switches_by_the_env_s_steps_left(server):
    config = cfg.load("cpu-small", TINY + ["online.option_threshold=2.0"])  # G never fires
    plan = set_plan(config, "test_paper_rule")
    env = eval_env(server.address, config, plan, 3)
    try:
        obs, info = env.reset(seed=plan.seeds(3, 0)[: env.num_envs])
        # The env's steps left: the horizon at the reset, one less each step (so step < 42 is
        # more than 28 left).
        assert np.asarray(obs["remaining"]).reshape(-1).tolist() == [HORIZON] * env.num_envs
        zero = np.zeros((env.num_envs, 6), np.float32)
        for _ in range(3):
            after, *_ = env.step(zero)
        assert np.asarray(after["remaining"]).reshape(-1).tolist() == [HORIZON - 3] * 2

        # A classifier that never fires: the switch is forced with 4 steps left (step 66);
        # latents at steps 0, 12, 24, 36 only (none once 28 or fewer are left).
        assert acted_steps("hcg_paper_rule", config, obs, info, env) == ([0, 12, 24, 36], 66)
        # A classifier that always fires: the switch as soon as fewer than 15 are left.
        fires = cfg.load("cpu-small", TINY + ["online.option_threshold=-1.0"])
        assert acted_steps("hcg_paper_rule", fires, obs, info, env) == ([0, 12, 24, 36], 56)
        # HCG under the protocol's rule on the same steps: replans to the end, and its switch
        # waits on G in its plan window, never forced.
        assert acted_steps("hcg", config, obs, info, env) == ([0, 12, 24, 36, 48, 60], None)
    finally:
        env.close()


def test_the_paper_rule_set_plays_the_test_scenes_in_70_step_pools(server):
    config = cfg.load("cpu-small", TINY)
    paper, test = set_plan(config, "test_paper_rule"), set_plan(config, "test")
    assert paper.rows == ("hcg_paper_rule",) and test.rows != paper.rows
    assert (paper.spec.object_set, paper.spec.split) == (test.spec.object_set, test.spec.split)
    for k in paper.obstacle_counts:
        for r in range(paper.runs):
            assert paper.seeds(k, r) == test.seeds(k, r)
    standard = protocol.standard_config()
    a, b = set_plan(standard, "test_paper_rule"), set_plan(standard, "test")
    assert (a.seed, a.scenes_per_count, a.runs) == (b.seed, b.scenes_per_count, b.runs)
    assert a.episodes_per_row == 300
    # Its rows are configurable like the other sets'.
    both = cfg.load("cpu-small", TINY + ['eval.paper_rule_rows=["hcg_paper_rule","hcg"]'])
    assert set_plan(both, "test_paper_rule").rows == ("hcg_paper_rule", "hcg")
    with pytest.raises(ValueError, match="unknown eval rows"):
        set_plan(cfg.load("cpu-small", ['eval.paper_rule_rows=["paper"]']), "test_paper_rule")
    # Its pools run 70 steps, the test set's the protocol's 50, on the same scenes.
    seen = {}
    for plan in (paper, test):
        env = eval_env(server.address, config, plan, 3, grouping=False)
        try:
            obs, info = env.reset(seed=plan.seeds(3, 0)[: env.num_envs])
            seen[plan.name] = (int(env.pool_options.horizon), obs, info)
        finally:
            env.close()
    assert seen["test_paper_rule"][0] == HORIZON and seen["test"][0] == 50
    (_, obs_a, info_a), (_, obs_b, info_b) = seen["test_paper_rule"], seen["test"]
    assert np.array_equal(obs_a["points"], obs_b["points"])
    assert np.array_equal(info_a["world_from_ee"], info_b["world_from_ee"])


def test_an_evaluation_records_each_set_s_horizon_and_the_protocol_checks_it(server, tmp_path):
    class Still:
        """Holds the hand still: every episode lasts the pool's horizon."""

        name = "still"

        def act(self, obs: dict) -> np.ndarray:
            return np.zeros((len(obs["points"]), 6), np.float32)

    config = cfg.load("cpu-small", TINY)
    results = api.evaluate_policy(
        Still(),
        server.address,
        sets=["test", "test_paper_rule"],
        out_dir=tmp_path / "eval",
        config=config,
        progress=False,
    )
    steps = {
        name: [r["endings"]["timeout"]["count"] for r in s["rows"]]
        for name, s in results["sets"].items()
    }
    assert steps == {"test": [2], "test_paper_rule": [2]}  # both timed out, at their horizons
    assert results["sets"]["test_paper_rule"]["protocol"]["horizon"] == HORIZON
    differs = results["protocol"]["differs"]
    assert differs and not any("horizon" in d for d in differs)  # only the tiny sizes differ
    # Its rows paired with the test set's, scene by scene (the same two seeds).
    across = results["sets"]["test_paper_rule"]["paired_across"]
    assert across["set"] == "test" and across["rows"]["still"]["still"]["all"]["scenes"] == 2
    md = (tmp_path / "eval" / "results.md").read_text()
    assert "Episodes here run to 70 steps on the test set's scenes" in md
    assert "Paired with the test set's rows on the same scenes" in md

    # The check: the declared horizon passes, any other for that set or another set's fails.
    standard = protocol.standard_config()
    names = ["test", "test_paper_rule"]

    def horizons(**h):
        return protocol.conformance(standard, names, {"horizon": 50, "horizons": h})["differs"]

    assert horizons(test=[50], test_paper_rule=[70]) == []
    assert horizons(test_paper_rule=[60]) == ["test_paper_rule horizon [60] (protocol 70)"]
    assert horizons(test=[70]) == ["test horizon [70] (protocol 50)"]
    assert horizons(test_paper_rule=[70, 50]) == ["test_paper_rule horizon [70, 50] (protocol 70)"]
    assert protocol.conformance(standard, names, {"horizon": 70})["differs"] == [
        "horizon 70 (protocol 50)"
    ]


def test_protocol_2_1_only_adds_the_paper_rule():
    lock = protocol.read_lock()
    assert protocol.VERSION == "2.1" and lock["digests"]["2.0"].startswith("5776a9c19d7a")
    old = protocol.released_definition("2.0")
    new = protocol.definition()
    # Everything 2.0 fixed is fixed alike; 2.1 adds one set and one row.
    for key, value in old["definition"].items():
        if key in ("sets", "rows"):
            assert {k: new[key][k] for k in value} == value, key
        else:
            assert new[key] == value, key
    assert set(new["sets"]) - set(old["definition"]["sets"]) == {"test_paper_rule"}
    assert set(new["rows"]) - set(old["definition"]["rows"]) == {"hcg_paper_rule"}
    assert new["sets"]["test_paper_rule"] | {"horizon": 0} == {
        **new["sets"]["test"], "label": new["sets"]["test_paper_rule"]["label"],
        "horizon": 0, "scenes_of": "test",
    }  # fmt: skip
    rule = new["rows"]["hcg_paper_rule"]
    assert (rule["replan_above_remaining"], rule["switch_remaining"]) == (28, 15)
    assert rule["force_switch_remaining"] == 5 and rule["option"] and rule["latent"] == "critic"
    # Nothing re-frozen: 2.0's lists, and the new set has the test set's subset.
    assert lock["expert_solved"] == old["expert_solved"]
    assert lock["expert_solved_by"]["carried_from"] == "2.0"
    assert protocol.frozen_sets() == ["validation", "test", "household"]
    assert protocol.expert_solved("test_paper_rule") == protocol.expert_solved("test")
    assert len(protocol.expert_solved("test")) == 261


def test_the_rule_fields_are_checked():
    assert all(
        not (m.replan_above_remaining or m.switch_remaining or m.force_switch_remaining)
        for name, m in MODES.items()
        if name != "hcg_paper_rule"
    )
    with pytest.raises(ValueError, match="needs option=True"):
        AgentMode("x", "x", "critic", "every", False, "policy", force_switch_remaining=5)
    with pytest.raises(ValueError, match="must be >= 0"):
        AgentMode("x", "x", "critic", "every", True, "policy", switch_remaining=-1)
    with pytest.raises(ValueError, match="remaining steps"):
        MODES["hcg_paper_rule"].replans_at(12, 12)
    assert MODES["hcg_paper_rule"].replans_at(36, 12, 34)
    assert not MODES["hcg_paper_rule"].replans_at(48, 12, 22)
