"""The units a evaluation is cut into and how they run. A unit is one set's scenes with one
obstacle count, every row in order on one pool; it runs exactly so wherever it runs (here, or
on a Ray actor: ``hcg.distributed.evaluate``), so a distributed evaluation matches a
one-machine one bit for bit. A ``UnitRunner`` runs units and reports back; ``local_runner``
runs them one after another against one server."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from hcg.agent.agent import agent_rows
from hcg.config import TrainConfig
from hcg.eval.policy import PolicyFactory
from hcg.eval.runner import eval_env, run_rows
from hcg.eval.sets import SetPlan
from hcg.eval.spread import latent_plan_data, scene_spreads
from hcg.models.networks import Networks


def diversity_quota(total: int, counts: Sequence[int]) -> dict[int, int]:
    """``total`` scenes spread over the obstacle counts, the first counts taking the rest."""
    n = len(counts)
    return {k: total // n + (1 if j < total % n else 0) for j, k in enumerate(counts)}


@dataclass(frozen=True)
class EvalUnit:
    """One unit of the protocol, run exactly so wherever it runs: set ``plan``'s scenes with
    ``obstacles`` obstacles, every row in order on one pool of ``eval.envs`` envs, each row's
    agent seeded with ``plan.seed + obstacles`` and fed the row's seeds in order; then (on the
    same pool) the latent-plan picture's data and ``spread_scenes`` scenes of the plan spread.
    ``done`` holds the ``(mode, seed)`` pairs already evaluated (skipped).

    Closed-loop results depend on the batch (which scenes share it, in which order) and on
    torch's thread count, so a distributed evaluation (``hcg.distributed.evaluate``) runs whole
    units with the same thread count to match a one-machine evaluation bit for bit."""

    plan: SetPlan
    obstacles: int
    done: frozenset = frozenset()
    spread_scenes: int = 0
    picture: bool = False


def play_unit(
    address: str,
    config: TrainConfig,
    unit: EvalUnit,
    policy_for: PolicyFactory,
    on_episode: Callable[[dict], None],
    grouping: bool = True,
    after: Callable[[object, dict], None] | None = None,
) -> dict:
    """Runs ``unit``'s rows against the server at ``address``, each row's policy from
    ``policy_for``; ``on_episode`` sees each labelled episode as it ends; ``after(env, out)``
    (if given) runs on the unit's pool once the rows are done and may add to the result.
    ``grouping``: the pool sends the PointNet++ groups the HCG networks read (the scenes are
    the same either way). Returns ``{"spread": [], "picture": None, "wall_s": seconds,
    "horizon": the pool's episode length as the server echoed it}`` and what ``after``
    added."""
    plan, k = unit.plan, unit.obstacles
    started = time.perf_counter()
    out: dict = {"spread": [], "picture": None}
    env = eval_env(address, config, plan, k, grouping=grouping)
    out["horizon"] = int(env.pool_options.horizon)
    try:
        run_rows(env, plan, k, plan.rows, policy_for, on_episode, unit.done, config.eval.groups)
        if after is not None:
            after(env, out)
    finally:
        env.close()
    out["wall_s"] = time.perf_counter() - started
    return out


def evaluate_unit(
    address: str,
    config: TrainConfig,
    unit: EvalUnit,
    nets: Networks,
    untrained: Networks,
    device: torch.device,
    on_episode: Callable[[dict], None],
) -> dict:
    """``play_unit`` with the HCG agent's rows (``agent_rows``), then (on the same pool) the
    latent-plan picture's data and the plan spread the unit asks for."""
    plan, k = unit.plan, unit.obstacles

    def hcg_extras(env, out: dict) -> None:
        if unit.picture:
            out["picture"] = latent_plan_data(env, nets, config, device, plan, k)
        if unit.spread_scenes > 0:
            out["spread"] = scene_spreads(env, nets, config, device, plan, k, unit.spread_scenes)

    policies = agent_rows(nets, untrained, config, device)
    return play_unit(address, config, unit, policies, on_episode, after=hcg_extras)


# A runner runs units and reports back: runner(units, on_episode(unit, ep), on_unit(unit,
# result)). The local one runs them one after another against one server.
UnitRunner = Callable[
    [Sequence[EvalUnit], Callable[[EvalUnit, dict], None], Callable[[EvalUnit, dict], None]], None
]


def one_after_another(play: Callable[[EvalUnit, Callable[[dict], None]], dict]) -> UnitRunner:
    """A ``UnitRunner`` that plays each unit in turn: ``play(unit, on_episode)`` -> result."""

    def run(units, on_episode, on_unit) -> None:
        for unit in units:
            on_unit(unit, play(unit, lambda ep, unit=unit: on_episode(unit, ep)))

    return run


def local_runner(address: str, config: TrainConfig, nets, untrained, device) -> UnitRunner:
    """The HCG agent's rows (``evaluate_unit``), units one after another."""
    return one_after_another(
        lambda unit, on_episode: evaluate_unit(
            address, config, unit, nets, untrained, device, on_episode
        )
    )


def policy_runner(address: str, config: TrainConfig, policy_for: PolicyFactory, grouping: bool):
    """A ``UnitRunner`` of any rows' policies (``policy_for``), units one after another."""
    return one_after_another(
        lambda unit, on_episode: play_unit(
            address, config, unit, policy_for, on_episode, grouping=grouping
        )
    )
