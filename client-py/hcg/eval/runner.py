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
from hcg.eval import policy as policies
from hcg.eval.policy import Policy, PolicyFactory
from hcg.eval.sets import SetPlan

# The env's info key for the number of obstacles a scene really holds, when the server reports
# one; without it episodes carry the count asked for.
REAL_OBSTACLES_KEYS = ("num_obstacles", "obstacles")


def eval_env(address: str, config: TrainConfig, plan: SetPlan, obstacles: int):
    """One pool for a set's scenes with ``obstacles`` obstacles (asked as min = max)."""
    envs = max(1, min(config.eval.envs, plan.scenes_per_count * plan.runs))
    options = config.scene_options((obstacles, obstacles), plan.spec.object_set, plan.spec.split)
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
    env, policy: Policy, seeds: Sequence[int], on_episode: Callable[[dict], None] | None = None
) -> list[dict]:
    """One episode per seed, acted by ``policy``. The first ``num_envs`` seeds start together;
    whenever an env's episode ends it takes the next seed (a masked reset), so no env runs
    scenes nobody counts while seeds are left. Returns the episodes in the order of ``seeds``;
    ``on_episode`` sees each as it ends."""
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
    while (slot >= 0).any():
        active = slot >= 0
        actions, grasp = policies.act(policy, obs, info, env, active)
        obs, reward, term, trunc, info = env.step(actions, grasp=grasp)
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
        refill = ended[: len(pending)]
        if len(refill):
            mask = np.zeros(b, bool)
            mask[refill] = True
            nxt = [pending.popleft() for _ in refill]
            obs, info = env.reset(seed=[seeds[j] for j in nxt], options={"reset_mask": mask})
            policies.reset_policy(policy, mask)
            slot[refill] = nxt
            total[refill] = 0.0
            age[refill] = 0
    return [r for r in results if r is not None]


def episode_labeller(on_episode, mode: str, set_name: str, k: int, run_of: dict, policy: Policy):
    """A ``run_episodes`` callback: labels each episode (row, set, obstacles, run, network
    time) and hands it to ``on_episode``."""

    def record(ep: dict) -> None:
        ep.update(
            mode=mode,
            set=set_name,
            obstacles=k,
            run=run_of[ep["seed"]],
            network_ms=policies.network_ms(policy),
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
) -> None:
    """Every row of ``rows`` in order on ``env``: the row's seeds with ``obstacles`` obstacles
    over the plan's runs that ``done`` (``(row, seed)`` pairs) lacks, acted by
    ``policy_for(row, env.num_envs, plan.seed + obstacles)``; ``on_episode`` sees each labelled
    episode as it ends."""
    k = obstacles
    for row in rows:
        wanted = [(s, r) for r in range(plan.runs) for s in plan.seeds(k, r)]
        todo = [(s, r) for s, r in wanted if (row, s) not in done]
        if not todo:
            continue
        policy = policy_for(row, env.num_envs, plan.seed + k)
        record = episode_labeller(on_episode, row, plan.name, k, dict(todo), policy)
        run_episodes(env, policy, [s for s, _ in todo], on_episode=record)
