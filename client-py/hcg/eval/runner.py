"""The episode runner: a set's scenes on one pool, acted by any ``hcg.eval.policy.Policy``.
``run_episodes`` plays one episode per seed, refilling an env with the next seed as soon as its
episode ends; ``run_rows`` plays every row of one unit of the protocol on one pool, each row's
policy from a ``PolicyFactory``, and labels its episodes (row, set, obstacles, run, network
time) as ``episodes.jsonl`` holds them."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Sequence

import numpy as np

import hcg
from hcg import seeds as seed_map
from hcg.config import TrainConfig
from hcg.envs.groups import GroupSteps
from hcg.eval import policy as policies
from hcg.eval.policy import Policy, PolicyFactory
from hcg.eval.sets import SetPlan

# The env's info key for the number of obstacles a scene really holds, when the server reports
# one; without it episodes carry the count asked for.
REAL_OBSTACLES_KEYS = ("num_obstacles", "obstacles")


def eval_env(
    address: str, config: TrainConfig, plan: SetPlan, obstacles: int, grouping: bool = True
):
    """One pool for a set's scenes with ``obstacles`` obstacles (asked as min = max), its
    episodes of the set's horizon (the server's default unless the set declares one); with
    ``grouping`` its observations carry the HCG networks' PointNet++ groups."""
    envs = max(1, min(config.eval.envs, plan.scenes_per_count * plan.runs))
    options = config.scene_options(
        (obstacles, obstacles), plan.spec.object_set, plan.spec.split, grouping=grouping
    )
    if plan.spec.horizon is not None:
        options["horizon"] = plan.spec.horizon
    return hcg.make_vec(address, envs, seed=plan.seed, **options)


def real_obstacles(info: dict, i: int) -> int | None:
    """The obstacles env ``i``'s scene really holds, if the env's info reports them."""
    for key in REAL_OBSTACLES_KEYS:
        if key in info:
            return int(np.asarray(info[key])[i])
    return None


def reset_some(env, seeds: Sequence[int]):
    """Resets envs 0..len(seeds)-1 to ``seeds`` (the others keep their state)."""
    mask = np.arange(env.num_envs) < len(seeds)
    if mask.all():
        return env.reset(seed=[int(s) for s in seeds])
    return env.reset(seed=[int(s) for s in seeds], options={"reset_mask": mask})


def run_episodes(
    env,
    policy: Policy,
    seeds: Sequence[int],
    on_episode: Callable[[dict], None] | None = None,
    groups: int = 1,
) -> list[dict]:
    """One episode per seed, acted by ``policy``. The first ``num_envs`` seeds start together;
    whenever an env's episode ends it takes the next seed (a masked reset), so no env runs
    scenes nobody counts while seeds are left. Returns the episodes in the order of ``seeds``;
    ``on_episode`` sees each as it ends.

    ``groups`` > 1 splits the envs into that many fixed groups of consecutive ids
    (``hcg.envs.groups.GroupSteps``), stepped in turn: while the server steps one group the
    policy acts for the next. Which envs share the policy's batch is then a function of
    ``num_envs`` and ``groups`` alone, so the episodes are the same on every run (and differ
    from ``groups`` = 1 only as float sums over other batches do)."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        return []
    b = env.num_envs
    horizon = int(env.pool_options.horizon)
    start = seeds[:b]
    # Envs beyond the seeds run a scene no episode counts.
    padded = start + seed_map.padding(start[-1], b - len(start))
    obs, info = env.reset(seed=padded)
    policies.reset_policy(policy, np.ones(b, bool))
    slot = np.full(b, -1, np.int64)  # index into seeds of each env's episode, -1: none
    slot[: len(start)] = np.arange(len(start))
    pending = deque(range(len(start), len(seeds)))
    total = np.zeros(b)
    age = np.zeros(b, np.int64)
    results: list[dict | None] = [None] * len(seeds)

    def settle(rows: np.ndarray, reward, term, trunc, info) -> np.ndarray:
        """Books the step of envs ``rows`` (``reward`` ... over all envs); returns the envs
        that take a new seed now."""
        active = np.zeros(b, bool)
        active[rows] = slot[rows] >= 0
        total[active] += reward[active]
        age[active] += 1
        ended = np.flatnonzero(active & (term | trunc))
        for i in ended:
            ep = {
                "seed": seeds[slot[i]],
                "success": float(info["success"][i]),
                "collision": float(info["collision"][i]),
                "reward": float(total[i]),
                "steps": int(info["step"][i]),
                "termination": str(info["termination_name"][i]),
            }
            real = real_obstacles(info, i)
            if real is not None:
                ep["obstacles_real"] = real
            results[slot[i]] = ep
            slot[i] = -1
            if on_episode is not None:
                on_episode(ep)
        stuck = (slot >= 0) & (age > horizon + 1)
        if stuck.any():
            raise RuntimeError(f"episodes of seeds {[seeds[j] for j in slot[stuck]]} did not end")
        return ended[: len(pending)]

    def refill(envs: np.ndarray):
        """The next seeds into ``envs`` (a masked reset): the reset's obs and info."""
        mask = np.zeros(b, bool)
        mask[envs] = True
        nxt = [pending.popleft() for _ in envs]
        reset = env.reset(seed=[seeds[j] for j in nxt], options={"reset_mask": mask})
        policies.reset_policy(policy, mask)
        slot[envs] = nxt
        total[envs] = 0.0
        age[envs] = 0
        return reset

    if groups == 1:
        everyone = np.arange(b)
        while (slot >= 0).any():
            actions, grasp = policies.act(policy, obs, info, env, slot >= 0)
            obs, reward, term, trunc, info = env.step(actions, grasp=grasp)
            again = settle(everyone, reward, term, trunc, info)
            if len(again):
                obs, info = refill(again)
    else:
        stepper = GroupSteps(env, groups)
        obs, info = writable(obs), writable(info)
        try:
            for ids in stepper.ids:  # every group's first step goes out before any returns
                in_group = np.isin(np.arange(b), ids)
                actions, grasp = policies.act(policy, obs, info, env, (slot >= 0) & in_group)
                stepper.send(ids, actions[ids], grasp[ids])
            while stepper.in_flight:
                ids = stepper.next_ids
                part_obs, reward, term, trunc, part_info = stepper.recv()
                copy_rows(obs, part_obs, ids)
                copy_rows(info, part_info, ids)
                again = settle(ids, *(spread(v, ids, b) for v in (reward, term, trunc)), info)
                if len(again):
                    reset_obs, reset_info = refill(again)
                    copy_rows(obs, reset_obs, again, again)
                    copy_rows(info, reset_info, again, again)
                live = (slot >= 0) & np.isin(np.arange(b), ids)
                if live.any():
                    actions, grasp = policies.act(policy, obs, info, env, live)
                    stepper.send(ids, actions[ids], grasp[ids])
        finally:
            stepper.close()
    return [r for r in results if r is not None]


def writable(batch: dict) -> dict:
    """Own copies of a batch dict's arrays (decoded replies may be read-only views)."""
    return {k: np.array(v) for k, v in batch.items()}


def copy_rows(into: dict, part: dict, rows: np.ndarray, part_rows=None) -> None:
    """``into[k][rows] = part[k]`` (or ``part[k][part_rows]``) for every key of ``into``."""
    for k, full in into.items():
        if k in part:
            full[rows] = part[k] if part_rows is None else part[k][part_rows]


def spread(values: np.ndarray, rows: np.ndarray, b: int) -> np.ndarray:
    """A group's per-env values as an array over all ``b`` envs (zeros elsewhere)."""
    out = np.zeros(b, dtype=values.dtype)
    out[rows] = values
    return out


def episode_labeller(on_episode, mode: str, set_name: str, k: int, run_of: dict, policy: Policy):
    """A ``run_episodes`` callback: labels each episode (row, set, obstacles, run, network
    time, whether the policy read the true state) and hands it to ``on_episode``."""

    privileged = policies.is_privileged(policy)

    def record(ep: dict) -> None:
        ep.update(
            mode=mode,
            set=set_name,
            obstacles=k,
            run=run_of[ep["seed"]],
            network_ms=policies.network_ms(policy),
            privileged=privileged,
        )
        on_episode(ep)

    return record


def run_rows(
    env,
    plan: SetPlan,
    obstacles: int,
    rows: Iterable[str],
    policy_for: PolicyFactory,
    on_episode: Callable[[dict], None],
    done: frozenset = frozenset(),
    groups: int = 1,
) -> None:
    """Every row of ``rows`` in order on ``env``: the row's seeds with ``obstacles`` obstacles
    over the plan's runs that ``done`` (``(row, seed)`` pairs) lacks (a row with any left is
    played whole, its other episodes not handed on, so each episode meets the batch of an
    uninterrupted run), acted by ``policy_for(row, env.num_envs, plan.seed + obstacles)``;
    ``on_episode`` sees each labelled episode as it ends. ``groups``: as ``run_episodes``."""
    k = obstacles
    for row in rows:
        wanted = [(s, r) for r in range(plan.runs) for s in plan.seeds(k, r)]
        todo = {s for s, _ in wanted if (row, s) not in done}
        if not todo:
            continue
        # A row with any episode left is played whole again, in the batches (which scenes
        # share the policy's batch, in which order) of an uninterrupted run, and hands on only
        # the episodes ``done`` lacks: closed-loop outcomes depend on the batch.
        policy = policy_for(row, env.num_envs, plan.seed + k)
        record = episode_labeller(on_episode, row, plan.name, k, dict(wanted), policy)

        def missing(ep: dict, record=record, todo=todo) -> None:
            if ep["seed"] in todo:
                record(ep)

        run_episodes(env, policy, [s for s, _ in wanted], on_episode=missing, groups=groups)
