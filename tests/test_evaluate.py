"""The evaluation's pieces that need no server: the Wilson interval and McNemar test, the
endings table, a set's summary and the markdown of several sets from synthetic episodes, the
scene sets' seeds, the slot-refilling episode runner on a fake env, and the latent-plan spread
on small untrained networks."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import matplotlib  # noqa: F401  (the train extra; setup.sh installs it)
import numpy as np
import pytest
import torch
from test_hand_geometry import DOCUMENTED_HAND  # noqa: E402  (hcg_core's hand)
from test_train_parts import synthetic_obs  # noqa: E402  (the same synthetic clouds)

from hcg.agent.agent import Agent  # noqa: E402
from hcg.agent.imagine import imagine_latent_plans  # noqa: E402
from hcg.config import load  # noqa: E402
from hcg.eval import report, runner, sets, stats, summary  # noqa: E402
from hcg.eval import spread as spreads  # noqa: E402
from hcg.models.networks import seeded_networks  # noqa: E402

SMALL = [
    "eval.obstacle_counts=[3,5]",
    "eval.scenes_per_count=4",
    "eval.runs=2",
    "eval.validation_scenes_per_count=2",
    "eval.validation_runs=1",
    'eval.rows=["hcg","bc","open_loop_expert"]',
    'eval.validation_rows=["hcg","bc"]',
]


def test_wilson_interval_against_hand_computed_values():
    # 3 of 10, z = 1.96: p = 0.3, z^2/n = 0.38416, centre = 0.49208 / 1.38416 = 0.35551,
    # half = 1.96 / 1.38416 * sqrt(0.021 + 0.009604) = 0.24772.
    lo, hi = stats.wilson_interval(3, 10, z=1.96)
    assert lo == pytest.approx(0.10779, abs=1e-4) and hi == pytest.approx(0.60323, abs=1e-4)
    # None of 10: lo = 0, hi = z^2 / (n + z^2) = 3.8416 / 13.8416.
    assert stats.wilson_interval(0, 10, z=1.96) == (0.0, pytest.approx(0.27754, abs=1e-4))
    lo, hi = stats.wilson_interval(10, 10, z=1.96)
    assert hi == 1.0 and lo == pytest.approx(1 - 0.27754, abs=1e-4)
    # The default z is the 95% quantile; more episodes, a narrower interval around the rate.
    assert stats.wilson_interval(3, 10) == pytest.approx((0.10779, 0.60323), abs=1e-4)
    lo1, hi1 = stats.wilson_interval(30, 100)
    assert lo1 < 0.3 < hi1 and hi1 - lo1 < 0.60323 - 0.10779
    assert stats.wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        stats.wilson_interval(11, 10)


def test_mcnemar_exact():
    assert stats.mcnemar_exact(0, 0) == 1.0
    assert stats.mcnemar_exact(5, 0) == pytest.approx(2 / 32)  # five heads of five, two-sided
    assert stats.mcnemar_exact(0, 5) == pytest.approx(2 / 32)
    assert stats.mcnemar_exact(3, 3) == 1.0
    # 1 of 8 discordant the other way: 2 * (1 + 8) / 256.
    assert stats.mcnemar_exact(7, 1) == pytest.approx(18 / 256)


def test_endings_table_counts_and_fractions():
    names = ["success"] * 3 + ["collision"] * 2 + ["timeout", "failed_grasp", "weird"]
    table = summary.endings_table([{"termination": t} for t in names])
    assert list(table)[:6] == list(summary.ENDINGS) and list(table)[6:] == ["weird"]
    assert table["success"] == {"count": 3, "fraction": 3 / 8}
    assert table["collision"]["count"] == 2 and table["timeout"]["count"] == 1
    assert table["dropped"] == {"count": 0, "fraction": 0.0}
    assert sum(v["count"] for v in table.values()) == len(names)
    assert summary.endings_table([])["success"] == {"count": 0, "fraction": None}


def synthetic_done(plan: sets.SetPlan, outcome, real=None) -> dict:
    """Every episode of `plan`: outcome(mode, k, run, i) -> termination name."""
    done = {}
    for mode in plan.rows:
        for k in plan.obstacle_counts:
            for run in range(plan.runs):
                for i, seed in enumerate(plan.seeds(k, run)):
                    t = outcome(mode, k, run, i)
                    ep = {
                        "seed": seed,
                        "success": float(t == "success"),
                        "collision": float(t == "collision"),
                        "reward": 1.0 if t == "success" else -1.0 if t == "collision" else 0.0,
                        "steps": 20,
                        "termination": t,
                        "mode": mode,
                        "set": plan.name,
                        "obstacles": k,
                        "run": run,
                        "network_ms": 2.0,
                    }
                    if real is not None:
                        ep["obstacles_real"] = real(k, i)
                    done[(mode, seed)] = ep
    return done


def outcome(mode, k, run, i):
    if mode == "open_loop_expert":
        return "success"
    if mode == "hcg":  # scenes 0 and 1 solved in every run and count, scene 3 collides
        return "success" if i < 2 else "collision" if i == 3 else "timeout"
    return "success" if i == 0 else "failed_grasp"  # bc: only scene 0


def test_set_summary_rates_endings_counts_and_pairs():
    config = load("cpu-small", SMALL)
    plan = sets.set_plan(config, "test")
    assert plan.seed == 800_000 and plan.episodes_per_row == 16
    assert plan.seeds(5, 1) == [801_500, 801_501, 801_502, 801_503]
    results = summary.summarise_set(plan, synthetic_done(plan, outcome))
    rows = {r["key"]: r for r in results["rows"]}
    assert list(rows) == ["hcg", "bc", "open_loop_expert"]
    hcg = rows["hcg"]
    assert hcg["episodes"] == 16
    assert hcg["success"]["count"] == 8 and hcg["success"]["rate"] == 0.5
    assert (hcg["success"]["lo"], hcg["success"]["hi"]) == stats.wilson_interval(8, 16)
    assert hcg["collision"]["count"] == 4
    assert hcg["reward"]["mean"] == pytest.approx((8 - 4) / 16)
    assert hcg["reward"]["se"] == pytest.approx(np.std([1] * 8 + [-1] * 4 + [0] * 4, ddof=1) / 4)
    assert hcg["per_run"]["success"] == [0.5, 0.5] and hcg["success_std"] == 0.0
    assert hcg["endings"]["timeout"] == {"count": 4, "fraction": 0.25}
    assert set(hcg["by_obstacles"]) == {"3", "5"}
    assert hcg["by_obstacles"]["5"]["success"]["count"] == 4
    assert results["protocol"]["obstacle_counts_from"] == "asked"
    # Paired on the same scenes: HCG solves scenes 0 and 1, BC only scene 0.
    pair = rows["bc"]["paired_vs_hcg"]
    assert pair == {
        "scenes": 16,
        "both": 4,
        "only_reference": 4,
        "only_this": 0,
        "neither": 8,
        "p_mcnemar": pytest.approx(2 / 16),
    }
    assert "paired_vs_hcg" not in hcg
    assert rows["open_loop_expert"]["success"]["lo"] > 0.75
    # Episodes outside the plan's seeds (an earlier, larger protocol) are not counted.
    done = synthetic_done(plan, outcome)
    done[("hcg", 999)] = dict(done[("hcg", plan.seeds(3, 0)[0])], seed=999)
    assert summary.summarise_set(plan, done)["rows"][0]["episodes"] == 16


def test_rows_by_the_obstacles_a_scene_really_holds():
    config = load("cpu-small", SMALL)
    plan = sets.set_plan(config, "test")
    # Scene 3 of each count holds one obstacle fewer than asked.
    done = synthetic_done(plan, outcome, real=lambda k, i: k - 1 if i == 3 else k)
    results = summary.summarise_set(plan, done)
    assert results["protocol"]["obstacle_counts_from"] == "scene"
    assert results["protocol"]["episodes_with_other_count"] == 3 * 2 * 2
    by = results["rows"][0]["by_obstacles"]
    assert {k: v["episodes"] for k, v in by.items()} == {"2": 2, "3": 6, "4": 2, "5": 6}
    assert by["2"]["success"]["count"] == 0  # HCG's scene 3 collides
    text = report.markdown_set(results)
    assert "counts are those the scenes really hold" in text and "| 2 | 3 | 4 | 5 |" in text


def test_markdown_and_pictures_of_several_sets(tmp_path):
    config = load("cpu-small", SMALL)
    per_set = {}
    for name in ("validation", "test", "household"):
        plan = sets.set_plan(config, name)
        per_set[name] = summary.summarise_set(plan, synthetic_done(plan, outcome))
    spread = spreads.latent_spread_summary(
        [
            {"end_spread_m": 0.01, "goal_spread_m": 0.02, "travel_m": 0.1, "q_span": 0.003,
             "latents": 8},
            {"end_spread_m": 0.03, "goal_spread_m": 0.04, "travel_m": 0.2, "q_span": 0.001,
             "latents": 8},
        ]
    )  # fmt: skip
    per_set["test"]["rows"][0]["latent_spread"] = spread
    combined = {
        "title": "HCG evaluation: validation, test, household",
        "preset": "cpu-small",
        "device": "cpu",
        "trained": {"policy": True, "critic": False},
        "protocol": {"sets": list(per_set)},
        "sets": per_set,
    }
    json.dumps(combined, allow_nan=False)  # strict JSON: no NaN anywhere
    text = report.markdown(combined)
    assert text.startswith("# HCG evaluation")
    assert "| policy | validation | test | household |" in text
    # Validation has no expert row: its cell says so.
    expert = next(line for line in text.splitlines() if line.startswith("| expert, planned once"))
    assert expert.split("|")[2].strip() == "-"
    across = next(line for line in text.splitlines() if line.startswith("| HCG (full) |"))
    assert across.split("|")[3].strip() == "0.500 [0.280, 0.720] (16)"  # test: 8 of 16
    for name in ("validation", "test", "household"):
        assert f"## Evaluation set {name}:" in text
    assert text.count("Every row ran on exactly these scenes") == 3
    assert "| policy | success | collision | timeout | failed_grasp | dropped | unstable |" in text
    assert "| HCG (full) | 8 (0.50) | 4 (0.25) | 4 (0.25) | 0 (0.00) |" in text
    assert "counts are as asked" in text
    assert "Latent plan diversity (HCG): on 2 test scenes, 8 sampled latents" in text
    # The line names the scale HCG drew at: 1 where the spreads carry none, 0 as 0.
    assert "latents (c ~ N(0, 1^2 I), as HCG draws them)" in text
    at_mean = spreads.latent_spread_summary([dict(spread["per_scene"][0], latent_scale=0.0)])
    assert "(c ~ N(0, 0^2 I)," in report.spread_line(at_mean)
    learned = spreads.latent_spread_summary([dict(spread["per_scene"][0], learned_prior=True)])
    assert "(c = m(s) + 1 s(s) eps from the learned prior p(c | s)," in report.spread_line(learned)
    assert "2.00 cm apart" in text and "span 0.0020" in text
    assert "plans once, on the first step, from the simulator's privileged state" in text
    assert "p: two-sided exact McNemar" in text
    # One set on its own, as OUT/<set>/results.md.
    assert report.markdown_set(per_set["test"], level=1).startswith("# Evaluation set test:")
    from hcg.eval.plots import eval_bars

    for name, res in (("combined", combined), ("test", per_set["test"])):
        out = eval_bars(res, tmp_path / f"{name}.png")
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_set_plans_and_their_seeds():
    config = load("cpu-small", SMALL)
    plans = {name: sets.set_plan(config, name) for name in sets.EVAL_SETS}
    assert plans["validation"].spec.split == "validation"
    assert plans["validation"].rows == ("hcg", "bc")
    assert plans["household"].spec.object_set == "household"
    assert plans["validation"].episodes_per_row == 4
    seeds = {
        name: {s for k in p.obstacle_counts for r in range(p.runs) for s in p.seeds(k, r)}
        for name, p in plans.items()
    }
    assert not (seeds["validation"] & seeds["test"]) and not (seeds["test"] & seeds["household"])
    assert plans["validation"].seed == 900_000 and min(seeds["validation"]) == 900_300
    # Explicit rows replace every set's.
    assert sets.set_plan(config, "validation", ["bc"]).rows == ("bc",)
    with pytest.raises(ValueError, match="unknown eval set"):
        sets.set_plan(config, "train")
    with pytest.raises(ValueError, match="unknown eval rows"):
        sets.set_plan(config, "test", ["oracle"])
    with pytest.raises(ValueError, match="scenes per count"):
        sets.set_plan(load("cpu-small", ["eval.scenes_per_count=101"]), "test")
    # Validation scenes must not be training scenes.
    clash = load("cpu-small", ["eval.seed=-399500"])  # validation from 500: clutter 0..799
    with pytest.raises(ValueError, match="clutter training seeds"):
        sets.set_plan(clash, "validation")


@pytest.mark.parametrize("preset", ["cpu-small", "paper"])
def test_every_preset_plans_its_sets_on_scenes_its_training_never_sees(preset):
    from hcg.config import preset_names

    assert preset in preset_names()
    config = load(preset)
    plans = {name: sets.set_plan(config, name) for name in sets.EVAL_SETS}  # raises on a clash
    assert plans["test"].episodes_per_row >= 300
    assert plans["validation"].spec.split == "validation" and plans["test"].spec.split == "test"
    # Protocol 2.0: no stage trains on the validation objects.
    assert config.collect.split == "fit"


class FakeEnv:
    """Episodes whose length is the seed mod 7 + 1 steps; success when the seed is even."""

    def __init__(self, num_envs: int, horizon: int = 50):
        self.num_envs = num_envs
        self.pool_options = SimpleNamespace(horizon=horizon)
        self.seed = np.zeros(num_envs, np.int64)
        self.t = np.zeros(num_envs, np.int64)
        self.resets: list[list[int]] = []

    def _obs(self):
        obs = {"remaining": (50 - self.t).astype(np.uint32)}
        info = {"world_from_ee": np.broadcast_to(np.eye(4), (self.num_envs, 4, 4))}
        return obs, info

    def reset(self, seed, options=None):
        ids = np.arange(self.num_envs)
        if options and "reset_mask" in options:
            ids = np.flatnonzero(options["reset_mask"])
        assert len(seed) == len(ids)
        self.seed[ids], self.t[ids] = seed, 0
        self.resets.append([int(s) for s in seed])
        return self._obs()

    def step(self, actions, grasp=None):
        self.t += 1
        end = self.t >= self.seed % 7 + 1
        success = end & (self.seed % 2 == 0)
        names = np.where(end, np.where(success, "success", "timeout"), "")
        info = {
            "success": success,
            "collision": np.zeros(self.num_envs, bool),
            "step": self.t.copy(),
            "termination_name": names,
            "num_obstacles": self.seed % 3,
        }
        obs, extra = self._obs()
        info.update(extra)
        reward = success.astype(np.float32)
        return obs, reward, end & success, end & ~success, info


class CountingAgent:
    def __init__(self):
        self.begun = []

    def reset(self, mask):
        self.begun.append(np.asarray(mask).copy())

    def act(self, obs, info, env, active):
        return np.zeros((env.num_envs, 6), np.float32), np.zeros(env.num_envs, bool)


def test_run_episodes_refills_envs_as_episodes_end():
    env, agent = FakeEnv(3), CountingAgent()
    seeds = [10, 11, 12, 13, 14, 15, 16]
    seen = []
    episodes = runner.run_episodes(env, agent, seeds, on_episode=lambda ep: seen.append(ep["seed"]))
    assert [ep["seed"] for ep in episodes] == seeds  # in the order asked, each once
    assert sorted(seen) == seeds and seen != seeds  # reported as they end
    for ep in episodes:
        assert ep["steps"] == ep["seed"] % 7 + 1
        assert ep["success"] == float(ep["seed"] % 2 == 0)
        assert ep["termination"] == ("success" if ep["seed"] % 2 == 0 else "timeout")
        assert ep["obstacles_real"] == ep["seed"] % 3
    # First all envs, then only the envs that had ended, with the next seeds.
    assert env.resets[0] == [10, 11, 12]
    assert sorted(s for r in env.resets[1:] for s in r) == [13, 14, 15, 16]
    assert all(m.sum() == len(r) for m, r in zip(agent.begun[1:], env.resets[1:], strict=True))
    # Fewer seeds than envs: the spare envs are padded and not reported.
    assert [ep["seed"] for ep in runner.run_episodes(FakeEnv(4), CountingAgent(), [20])] == [20]
    assert runner.run_episodes(FakeEnv(2), CountingAgent(), []) == []


def test_run_episodes_refuses_an_episode_that_never_ends():
    env = FakeEnv(1, horizon=2)  # seed 6 takes 7 steps, past horizon + 1
    with pytest.raises(RuntimeError, match="did not end"):
        runner.run_episodes(env, CountingAgent(), [6])


def test_latent_spread_on_small_untrained_networks():
    config = load("cpu-small")
    nets = seeded_networks(config.model_config(), 0).eval()
    device = torch.device("cpu")
    obs = synthetic_obs(2)
    world = np.broadcast_to(np.eye(4), (2, 4, 4)).copy()
    world[:, :3, 3] = [(0.4, 0.0, 0.5), (0.3, 0.1, 0.45)]
    agent = Agent(nets, "hcg", config, 2, device, seed=3)
    tcp = DOCUMENTED_HAND.tcp_in_hand_m
    s = spreads.latent_spread(agent, obs, world, steps=4, tcp_in_hand_m=tcp)
    n = config.online.num_latents
    assert s["scenes"] == 2 and s["latents"] == n and s["steps"] == 4
    for scene in s["per_scene"]:
        assert scene["end_spread_m"] > 0 and scene["q_span"] >= 0 and scene["travel_m"] > 0
    assert s["end_spread_m"] == pytest.approx(np.mean([x["end_spread_m"] for x in s["per_scene"]]))
    # The same numbers by hand from the same draws.
    paths, goals, q, _ = imagine_latent_plans(Agent(nets, "hcg", config, 2, device, seed=3), obs,
                                              world[0], 0, 4, tcp_in_hand_m=tcp)  # fmt: skip
    ends = paths[:, -1]
    d = [np.linalg.norm(ends[i] - ends[j]) for i in range(n) for j in range(i + 1, n)]
    assert s["per_scene"][0]["end_spread_m"] == pytest.approx(np.mean(d), rel=1e-5)
    assert s["per_scene"][0]["q_span"] == pytest.approx(float(q.max() - q.min()), rel=1e-5)
    # One latent: no spread at all.
    one = load("cpu-small", ["online.num_latents=1"])
    s1 = spreads.latent_spread(
        Agent(nets, "hcg", one, 2, device), obs, world, env_ids=[1], steps=2, tcp_in_hand_m=tcp
    )
    assert s1["per_scene"][0]["end_spread_m"] == 0.0 and s1["q_span"] == 0.0
    assert math.isfinite(s1["travel_m"])


def test_eval_rows_are_checked_against_the_mode_table():
    config = load("cpu-small")
    rows = ("hcg", "prior_mean", "oracle_best_of_n")
    assert sets.set_plan(config, "validation", list(rows)).rows == rows
    with pytest.raises(ValueError, match=r"unknown eval rows \['oracle_8'\]; known modes: .*"):
        sets.set_plan(config, "test", ["hcg", "oracle_8"])
    bad = load("cpu-small", ['eval.rows=["hcg","best"]'])
    with pytest.raises(ValueError, match="oracle_best_of_n"):
        sets.set_plan(bad, "test")


def test_the_seed_map_keeps_todays_scenes():
    from hcg import seeds

    assert list(seeds.data_seeds("clutter", 2)) == [0, 1]
    assert list(seeds.data_seeds("single", 2)) == [1_000_000, 1_000_001]
    assert seeds.dagger_first("clutter", 1) == 2_100_000
    assert seeds.dagger_first("single", 2) == 2_250_000
    # BC's own rounds between the policy's and the single-object ones, each kind held to its span.
    assert seeds.dagger_first("bc", 1) == 2_125_000
    assert list(seeds.dagger_seeds("bc", 2, 2)) == [2_225_000, 2_225_001]
    assert seeds.dagger_seeds("clutter", 1, 25_000)[-1] < seeds.dagger_first("bc", 1)
    with pytest.raises(ValueError, match="a DAgger bc round holds 0..25000 episodes, not 25001"):
        seeds.dagger_seeds("bc", 1, 25_001)
    # Protocol 2.0's test and validation ranges (1.0's 500_000 and 700_000 are retired).
    assert [seeds.eval_base(500_000, s) for s in ("test", "household", "validation")] == [
        800_000,
        600_000,
        900_000,
    ]
    assert seeds.eval_scene(800_000, run=1, obstacles=3, index=2) == 801_302
    assert seeds.padding(41, 2) == [10_041, 10_042]
    with pytest.raises(ValueError, match="unknown DAgger kind"):
        seeds.dagger_first("household", 1)


def test_protocol_2_splits_hold_out_the_validation_objects():
    # The splits' objects as the server's catalogue holds them (server/core/src/objects.rs
    # tests the same on the objects themselves): fit + validation = train, validation and
    # test held out from fit and from each other.
    parts = sets.SPLIT_PARTS
    assert parts["fit"] | parts["validation"] == parts["train"]
    assert not parts["fit"] & parts["validation"] and not parts["validation"] & parts["test"]
    assert parts["train"] | parts["test"] == parts["all"]
    assert not sets.shares_objects("procedural", "fit", "procedural", "validation")
    assert sets.shares_objects("procedural", "train", "procedural", "validation")
    assert not sets.shares_objects("household", "fit", "procedural", "test")
    # A run training on the train objects (protocol 1.0's) is refused the validation set, and
    # scored on test and household only.
    old = load("cpu-small", SMALL + ["collect.split=train"])
    with pytest.raises(ValueError, match="collect.split 'train'"):
        sets.set_plan(old, "validation")
    assert sets.set_plan(old, "test").spec.split == "test"
    # The config refuses unknown splits and the household set's validation.
    with pytest.raises(ValueError, match="split must be one of"):
        load("cpu-small", ["collect.split=holdout"])
    with pytest.raises(ValueError, match="household object set has no validation split"):
        load("cpu-small", ["collect.object_set=household", "collect.split=validation"])


def test_protocol_2_seed_ranges_are_fresh_and_disjoint(monkeypatch):
    from hcg import seeds

    for preset in ("cpu-small", "cpu-long", "paper"):
        config = load(preset)
        plans = {name: sets.set_plan(config, name) for name in sets.EVAL_SETS}
        # A set playing another's scenes (the paper's test rule on test's) has that set's seeds.
        for p in plans.values():
            if p.spec.scenes_of:
                assert p.seed == plans[p.spec.scenes_of].seed, (preset, p.name)
        plans = {name: p for name, p in plans.items() if not p.spec.scenes_of}
        spans = {name: range(p.seed, p.seed + seeds.EVAL_SET_SPAN) for name, p in plans.items()}
        retired = {
            f"1.0 {name}": range(config.eval.seed + o, config.eval.seed + o + seeds.EVAL_SET_SPAN)
            for name, o in seeds.RETIRED_EVAL_SET_OFFSETS.items()
        }
        training = {
            what: range(first, first + n)
            for first, n, what in sets.training_seed_ranges(config)
            if n
        }
        every = list({**spans, **retired, **training}.items())
        for i, (a, ra) in enumerate(every):
            for b, rb in every[i + 1 :]:
                assert ra.stop <= rb.start or rb.stop <= ra.start, (preset, a, b)
    # A set laid on a retired range is refused.
    monkeypatch.setitem(seeds.EVAL_SET_OFFSETS, "test", 0)
    with pytest.raises(ValueError, match="retired test seeds"):
        sets.set_plan(load("cpu-small", SMALL), "test")


def test_each_set_has_a_table_on_its_expert_solved_subset():
    config = load("cpu-small", SMALL)
    plan = sets.set_plan(config, "test")
    done = synthetic_done(plan, outcome)
    # The expert "solved" scenes 0 and 3 of every count and run: 8 of the 16.
    solved = frozenset(
        s for k in plan.obstacle_counts for r in range(plan.runs) for s in plan.seeds(k, r)[::3]
    )
    results = summary.summarise_set(plan, done, solved)
    assert results["protocol"]["expert_solved"] == 8
    rows = {r["key"]: r for r in results["rows"]}
    sub = rows["hcg"]["expert_solved_subset"]
    # HCG solves scene 0 and collides on scene 3.
    assert sub["episodes"] == 8 and sub["success"]["count"] == 4 and sub["collision"]["count"] == 4
    assert sub["success"] == rows["hcg"]["on_expert_solved"] and "paired_vs_hcg" not in sub
    bc = rows["bc"]["expert_solved_subset"]
    assert bc["endings"]["failed_grasp"]["count"] == 4
    assert bc["paired_vs_hcg"] == {
        "scenes": 8, "both": 4, "only_reference": 0, "only_this": 0, "neither": 4,
        "p_mcnemar": 1.0,
    }  # fmt: skip
    text = report.markdown_set(results)
    assert "On the expert-solved subset (8 scenes of the set" in text
    assert (
        "| HCG (full) | 0.500 [0.215, 0.785] | 0.500 [0.215, 0.785] | 0 (0.00) | 8 | - | - |"
        in text
    )
    assert (
        "| BC (no latent) | 0.500 [0.215, 0.785] | 0.000 [0.000, 0.324] | 4 (0.50) | 8 "
        "| 0 / 0 | 1 |" in text
    )
    assert "success on the 8 expert-solved scenes |" not in text
    # A results.json of protocol 1.0 (no subset table) still reads, its subset a column.
    for r in results["rows"]:
        del r["expert_solved_subset"]
    old = report.markdown_set(results)
    assert "success on the 8 expert-solved scenes |" in old and "On the expert-solved" not in old


def test_run_episodes_takes_any_policy_actions_alone_and_no_reset():
    class Still:  # a user's policy: actions only, no grasp requests, no per-episode state
        def act(self, obs, info, env, active):
            return np.zeros((len(active), 6), np.float32)

    from hcg.eval.policy import Policy

    assert isinstance(Still(), Policy)
    episodes = runner.run_episodes(FakeEnv(2), Still(), [3, 4, 5])
    assert [ep["seed"] for ep in episodes] == [3, 4, 5]

    class Wrong:
        def act(self, obs, info, env, active):
            return np.zeros((len(active), 3), np.float32)

    with pytest.raises(ValueError, match=r"actions must be \(2, 6\)"):
        runner.run_episodes(FakeEnv(2), Wrong(), [3])
