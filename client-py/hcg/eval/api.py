"""Score any policy on the protocol: ``evaluate_policy(policy, address, sets=..., out_dir=...)``
gives the same tables, files and videos as ``python -m hcg eval`` (they share
``hcg.eval.evaluate.evaluate_rows``), for a policy of one's own: an object with a batched
``act(obs)`` (``hcg.eval.policy``), or a factory ``factory(num_envs, observation_space,
action_space, **kwargs)`` that makes one per pool. ``python -m hcg eval-policy ADDRESS --policy
module:factory`` (or ``path/to/file.py:factory``) is the same from the command line
(docs/evaluation.md#score-your-own-policy).

Rows already in ``out_dir`` (an ``hcg eval`` of a run, another policy) that ran the same scenes
join the tables, and every row is paired with every other on them; ``rows`` adds rows of the
agent's mode table (``open_loop_expert`` needs no networks; the others need ``run``)."""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hcg.agent.agent import agent_rows
from hcg.agent.modes import mode
from hcg.config import TrainConfig, for_run, load
from hcg.eval import policy as policies
from hcg.eval.evaluate import evaluate_rows
from hcg.eval.protocol import STANDARD_PRESET
from hcg.eval.runner import eval_env
from hcg.eval.sets import OWN_ROW, set_plan
from hcg.models.networks import acting_networks
from hcg.runtime import pick_device, torch_threads

DEFAULT_OUT = "eval-policy"
# A policy file's module name: this prefix and the file's stem.
USER_MODULE = "hcg_user_policy_"
# Factory names that say nothing of the policy; its module names the row instead.
GENERIC_NAMES = ("make", "factory", "make_policy", "create", "build", "policy", "main")


def load_factory(spec: str) -> Callable[..., Any]:
    """``module:attr`` or ``path/to/file.py:attr`` -> that attribute (a factory or a policy
    class). A ValueError says what is wrong with ``spec``."""
    where, sep, attr = spec.rpartition(":")
    if not sep or not where or not attr:
        raise ValueError(
            f"--policy must be module:factory or path/to/file.py:factory, got {spec!r}"
        )
    if where.endswith(".py") or "/" in where or Path(where).exists():
        path = Path(where).resolve()
        if not path.is_file():
            raise ValueError(f"policy file {path} does not exist")
        name = USER_MODULE + re.sub(r"\W", "_", path.stem)
        module_spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[name] = module  # dataclasses and pickling look modules up by name
        module_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(where)
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ValueError(f"{where} has no {attr!r}") from None


def row_key(policy: Any, name: str | None, fallback: Any = None) -> str:
    """The row's key: ``name``, else the policy's ``name`` attribute, else the name of
    ``fallback`` (its factory) or of its class, lower-cased to the row pattern."""
    if name:
        return name
    given = getattr(policy, "name", None)
    if isinstance(given, str) and OWN_ROW.fullmatch(given):
        return given
    named = policy if fallback is None else fallback
    raw = getattr(named, "__name__", None) or type(named).__name__
    if raw in GENERIC_NAMES:  # ``file.py:make``: the file's name says more
        module = getattr(policy, "__module__", "") or ""
        raw = module.rpartition(".")[2].removeprefix(USER_MODULE)
    key = re.sub(r"[^a-z0-9_-]", "_", re.sub(r"(?<!^)(?=[A-Z])", "_", raw).lower()).strip("_")
    return key if OWN_ROW.fullmatch(key or "") else "policy"


def accepts(fn: Callable, name: str) -> bool:
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == name or p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


def evaluate_policy(
    policy: Any,
    address: str,
    sets: Sequence[str] | None = None,
    out_dir: str | Path = DEFAULT_OUT,
    name: str | None = None,
    config: TrainConfig | str | None = None,
    rows: Sequence[str] = (),
    run: str | Path | None = None,
    policy_kwargs: dict | None = None,
    progress: bool = True,
    device: str = "cpu",
) -> dict:
    """Scores ``policy`` on the protocol's sets ``sets`` (default the config's ``eval.sets``)
    against the server at ``address``, into ``out_dir``; returns the combined results (as in
    ``OUT/results.json``).

    ``policy``: an object with ``act(obs)`` (one instance acts every pool), or a factory
    ``factory(num_envs, observation_space, action_space, **policy_kwargs)`` called once per
    pool with the env's single-env spaces (a factory that names ``seed`` also gets the
    pool's seed). ``name``: the row's key (default from the policy). ``config``: a preset
    name, a file or a ``TrainConfig`` (default: ``run``'s config, else the protocol's
    standard preset); its ``eval`` section sizes the sets, and ``eval.video_episodes`` the
    videos. ``rows``: agent modes evaluated beside it (those with networks read ``run``).
    A rerun resumes from the folder's ``episodes.jsonl``."""
    if isinstance(config, TrainConfig):
        cfg = config
    elif run is not None and config is None:
        cfg = for_run(run)
    else:
        cfg = load(config or STANDARD_PRESET)
    kwargs = dict(policy_kwargs or {})
    names = list(sets or cfg.eval.sets)
    if not names:
        raise ValueError("no evaluation sets: give sets=[...] (--sets)")
    for n in names:  # unknown sets and rows fail before any pool is made
        set_plan(cfg, n, rows, own=(name or "policy",))
    needs_nets = [r for r in rows if mode(r).networks != "none"]
    if needs_nets and run is None:
        raise ValueError(f"rows {needs_nets} act with a run's networks: give run=RUN (--run)")
    if hasattr(policy, "act"):
        key = row_key(policy, name)
        make_own = lambda num_envs, seed: policy  # noqa: E731
    elif callable(policy):
        observation_space, action_space = single_spaces(address, cfg, set_plan(cfg, names[0]))

        def make_own(num_envs: int, seed: int):
            extra = {"seed": seed} if accepts(policy, "seed") and "seed" not in kwargs else {}
            made = policy(num_envs, observation_space, action_space, **kwargs, **extra)
            if not hasattr(made, "act"):
                raise ValueError(f"the policy factory returned {type(made).__name__}, not a policy")
            return made

        # The row is named by what the factory makes (its ``name``), else by the factory.
        key = name or row_key(make_own(1, 0), None, fallback=policy)
    else:
        raise ValueError(f"policy must have act(obs) or be a factory, got {type(policy).__name__}")
    for n in names:
        set_plan(cfg, n, rows, own=(key,))
    agent_for = agent_factory(run, cfg, device) if rows else None

    def policy_for(row: str, num_envs: int, seed: int):
        return make_own(num_envs, seed) if row == key else agent_for(row, num_envs, seed)

    with torch_threads(cfg.eval.threads):
        return evaluate_rows(
            address,
            cfg,
            policy_for,
            out_dir,
            sets=names,
            rows=list(rows),
            own=(key,),
            progress=progress,
            device=device,
            title=f"Evaluation of {key}",
        )


def single_spaces(address: str, config: TrainConfig, plan) -> tuple[Any, Any]:
    """The single-env observation and action spaces of the evaluation's pools."""
    env = eval_env(address, config, plan, plan.obstacle_counts[0], grouping=False)
    try:
        return env.single_observation_space, env.single_action_space
    finally:
        env.close()


def agent_factory(run: str | Path | None, config: TrainConfig, device: str):
    """``(row, num_envs, seed)`` -> the agent acting that mode, on ``run``'s networks."""
    torch_device = pick_device(device)
    if run is None:
        return agent_rows(None, None, config, torch_device)
    nets, untrained, _ = acting_networks(
        config.model_config(), config.seed, Path(run) / "models.pt", torch_device
    )
    return agent_rows(nets, untrained, config, torch_device)


# Re-exported for ``hcg.eval``'s readers.
Policy = policies.Policy
