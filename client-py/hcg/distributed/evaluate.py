"""Evaluation across a Ray cluster: ``python -m hcg eval --ray ADDRESS --run RUN ...``.

The protocol's units (``hcg.eval.units.EvalUnit``: one set, one obstacle count, every row
in order on one pool) run whole on the actors, each through the same ``evaluate_unit`` as a
local evaluation, with the driver's networks (sent once with ``ray.put``) and the driver's
torch thread count, since closed-loop results depend on the batch and on the threads. The driver
keeps the episode logs, the summaries and the pictures (``hcg.eval.evaluate.evaluate``), so the
tables are those of a one-machine evaluation of the same run: the same episodes, bit for bit
(timings apart). A unit lost with its node runs again, from its start, on another actor."""

from __future__ import annotations

from collections.abc import Callable

import ray
import torch

from hcg.config import TrainConfig
from hcg.distributed.cluster import (
    RunStats,
    ServerActor,
    actor_class,
    cluster_slots,
    connect,
    run_on_actors,
)
from hcg.eval.units import EvalUnit, UnitRunner, evaluate_unit
from hcg.models.networks import Networks
from hcg.runtime import local_device, set_threads


def cpu_state(nets: Networks) -> dict:
    return {k: v.detach().cpu() for k, v in nets.state_dict().items()}


class EvalActor(ServerActor):
    """Holds the run's networks and runs evaluation units on its node's server."""

    def __init__(self, config: TrainConfig, nets: dict, untrained: dict, threads: int, device):
        super().__init__()
        set_threads(threads)
        self.config = config
        self.device = local_device(device)
        self.nets = self._networks(nets)
        self.untrained = self._networks(untrained)

    def _networks(self, state: dict) -> Networks:
        nets = Networks(self.config.model_config())
        nets.load_state_dict(state)
        return nets.to(self.device).eval()

    def unit(self, unit: EvalUnit) -> tuple[list[dict], dict]:
        episodes: list[dict] = []
        result = evaluate_unit(
            self.serving(),
            self.config,
            unit,
            self.nets,
            self.untrained,
            self.device,
            episodes.append,
        )
        return episodes, result


def ray_runner(
    ray_address: str,
    actors: int | None = None,
    on_event: Callable[[str], None] | None = None,
    stats_out: list | None = None,
) -> Callable[..., UnitRunner]:
    """A ``runner`` for ``hcg.eval.evaluate.evaluate``: the units on the cluster's actors
    (``actors``, default one per ``hcg_slot``). The work loop's ``RunStats`` are appended to
    ``stats_out``."""

    def make(config: TrainConfig, nets: Networks, untrained: Networks, device) -> UnitRunner:
        connect(ray_address)
        n = actors or cluster_slots()
        if n < 1:
            raise ValueError(f"the cluster at {ray_address} offers no hcg_slot: start nodes first")
        threads = torch.get_num_threads()
        nets_ref, untrained_ref = ray.put(cpu_state(nets)), ray.put(cpu_state(untrained))
        Actor = actor_class(EvalActor)

        def run(units, on_episode, on_unit) -> None:
            by_key = {(u.plan.name, u.obstacles): u for u in units}

            def on_result(key, value) -> None:
                episodes, result = value
                for ep in episodes:
                    on_episode(by_key[key], ep)
                on_unit(by_key[key], result)

            stats: RunStats = run_on_actors(
                lambda: Actor.remote(config, nets_ref, untrained_ref, threads, str(device)),
                list(by_key),
                lambda actor, key: actor.unit.remote(by_key[key]),
                on_result,
                actors=min(n, len(by_key)),
                on_event=on_event,
            )
            if stats_out is not None:
                stats_out.append(stats)

        return run

    return make
