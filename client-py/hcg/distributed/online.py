"""Online training across a Ray cluster: ``python -m hcg train online --ray ADDRESS --run RUN``.

``online.actors`` acting actors (0: one per ``hcg_slot``), each with a vector env of
``online.envs`` envs on its node's server and the exploring hierarchy
(``hcg.train.online.Acting``), run ``online.steps_per_call`` vector steps per call and return
the episodes that finished in them. The learner stays on the driver (its device, its replay
buffer, its log and checkpoints: ``hcg.train.online.OnlineLearning``, the same as a local run):
each returned call's episodes enter the replay, the updates they earn run, and the new critic
and classifier weights go out once with ``ray.put`` for the next calls (an actor acts at most
one call behind the learner). Partial episodes stay in their actor, so an actor lost with its
node costs its unfinished episodes and nothing is recorded twice; a replacement starts on new
scenes. A checkpointed run resumes like a local one (locally or on a cluster)."""

from __future__ import annotations

import itertools
from pathlib import Path

import ray
import torch

import hcg
from hcg.client.errors import HcgError
from hcg.config import TrainConfig
from hcg.distributed.cluster import (
    ServerActor,
    actor_class,
    cluster_slots,
    connect,
    run_on_actors,
)
from hcg.distributed.evaluate import cpu_state
from hcg.models.networks import Networks
from hcg.runtime import local_device, set_threads, torch_threads
from hcg.train.online import Acting, OnlineLearning, exploring_agent

LEARNED = ("critic", "classifier")
# Actor k's scenes and draws start from their own seeds, away from the local run's.
ACTOR_SEED_STRIDE = 1_000_003


def learned_state(nets: Networks) -> dict:
    return {name: cpu_state(getattr(nets, name)) for name in LEARNED}


class ActingActor(ServerActor):
    """Acts with the hierarchy on its node's server; takes new learned weights per call."""

    def __init__(self, config: TrainConfig, nets: dict, seed: int, threads: int, device: str):
        super().__init__()
        set_threads(threads)
        self.config, self.seed, self.restarts = config, seed, 0
        self.device = local_device(device)
        self.nets = Networks(config.model_config())
        self.nets.load_state_dict(nets)
        self.nets.to(self.device).eval()
        self.version = -1
        self.acting: Acting | None = None

    def _start(self) -> Acting:
        o = self.config.online
        seed = self.seed + 7919 * self.restarts  # new scenes after a server restart
        options = self.config.scene_options(grouping=True)
        env = hcg.make_vec(self.serving(), o.envs, seed=seed, **options)
        agent = exploring_agent(self.nets, self.config, env.num_envs, self.device, seed)
        return Acting(env, agent, o.gamma)

    def act(self, version: int, weights: list, steps: int) -> dict:
        """``steps`` vector steps with weights ``version`` (``weights``: [its ObjectRef], read
        only when the version is new): ``{"env_steps", "episodes": [(rows, success,
        collision)]}``."""
        if version != self.version:
            state = ray.get(weights[0])
            for name in LEARNED:
                getattr(self.nets, name).load_state_dict(state[name])
            self.version = version
        if self.acting is None:
            self.acting = self._start()
        n, episodes = 0, []
        try:
            for _ in range(steps):
                acted, finished = self.acting.step()
                n += acted
                episodes += finished
        except HcgError:
            # The server went away (its pools with it): start afresh once it is back.
            self.acting.env.close()
            self.acting, self.restarts = None, self.restarts + 1
            raise
        return {"env_steps": n, "episodes": episodes}


def train_online_on_ray(
    ray_address: str,
    run_dir: str | Path,
    config: TrainConfig,
    device: torch.device,
    progress: bool = True,
    on_event=None,
    stats_out: list | None = None,
    expert_data: str | Path | None = None,
) -> Networks:
    """``hcg.train.online.train_online`` with the acting on the cluster at ``ray_address``;
    the work loop's ``RunStats`` are appended to ``stats_out``. ``expert_data``: as there (the
    demonstration replay, on the learner)."""
    o = config.online
    with torch_threads(o.threads):
        learning = OnlineLearning(run_dir, config, device, progress, expert_data)
        if learning.complete:
            return learning.nets
        try:
            connect(ray_address)
            n = o.actors or cluster_slots()
            if n < 1:
                raise ValueError(f"the cluster at {ray_address} offers no hcg_slot")
            nets_ref = ray.put(cpu_state(learning.nets))
            current = {"version": 0, "ref": ray.put(learned_state(learning.nets))}
            Actor = actor_class(ActingActor)
            index = itertools.count()
            base = config.seed + 1 + learning.env_steps
            threads, dev = o.threads, str(device)

            def spawn():
                seed = base + ACTOR_SEED_STRIDE * (next(index) + 1)
                return Actor.remote(config, nets_ref, seed, threads, dev)

            def calls():
                for token in itertools.count():
                    if learning.finished:
                        return
                    yield token

            def call(actor, token):
                return actor.act.remote(current["version"], [current["ref"]], o.steps_per_call)

            def on_result(token, value: dict) -> None:
                for rows, success, collision in value["episodes"]:
                    learning.add_episode(rows, success, collision)
                learning.advance(value["env_steps"])
                current["version"] += 1
                current["ref"] = ray.put(learned_state(learning.nets))  # once per update round

            stats = run_on_actors(spawn, calls(), call, on_result, actors=n, on_event=on_event)
            if stats_out is not None:
                stats_out.append(stats)
        finally:
            learning.close()
        return learning.save()
