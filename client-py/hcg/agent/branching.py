"""Branching an env's state: continuations of one saved state, each holding a latent to its
episode's end, for every candidate latent of the plan sampler (``SaveState`` / ``RestoreState``).
The latent ceiling (``hcg.diagnose.latent_ceiling``) reads their outcomes; the branch critic
(``hcg.train.branch_critic``) learns from them.

``branch_scenes``: the trunk (an agent mode, ``hcg`` by default) plays the scenes; at each of
``steps`` every live env's state is saved and restored into one env of a branch pool per
candidate: the prior's mean and ``online.num_latents`` draws at each of ``scales`` (and with
``twin_eps`` > 0 each again with its latent + ``twin_eps`` N(0, I)). Each continuation acts as
one batch of the branch pool's size at every step, so it is the episode played alone from that
state in such a pool."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

import hcg
from hcg import seeds as seed_map
from hcg.agent.agent import Agent, observe
from hcg.config import TrainConfig
from hcg.models.networks import Networks


class HeldLatent(Agent):
    """The plan-conditioned policy following latents given to it (``hold``), never replanning
    and never switching: the continuations' actor."""

    def __init__(self, nets: Networks, config: TrainConfig, num_envs: int, device, seed: int):
        super().__init__(nets, "sampled", config, num_envs, device, seed)

    def hold(self, z: torch.Tensor) -> None:
        """Every env starts following its row of ``z`` (num_envs, z_dim) from its current hand
        pose."""
        self.reset(np.ones(self.num_envs, bool))
        self.z = z.to(self.device).clone()

    def _replan(self, rows, seen, obs, info, env, plans=None) -> None:
        return None


def play_out(env, actor: HeldLatent, obs: dict, info: dict, live: np.ndarray) -> list[dict]:
    """Steps ``env`` from ``obs`` until every env of ``live`` has ended its episode: each one's
    ending (success, termination, steps). Envs outside ``live`` act zeros and are not read.
    The networks act on every env at every step, so each env's actions come from a batch of
    the pool's size whichever have ended (the same numbers as playing it alone in such a pool)."""
    done = ~np.asarray(live, bool)
    out: list[dict | None] = [None] * env.num_envs
    horizon = int(env.pool_options.horizon)
    for _ in range(horizon + 2):
        if done.all():
            break
        actions, grasp = actor.act(obs, info, env)
        actions[done], grasp[done] = 0.0, False
        obs, _, term, trunc, info = env.step(actions, grasp=grasp)
        ended = np.flatnonzero(~done & (term | trunc))
        for i in ended:
            out[i] = {
                "success": bool(info["success"][i] > 0.5),
                "termination": str(info["termination_name"][i]),
                "steps": int(info["step"][i]),
            }
        done[ended] = True
    if not done.all():
        raise RuntimeError(f"continuations {np.flatnonzero(~done).tolist()} did not end")
    return [o for o in out if o is not None]


def branch_points(
    config: TrainConfig, steps: Sequence[int] | None, scales: Sequence[float] | None
) -> tuple[list[int], list[float]]:
    """The steps to branch at (default 0 and ``online.replan_every``: HCG's first two choices),
    sorted and distinct, and the draws' scales (default the acting scale and the prior's own
    1.0), distinct in their order; a ValueError for a step below 0 or a scale not above 0."""
    o = config.online
    steps = sorted({int(s) for s in (steps if steps is not None else (0, o.replan_every))})
    scales = [float(s) for s in (scales if scales is not None else (o.latent_scale, 1.0))]
    scales = list(dict.fromkeys(scales))
    if not steps or steps[0] < 0 or not scales or not min(scales) > 0:
        raise ValueError(f"steps must be >= 0 and scales > 0, got {steps} and {scales}")
    return steps, scales


def branch_scenes(
    address: str,
    config: TrainConfig,
    nets: Networks,
    scenes: Sequence[tuple[int, Sequence[int], dict]],
    steps: Sequence[int],
    scales: Sequence[float],
    trunk: str = "hcg",
    scenes_at_once: int = 2,
    on_state: Callable[[dict], None] | None = None,
    twin_eps: float = 0.0,
    pool_seed: int = 0,
    keep_inputs: bool = False,
) -> list[dict]:
    """The branched states' records of ``scenes``, (obstacle count, seeds, pool options) per
    group (see the module doc). ``keep_inputs``: each record also holds, under ``"inputs"``,
    what the critic read there: the observation's ``points``, ``joints`` and ``remaining``
    and every candidate's ``z`` (in the record's order: the prior's mean, then each scale's
    draws, then the twins)."""
    n = int(config.online.num_latents)
    per_state = 1 + n * len(scales)  # the prior's mean, then n draws per scale
    per_state *= 2 if twin_eps > 0 else 1  # then the twin of each
    b = scenes_at_once
    states: list[dict] = []
    grouping = config.scene_options(grouping=True)["grouping"]
    with torch.no_grad():
        for k, seeds, options in scenes:
            options = dict(options, grouping=grouping)
            main = hcg.make_vec(address, b, seed=pool_seed, **options)
            branch = hcg.make_vec(address, b * per_state, seed=pool_seed, **options)
            try:
                for first in range(0, len(seeds), b):
                    batch = list(seeds[first : first + b])
                    states += _branch_batch(
                        main,
                        branch,
                        nets,
                        config,
                        trunk,
                        batch,
                        k,
                        steps,
                        scales,
                        n,
                        on_state,
                        twin_eps=twin_eps,
                        keep_inputs=keep_inputs,
                    )
            finally:
                main.close()
                branch.close()
    return states


def _branch_batch(
    main,
    branch,
    nets,
    config,
    trunk,
    batch,
    k,
    steps,
    scales,
    n,
    on_state,
    *,
    twin_eps,
    keep_inputs,
):
    """One batch of scenes: the trunk plays them, branching at each of ``steps``."""
    b = main.num_envs
    padded = list(batch) + seed_map.padding(batch[-1], b - len(batch))
    obs, info = main.reset(seed=padded)
    seed = int(batch[0])  # every draw of this batch from its first scene: reruns agree
    acting = Agent(nets, trunk, config, b, torch.device("cpu"), seed)
    draws = torch.Generator().manual_seed(seed + 1)  # the candidates' draws
    nudges = torch.Generator().manual_seed(seed + 3)  # their twins' (the draws as without)
    actor = HeldLatent(nets, config, branch.num_envs, torch.device("cpu"), seed + 2)
    acting.reset(np.ones(b, bool))
    live = np.arange(b) < len(batch)
    trunk_end: dict[int, dict] = {}
    records = []
    t = 0
    for step in [*steps, None]:  # None: play the trunk to its end
        while live.any() and (step is None or t < step):
            actions, grasp = acting.act(obs, info, main, live)
            obs, _, term, trunc, info = main.step(actions, grasp=grasp)
            t += 1
            for i in np.flatnonzero(live & (term | trunc)):
                trunk_end[i] = {
                    "success": bool(info["success"][i] > 0.5),
                    "termination": str(info["termination_name"][i]),
                }
                live[i] = False
        if step is None or not live.any():
            break
        rows = np.flatnonzero(live)
        records += _branch_at(
            main,
            branch,
            nets,
            actor,
            obs,
            rows,
            batch,
            k,
            t,
            scales,
            n,
            draws=draws,
            nudges=nudges,
            twin_eps=twin_eps,
            keep_inputs=keep_inputs,
        )
    for r in records:
        r["trunk"] = trunk_end[r["env"]]
        del r["env"]
        if on_state is not None:
            on_state(r)
    return records


def _branch_at(
    main,
    branch,
    nets,
    actor,
    obs,
    rows,
    batch,
    k,
    t,
    scales,
    n,
    *,
    draws,
    nudges,
    twin_eps,
    keep_inputs,
):
    """The states of trunk envs ``rows`` at step ``t``, each continued once per candidate
    (the sampler's draws from the generator ``draws``) and, with ``twin_eps`` > 0, once per
    twin (``nudges``' noise); with ``keep_inputs`` each record holds what the critic read."""
    seen = observe(nets, obs, torch.device("cpu"), rows)
    state = nets.sampler.encode_state(seen)
    candidates = [nets.sampler.decode_prior_mean(state)[:, None]]  # (R, 1, z)
    for scale in scales:
        candidates.append(nets.sampler.sample_from_state(state, n, draws, scale))
    z = torch.cat(candidates, dim=1)  # (R, 1 + n * scales, z)
    if twin_eps > 0:
        z = torch.cat([z, z + twin_eps * torch.randn(z.shape, generator=nudges)], dim=1)
    q1, q2 = nets.critic(seen, z)
    q = torch.minimum(q1, q2).cpu().numpy()
    per_state = z.shape[1]
    blobs = main.save_state(env_ids=[int(i) for i in rows])
    used = len(rows) * per_state
    # Every env of the branch pool gets a state; those past ``used`` repeat one and are not read.
    fill = [blobs[j // per_state] for j in range(used)] + [blobs[0]] * (branch.num_envs - used)
    held = torch.zeros(branch.num_envs, z.shape[-1])
    held[:used] = z.reshape(used, -1)
    obs_b, info_b = branch.restore_state(fill)
    actor.hold(held)
    ends = play_out(branch, actor, obs_b, info_b, np.arange(branch.num_envs) < used)
    records = []
    half = 1 + n * len(scales)
    for j, i in enumerate(rows):
        mine = ends[j * per_state : (j + 1) * per_state]
        twins = mine[half:]
        rec = {
            "env": int(i),
            "seed": int(batch[i]),
            "obstacles": int(k),
            "step": int(t),
            "prior_mean": {"q": float(q[j, 0]), **mine[0]},
            "scales": {},
        }
        if twins:
            rec["prior_mean"]["twin_success"] = twins[0]["success"]
        if keep_inputs:
            rec["inputs"] = {
                "points": seen.points[j].numpy(),
                "joints": seen.joints[j].numpy(),
                "remaining": seen.remaining[j].numpy(),
                "z": z[j].numpy(),
            }
        for s, scale in enumerate(scales):
            part = slice(1 + s * n, 1 + (s + 1) * n)
            qs = q[j, part]
            rec["scales"][f"{scale:g}"] = {
                "success": [e["success"] for e in mine[part]],
                "termination": [e["termination"] for e in mine[part]],
                "steps": [e["steps"] for e in mine[part]],
                "q": [float(v) for v in qs],
                "pick": int(np.argmax(qs)),
            }
            if twins:
                rec["scales"][f"{scale:g}"]["twin_success"] = [e["success"] for e in twins[part]]
        records.append(rec)
    return records
