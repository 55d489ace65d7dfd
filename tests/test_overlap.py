"""The overlapped loops against the real server: ``GroupSteps`` (fixed env groups stepped in
turn over one stream) gives every env the observations synchronous stepping gives it for the
same seeds and actions; an evaluation stepped in groups (``run_episodes(groups=2)``) plays
every seed once, gives the same episodes on every run, and its outcomes match the plain loop's
on the same scenes (a paired exact test)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import hcg
from hcg.agent.agent import Agent
from hcg.config import TrainConfig
from hcg.envs.groups import GroupSteps
from hcg.eval.runner import run_episodes
from hcg.eval.stats import mcnemar_exact
from hcg.models.networks import seeded_networks


def moves(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.uniform(-1, 1, size=(n, 6)).astype(np.float32)
    a[:, :3] *= 0.02
    a[:, 3:] *= 0.1
    return a


def test_group_steps_give_each_env_what_synchronous_steps_give_it(server):
    plain = hcg.make_vec(server.address, 5, seed=4, num_points=256)
    grouped = hcg.make_vec(server.address, 5, seed=4, num_points=256)
    stepper = GroupSteps(grouped, 2)
    try:
        assert [ids.tolist() for ids in stepper.ids] == [[0, 1, 2], [3, 4]]
        want, _ = plain.reset(seed=30)
        got, _ = grouped.reset(seed=30)
        assert np.array_equal(want["points"], got["points"])
        rng = np.random.default_rng(0)
        for _ in range(6):
            actions = moves(rng, 5)
            want, reward, term, trunc, info = plain.step(actions)
            for ids in stepper.ids:  # both groups in flight before either returns
                stepper.send(ids, actions[ids])
            for ids in stepper.ids:
                assert np.array_equal(stepper.next_ids, ids)
                obs, r, te, tr, inf = stepper.recv()
                assert np.array_equal(obs["points"], want["points"][ids])
                assert np.array_equal(obs["joints"], want["joints"][ids])
                assert np.array_equal(r, reward[ids]) and np.array_equal(te, term[ids])
                assert np.array_equal(inf["world_from_ee"], info["world_from_ee"][ids])
        assert stepper.in_flight == 0
    finally:
        stepper.close()
        plain.close()
        grouped.close()
    with pytest.raises(ValueError, match="groups must be"):
        GroupSteps(plain, 0)


@pytest.fixture(scope="module")
def acting():
    torch.set_num_threads(1)
    config = TrainConfig()
    config.collect.num_points = 512
    return config, seeded_networks(config.model_config(), 0).eval()


def play(address: str, acting, groups: int, seeds: list[int]) -> list[dict]:
    config, nets = acting
    env = hcg.make_vec(address, 4, seed=9, **config.scene_options((3, 3), grouping=True))
    try:
        agent = Agent(nets, "hcg", config, 4, torch.device("cpu"), seed=2)
        return run_episodes(env, agent, seeds, groups=groups)
    finally:
        env.close()


def test_an_evaluation_in_groups_is_repeatable_and_like_the_plain_one(server, acting):
    seeds = list(range(500, 524))
    grouped = play(server.address, acting, 2, seeds)
    assert [ep["seed"] for ep in grouped] == seeds  # each seed once, in order
    again = play(server.address, acting, 2, seeds)
    assert grouped == again  # the same episodes on every run
    plain = play(server.address, acting, 1, seeds)
    # Other batch sizes change float sums, so some endings differ; not the outcomes' rate.
    ended = [(p["termination"], g["termination"]) for p, g in zip(plain, grouped, strict=True)]
    only_plain = sum(a == "collision" and b != "collision" for a, b in ended)
    only_grouped = sum(b == "collision" and a != "collision" for a, b in ended)
    assert mcnemar_exact(only_plain, only_grouped) > 0.01, ended


def test_online_training_with_the_updates_overlapped_is_repeatable(server, tmp_path):
    """``online.overlap``: the learner's updates run while the server steps the actors, in a
    fixed order, so two runs of the same settings train the same critic and classifier."""
    from hcg import config as cfg
    from hcg.models.networks import load_networks, save_networks
    from hcg.train.online import train_online

    config = cfg.load(
        "cpu-small",
        [
            "online.envs=4",
            "online.env_steps=240",
            "online.warmup_steps=20",
            "online.updates_per_step=0.25",
            "online.checkpoint_every=1000",
            "online.overlap=true",
        ],
    )
    states = []
    for name in ("first", "second"):
        run = tmp_path / name
        run.mkdir()
        save_networks(seeded_networks(config.model_config(), 0), run / "models.pt", {})
        torch.manual_seed(3)  # the critic target's draws come from torch's generator
        train_online(server.address, run, config, torch.device("cpu"), progress=False)
        nets, trained = load_networks(config.model_config(), run / "models.pt", "cpu")
        assert trained["critic"] and trained["classifier"]
        states.append(
            {
                f"{part}.{k}": v
                for part in ("critic", "classifier")
                for k, v in getattr(nets, part).state_dict().items()
            }
        )
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    # The critic did learn something: it moved away from its initial weights.
    initial = seeded_networks(config.model_config(), 0).critic.state_dict()
    assert any(not torch.equal(v, states[0][f"critic.{k}"]) for k, v in initial.items())
