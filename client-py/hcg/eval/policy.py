"""The policy protocol the episode runner acts through: every evaluation row (the HCG agent in
each of its modes, the expert rows) is a ``Policy``, and so can be any user's
(``hcg.eval.api.evaluate_policy``; docs/evaluation.md#score-your-own-policy).

A policy acts a batch of envs at once: ``act(obs)`` gets the vector env's batched observation
(``points`` (B, P, 4), ``joints`` (B, 9), ``remaining`` (B, 1), ...) and returns the actions
(B, 6) float32, or ``(actions, grasp)`` with grasp requests (B,) bool; without grasp requests
only the env's automatic trigger grasps. ``act`` may name more parameters, each passed by
keyword when it does:

- ``info``: the vector env's info (``world_from_ee`` and the rest, ``hcg.envs.info``);
- ``active``: (B,) bool, the envs whose episode counts (the others' actions are ignored);
- ``env``: the ``HcgVectorEnv`` itself. This is the opt-in for privileged baselines: through it
  the server's expert answers ``env.expert_plan(env_ids)`` from the simulator's true state. A
  row whose policy names ``env`` is marked privileged in the results, unless the policy says
  otherwise with a ``privileged`` attribute (the HCG agent names ``env`` and sets it by mode).

``reset(mask)``, when a policy has it, is called as the envs in ``mask`` start an episode
(before their first ``act``). ``network_s`` and ``network_calls``, when a policy has them, give
the table's network time per step."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

# The keywords ``act`` may name beyond ``obs``.
EXTRAS = ("info", "env", "active")


@runtime_checkable
class Policy(Protocol):
    def act(self, obs: dict) -> np.ndarray | tuple[np.ndarray, np.ndarray]: ...


# Makes a row's policy: (row, num_envs, seed) -> Policy. The evaluation's rows come from
# ``hcg.agent.agent.agent_rows``; a factory of one's own opens the runner to other policies.
PolicyFactory = Callable[[str, int, int], Policy]


def extras_of(policy: Policy) -> tuple[str, ...]:
    """The keywords of ``EXTRAS`` that ``policy.act`` names (all of them for ``**kwargs``)."""
    try:
        params = inspect.signature(policy.act).parameters.values()
    except (TypeError, ValueError):  # a builtin or C-implemented act: obs only
        return ()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return EXTRAS
    names = {p.name for p in params if p.kind is not inspect.Parameter.POSITIONAL_ONLY}
    return tuple(k for k in EXTRAS if k in names)


def is_privileged(policy: Policy) -> bool:
    """Whether the policy may read the simulator's true state: its ``privileged`` attribute,
    else whether its ``act`` takes the env."""
    flag = getattr(policy, "privileged", None)
    return bool(flag) if flag is not None else "env" in extras_of(policy)


def reset_policy(policy: Policy, mask: np.ndarray) -> None:
    """Tells ``policy`` (if it keeps per-episode state) that the envs in ``mask`` start anew."""
    reset = getattr(policy, "reset", None)
    if reset is not None:
        reset(np.asarray(mask, bool))


def act(policy: Policy, obs: dict, info: dict, env: Any, active: np.ndarray):
    """``policy``'s actions (B, 6) float32 and grasp requests (B,) bool, zero for envs outside
    ``active``, checked for shape and finiteness."""
    b = len(active)
    given = {"info": info, "env": env, "active": active}
    out = policy.act(obs, **{k: given[k] for k in extras_of(policy)})
    actions, grasp = out if isinstance(out, tuple) else (out, None)
    actions = np.asarray(actions, np.float32)
    if actions.shape != (b, 6):
        raise ValueError(f"a policy's actions must be ({b}, 6), got {actions.shape}")
    grasp = np.zeros(b, bool) if grasp is None else np.asarray(grasp, bool)
    if grasp.shape != (b,):
        raise ValueError(f"a policy's grasp requests must be ({b},), got {grasp.shape}")
    actions = np.where(active[:, None], actions, 0.0).astype(np.float32)
    if not np.isfinite(actions).all():
        bad = np.flatnonzero(~np.isfinite(actions).all(axis=1))
        raise ValueError(f"a policy's actions are not finite for envs {bad.tolist()}")
    return actions, grasp & active


def network_ms(policy: Policy) -> float | None:
    """The policy's mean network time per batched step (ms), if it reports one."""
    calls = getattr(policy, "network_calls", 0)
    return 1000 * policy.network_s / calls if calls else None
