"""DAgger against the real server: a round stores the states the learner visited, each labelled
with exactly the plan the server's expert makes from that state, in the dataset format, with
its provenance, and resumably. The check replays every action the round sent (recorded at the
env, unlabelled steps included) on the same scene, asks the server's Plan at every step, as
the round does, and compares each stored label with that plan's own fields (the server's
actions, poses and grasp), not with the round's labelling function; a step the round did not
store must be one where the expert found no plan; every stored step is compared."""

from __future__ import annotations

import json
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import hcg  # noqa: E402
from hcg import config as cfg  # noqa: E402
from hcg.data import ExpertDataset  # noqa: E402
from hcg.data.collect import collect  # noqa: E402
from hcg.envs.vector import HcgVectorEnv  # noqa: E402
from hcg.models.networks import save_networks, seeded_networks  # noqa: E402
from hcg.train import dagger  # noqa: E402
from hcg.train.dagger import acting_modes, dagger_round, round_seeds  # noqa: E402


@pytest.fixture
def tiny_run(tmp_path):
    config = cfg.load(
        "cpu-small",
        [
            "dagger.episodes=3",
            "dagger.single_episodes=2",
            "dagger.bc_episodes=3",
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
    trained = {"policy": True}
    save_networks(seeded_networks(config.model_config(), 0), run / "models.pt", trained)
    return run, config


@contextmanager
def recorded(monkeypatch):
    """While a round runs: every (action, grasp) its envs are sent, per scene seed, up to the
    end of that seed's episode (steps the round stored no label for included). The round's
    labels and the replay's plans are the server's default, iteration-bounded planner's: they
    cannot depend on the machine's load."""
    executed: dict[int, list[tuple[np.ndarray, bool]]] = {}
    rows: list[int | None] = []  # the seed each env row is running, None once it ended
    reset, step = HcgVectorEnv.reset, HcgVectorEnv.step

    def on_reset(self, *, seed=None, options=None):
        assert options is None and isinstance(seed, list), "the round resets every env by seed"
        rows[:] = [int(s) for s in seed]
        for s in rows:
            executed[s] = []
        return reset(self, seed=seed, options=options)

    def on_step(self, actions, grasp=None):
        sent = np.array(actions, np.float32)
        asked = np.zeros(len(sent), bool) if grasp is None else np.array(grasp, bool)
        out = step(self, actions, grasp=grasp)
        ended = out[2] | out[3]
        for i, s in enumerate(rows):
            if s is not None:
                executed[s].append((sent[i], bool(asked[i])))
                if ended[i]:
                    rows[i] = None
        return out

    with monkeypatch.context() as m:
        m.setattr(HcgVectorEnv, "reset", on_reset)
        m.setattr(HcgVectorEnv, "step", on_step)
        yield executed


def assert_labels_are_the_plan(episode, t: int, world_from_ee: np.ndarray, plan: dict) -> None:
    """Stored step ``t``'s labels against the plan's own fields, each taken into the hand's
    frame here (numpy and scipy, not the round's labelling code): its poses, the move to the
    first of them (none: grasp now) and its grasp pose."""
    hands = np.asarray(plan["world_from_hand"], np.float64).reshape(-1, 4, 4)
    k = len(hands)
    assert int(episode["plan_length"][t]) == k, t
    assert bool(episode["expert_grasp"][t]) == (k == 0), t
    ee_from_world = np.linalg.inv(world_from_ee)
    np.testing.assert_allclose(
        episode["ee_from_plan"][t][:k], ee_from_world @ hands, atol=1e-5, err_msg=str(t)
    )
    action = np.asarray(episode["expert_action"][t], np.float64)
    if k == 0:
        np.testing.assert_array_equal(action, np.zeros(6))
    else:
        assert_move(action, ee_from_world @ hands[0], t)
    assert_move(episode["expert_goal"][t], ee_from_world @ np.asarray(plan["world_from_grasp"]), t)


def assert_move(move, ee_from_target: np.ndarray, t: int) -> None:
    """``move`` (translation, rotation vector in the ``ee`` frame) reaches ``ee_from_target``."""
    move = np.asarray(move, np.float64)
    np.testing.assert_allclose(move[:3], ee_from_target[:3, 3], atol=1e-5, err_msg=str(t))
    turn = Rotation.from_rotvec(move[3:]).as_matrix()
    np.testing.assert_allclose(turn, ee_from_target[:3, :3], atol=1e-5, err_msg=str(t))


def replay_and_compare(address, config, kind, episode, executed, **corridor) -> int:
    """Replays the round's ``executed`` actions on ``episode``'s scene; at every step the
    server's plan from the replayed state (with the approach ``corridor``) must be the stored
    labels where the round stored a step, and must be "no plan" where it did not. Returns the
    stored steps compared, which must be all of them."""
    env = hcg.make_vec(address, 1, seed=0, **config.scene_options(single=kind == "single"))
    stored = len(episode["remaining"])
    compared = 0
    try:
        obs, info = env.reset(seed=[int(episode["scene_seed"])])
        for t, (action, grasp) in enumerate(executed):
            plan = env.expert_plan(**corridor)[0]
            here = int(obs["remaining"][0, 0])
            if compared < stored and here == int(episode["remaining"][compared]):
                np.testing.assert_array_equal(obs["points"][0], episode["points"][compared])
                assert plan["found"], (t, plan["failure"])
                assert_labels_are_the_plan(
                    episode, compared, np.asarray(info["world_from_ee"][0], np.float64), plan
                )
                np.testing.assert_array_equal(episode["executed_action"][compared], action)
                compared += 1
            else:
                assert not plan["found"], f"step {t}: the expert plans here, the round stored none"
            obs, _, term, trunc, info = env.step(action[None], grasp=np.array([grasp]))
        assert term[0] or trunc[0], "the replayed episode did not end where the round's did"
    finally:
        env.close()
    assert compared == stored, (compared, stored)
    return compared


def compare_round(address, config, kind, data, executed, **corridor) -> int:
    """Every stored step of every stored episode compared; returns how many."""
    compared = sum(
        replay_and_compare(
            address,
            config,
            kind,
            data.episode(i),
            executed[int(data.episode(i)["scene_seed"])],
            **corridor,
        )
        for i in range(len(data))
    )
    assert compared == sum(len(data.episode(i)["remaining"]) for i in range(len(data)))
    return compared


def test_dagger_round_labels_are_the_experts_plans(server, tiny_run, monkeypatch):
    run, config = tiny_run
    with recorded(monkeypatch) as executed:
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
    assert compare_round(server.address, config, "clutter", data, executed) >= 3
    # The learner's own actions were executed, not the expert's.
    ep = data.episode(0)
    assert not np.allclose(ep["executed_action"], ep["expert_action"])
    # A rerun finds every seed stored and adds nothing.
    lines = (out / "episodes.jsonl").read_text()
    dagger_round(server.address, run, config, torch.device("cpu"), "clutter", 1, False)
    assert (out / "episodes.jsonl").read_text() == lines


def test_widened_corridor_labels_are_the_widened_experts_plans(server, tiny_run, monkeypatch):
    run, _ = tiny_run
    corridor = {"approach_rad": 0.6, "approach_lateral_m": 0.04}
    config = cfg.load(run / "config.json", [f"dagger.{k}={v}" for k, v in corridor.items()])
    with recorded(monkeypatch) as executed:
        out = dagger_round(server.address, run, config, torch.device("cpu"), "clutter", 1, False)
    assert json.loads((out / "meta.json").read_text())["rollout"]["corridor"] == corridor
    data = ExpertDataset(out)
    assert compare_round(server.address, config, "clutter", data, executed, **corridor) >= 3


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


def test_sampled_episodes_are_spread_over_the_round_and_labelled_alike(
    server, tiny_run, monkeypatch
):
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
    with recorded(monkeypatch) as executed:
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
    # Every episode's labels, the sampled one's among them.
    assert compare_round(server.address, config, "clutter", data, executed) >= len(sampled)


def test_a_probed_round_labels_each_state_with_what_closing_there_does(
    server, tiny_run, monkeypatch
):
    """``dagger.probe_grasps``: each stored state's ``closure_success`` is what a grasp asked
    from that state ends in, found here by replaying the round's actions (its plans too, which
    later steps read) and grasping in a branch (SaveState, a grasp step, RestoreState)."""
    run, _ = tiny_run
    config = cfg.load(run / "config.json", ["dagger.probe_grasps=true", "dagger.episodes=2"])
    with recorded(monkeypatch) as executed:
        out = dagger_round(server.address, run, config, torch.device("cpu"), "clutter", 1, False)
    assert json.loads((out / "meta.json").read_text())["rollout"]["probe_grasps"] is True
    data = ExpertDataset(out)
    compared = 0
    env = hcg.make_vec(server.address, 1, seed=0, **config.scene_options())
    try:
        for i in range(len(data)):
            episode = data.episode(i)
            labels = episode["closure_success"]
            assert labels.shape == episode["remaining"].shape and labels.dtype == bool
            obs, _ = env.reset(seed=[int(episode["scene_seed"])])
            k = 0
            for action, grasp in executed[int(episode["scene_seed"])]:
                if k < len(labels) and int(obs["remaining"][0, 0]) == int(episode["remaining"][k]):
                    state = env.save_state()
                    _, _, _, _, info = env.step(np.zeros((1, 6), np.float32), grasp=[True])
                    assert bool(info["success"][0]) == bool(labels[k]), (i, k)
                    env.restore_state(state)
                    k += 1
                    compared += 1
                env.expert_plan()  # the round planned here too
                obs, _, term, trunc, _ = env.step(action[None], grasp=np.array([grasp]))
                if term[0] or trunc[0]:
                    break
            assert k == len(labels), (i, k, len(labels))
    finally:
        env.close()
    assert compared >= 3


def test_bc_rounds_act_with_bc_on_scenes_of_their_own(server, tiny_run, monkeypatch):
    """BC's own round: BC acts (the ``bc`` mode, in meta.json and every episode's index line)
    on seeds of BC's range, which no other kind's round plays, and the server's expert labels
    its states exactly as in the policy's rounds; a rerun plays no stored seed again."""
    run, config = tiny_run
    with recorded(monkeypatch) as executed:
        out = dagger_round(server.address, run, config, torch.device("cpu"), "bc", 1, False)
    assert out == run / "data" / "dagger_bc_r1"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["source"] == "dagger"
    assert {k: meta["rollout"][k] for k in ("kind", "round", "acting", "sampled_fraction")} == {
        "kind": "bc",
        "round": 1,
        "acting": "bc",
        "sampled_fraction": 0.0,
    }
    assert meta["requested_seeds"] == {"first": 2_125_000, "count": 3}
    assert meta["options"]["min_obstacles"] == 3  # cluttered scenes, as the policy's rounds
    index = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert {e["scene_seed"]: e["acting"] for e in index} == {
        2_125_000: "bc",
        2_125_001: "bc",
        2_125_002: "bc",
    }
    others = {
        s
        for kind in ("clutter", "single")
        for r in (1, 2, 3, 4)
        for s in round_seeds(config, kind, r)
    }
    assert not others & {e["scene_seed"] for e in index}
    data = ExpertDataset(out)
    assert compare_round(server.address, config, "bc", data, executed) >= 3
    # A rerun finds every seed stored: no episode is played (no env reset), nothing added.
    lines = (out / "episodes.jsonl").read_text()
    with recorded(monkeypatch) as again:
        dagger_round(server.address, run, config, torch.device("cpu"), "bc", 1, False)
    assert again == {} and (out / "episodes.jsonl").read_text() == lines


def test_bc_trains_on_the_expert_data_and_its_own_rounds_only(server, tmp_path, monkeypatch):
    """``train_with_dagger``: each phase's clutter data, as passed to the real offline training.
    BC's first phase has the expert data alone, each BC fine-tune the expert data and BC's own
    rounds so far; no BC phase sees the policy's rounds, no policy phase BC's; all of BC's
    training is timed as the "train bc" stage. With ``dagger.bc_rounds = 0`` BC trains on the
    expert data alone."""
    config = cfg.load(
        "cpu-small",
        [
            "offline.policy_steps=2",
            "offline.bc_steps=2",
            "offline.single_steps=2",
            "offline.val_fraction=0.5",
            "dagger.rounds=1",
            "dagger.episodes=1",
            "dagger.single_rounds=0",
            "dagger.bc_rounds=2",
            "dagger.bc_episodes=1",
            "dagger.envs=1",
            "dagger.finetune_steps=2",
            "dagger.bc_finetune_steps=2",
            "collect.obstacles=[3,3]",
        ],
    )
    data = tmp_path / "data"
    for kind, single in (("clutter", False), ("single", True)):
        collect(
            server.address,
            data / kind,
            scenes=2,
            seed=0 if kind == "clutter" else 1_000_000,
            options=config.scene_options(single=single),
            rollout={"perturb_probability": 0.0, "noise_seed": 0},
            envs=2,
            progress=False,
        )
    calls: list[tuple[str, tuple[str, ...], list[str]]] = []
    real = dagger.train_offline
    current = {"stage": None}

    def train_offline(run_dir, config, clutter, single, device, progress, phases):
        roots = [Path(r).name for r in clutter]
        calls.append((current["stage"], tuple(phases), roots))
        return real(run_dir, config, clutter, single, device, progress, phases)

    def stage(name, fn):
        current["stage"] = name
        return fn()

    monkeypatch.setattr(dagger, "train_offline", train_offline)

    def train(run, config, fresh=True):
        if fresh:
            run.mkdir()
            config.save(run / "config.json")
        dagger.train_with_dagger(
            server.address,
            run,
            config,
            data / "clutter",
            data / "single",
            torch.device("cpu"),
            False,
            stage,
        )

    train(tmp_path / "run", config)
    assert calls == [
        ("train offline", ("policy", "single"), ["clutter"]),
        ("dagger", ("policy@r1",), ["clutter", "dagger_clutter_r1"]),
        ("train bc", ("bc",), ["clutter"]),
        ("train bc", ("bc@r1",), ["clutter", "dagger_bc_r1"]),
        ("train bc", ("bc@r2",), ["clutter", "dagger_bc_r1", "dagger_bc_r2"]),
    ]
    for r in (1, 2):
        meta = json.loads((tmp_path / "run" / "data" / f"dagger_bc_r{r}" / "meta.json").read_text())
        assert meta["rollout"]["acting"] == "bc"
        # BC's round r acted with the BC of the phase before it.
        assert ("bc" if r == 1 else "bc@r1") in meta["policy"]["phases_trained"]
    trained = torch.load(tmp_path / "run" / "models.pt", weights_only=True)["trained"]
    assert {p for p, done in trained.items() if done and p.startswith("bc")} == {
        "bc",
        "bc@r1",
        "bc@r2",
    }
    # A rerun of the finished run trains and plays nothing.
    models = (tmp_path / "run" / "models.pt").read_bytes()
    lines = (tmp_path / "run" / "data" / "dagger_bc_r2" / "episodes.jsonl").read_text()
    train(tmp_path / "run", config, fresh=False)
    assert (tmp_path / "run" / "models.pt").read_bytes() == models
    assert (tmp_path / "run" / "data" / "dagger_bc_r2" / "episodes.jsonl").read_text() == lines
    assert not (tmp_path / "run" / "data" / "dagger_bc_r3").exists()
    # bc_rounds = 0: BC on the expert data alone, no BC round played (the finished run with
    # its BC phases and rounds taken out: the rest is stored and not done again).
    zero = tmp_path / "zero"
    shutil.copytree(tmp_path / "run", zero)
    for path in [*zero.glob("data/dagger_bc_*"), *zero.glob("checkpoints/offline_bc*")]:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    saved = torch.load(zero / "models.pt", weights_only=True)
    saved["trained"] = {p: v for p, v in saved["trained"].items() if not p.startswith("bc")}
    torch.save(saved, zero / "models.pt")
    config.dagger.bc_rounds = 0
    config.save(zero / "config.json")
    calls.clear()
    train(zero, config, fresh=False)
    assert [c for c in calls if c[0] == "train bc"] == [("train bc", ("bc",), ["clutter"])]
    assert not list((zero / "data").glob("dagger_bc_*"))


def test_every_preset_gives_bc_the_policys_dagger_budget():
    """BC's own rounds match the policy's in every preset (rounds, episodes, fine-tune steps),
    and their seeds are BC's own: between the policy's and the single-object rounds'."""
    for preset in cfg.preset_names():
        d = cfg.load(preset).dagger
        assert (d.bc_rounds, d.bc_episodes, d.bc_finetune_steps) == (
            d.rounds,
            d.episodes,
            d.finetune_steps,
        ), preset
        config = cfg.load(preset)
        for r in range(1, d.bc_rounds + 1):
            bc = round_seeds(config, "bc", r)
            assert round_seeds(config, "clutter", r)[-1] < bc[0]
            assert bc[-1] < round_seeds(config, "single", r)[0]
