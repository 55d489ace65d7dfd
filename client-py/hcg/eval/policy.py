"""The policy protocol the episode runner acts through: every evaluation row (the HCG agent in
each of its modes, the expert rows) is a ``Policy``, and so can be any user's.

A policy acts a batch of envs at once. ``act(obs, info, env, active)`` gets the vector env's
batched observation and info (``world_from_ee`` and the rest), the env itself (the server's
expert answers ``env.expert_plan(env_ids)`` from the true state; a policy that does not plan
ignores it) and ``active`` (B,) bool, the envs whose episode counts (the others' actions are
ignored). It returns the actions (B, 6) float32, or ``(actions, grasp)`` with grasp requests
(B,) bool; without grasp requests only the env's automatic trigger grasps. ``reset(mask)``,
when a policy has it, is called as the envs in ``mask`` start an episode (before their first
``act``). ``network_s`` and ``network_calls``, when a policy has them, give the table's network
time per step."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    def act(
        self, obs: dict, info: dict, env: Any, active: np.ndarray
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]: ...


# Makes a row's policy: (row, num_envs, seed) -> Policy. The evaluation's rows come from
# ``hcg.agent.agent.agent_rows``; a factory of one's own opens the runner to other policies.
PolicyFactory = Callable[[str, int, int], Policy]


def reset_policy(policy: Policy, mask: np.ndarray) -> None:
    """Tells ``policy`` (if it keeps per-episode state) that the envs in ``mask`` start anew."""
    reset = getattr(policy, "reset", None)
    if reset is not None:
        reset(np.asarray(mask, bool))


def act(policy: Policy, obs: dict, info: dict, env: Any, active: np.ndarray):
    """``policy``'s actions (B, 6) float32 and grasp requests (B,) bool, zero for envs outside
    ``active``, checked for shape."""
    b = len(active)
    out = policy.act(obs, info, env, active)
    actions, grasp = out if isinstance(out, tuple) else (out, None)
    actions = np.asarray(actions, np.float32)
    if actions.shape != (b, 6):
        raise ValueError(f"a policy's actions must be ({b}, 6), got {actions.shape}")
    grasp = np.zeros(b, bool) if grasp is None else np.asarray(grasp, bool)
    if grasp.shape != (b,):
        raise ValueError(f"a policy's grasp requests must be ({b},), got {grasp.shape}")
    actions = np.where(active[:, None], actions, 0.0).astype(np.float32)
    return actions, grasp & active


def network_ms(policy: Policy) -> float | None:
    """The policy's mean network time per batched step (ms), if it reports one."""
    calls = getattr(policy, "network_calls", 0)
    return 1000 * policy.network_s / calls if calls else None
