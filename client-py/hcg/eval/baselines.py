"""Policies to score with ``hcg.eval.api.evaluate_policy`` (or ``python -m hcg eval-policy
--policy hcg.eval.baselines:NAME``), each a factory ``(num_envs, observation_space,
action_space, **kwargs)`` as the API calls it:

- ``random_policy``: uniform actions in the action space, seeded; never asks to grasp.
- ``open_loop_expert``: the server's expert plans once from the simulator's true state, then
  its plan is tracked and the fingers close at its end (privileged: its ``act`` takes ``env``).
- ``agent``: a mode of the HCG agent on a run's networks (``run=RUN``, ``mode=bc`` or any of
  ``hcg.agent.modes``), the same agent ``python -m hcg eval`` scores.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hcg.agent.agent import Agent
from hcg.config import TrainConfig, for_run
from hcg.models.networks import load_networks, untrained_networks
from hcg.runtime import pick_device


class RandomPolicy:
    """Uniform random actions within the action space's bounds."""

    name = "random"

    def __init__(self, num_envs: int, action_space, seed: int = 0):
        self.num_envs = num_envs
        self.low, self.high = action_space.low, action_space.high
        self.rng = np.random.default_rng(seed)

    def act(self, obs: dict) -> np.ndarray:
        shape = (self.num_envs, *self.low.shape)
        return self.rng.uniform(self.low, self.high, shape).astype(np.float32)


def random_policy(num_envs, observation_space, action_space, seed: int = 0) -> RandomPolicy:
    return RandomPolicy(num_envs, action_space, seed)


def open_loop_expert(
    num_envs,
    observation_space,
    action_space,
    seed: int = 0,
    time_budget_s: float | None = None,
    planning_iterations: int | None = None,
) -> Agent:
    """The protocol's ``open_loop_expert`` row as a policy of its own; ``time_budget_s`` or
    ``planning_iterations`` plan with another budget than the server's default (the wall
    clock, e.g., to compare it with the protocol's count)."""
    expert = Agent(None, "open_loop_expert", TrainConfig(), num_envs, pick_device("cpu"), seed)
    budget = {"time_budget_s": time_budget_s, "planning_iterations": planning_iterations}
    expert.plan_budget = {k: v for k, v in budget.items() if v is not None}
    return expert


def agent(
    num_envs,
    observation_space,
    action_space,
    run: str,
    mode: str = "hcg",
    seed: int = 0,
    device: str = "cpu",
) -> Agent:
    """The HCG agent in ``mode`` on ``run``'s networks (its ``models.pt`` and config)."""
    config = for_run(run)
    torch_device = pick_device(device)
    model_config = config.model_config()
    if mode == "untrained":
        nets = untrained_networks(model_config, config.seed).to(torch_device)
    else:
        nets, _ = load_networks(model_config, Path(run) / "models.pt", torch_device)
    return Agent(nets.eval(), mode, config, num_envs, torch_device, seed)
