"""How different the sampler's latent plans are (the ``hcg`` row's ``latent_spread``), and the
latent-plan picture's data: the plans of one scene imagined forward through the policy
(``hcg.agent.imagine``), measured or drawn over the scene's cloud. The hand's geometry (its
grasp centre for the paths, its outline for the picture) is the server's, read from the env's
client (``Client.hand()``); the picture's data carry it to wherever they are drawn."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from hcg.agent.agent import Agent
from hcg.agent.imagine import imagine_latent_plans
from hcg.client.hand import HandGeometry
from hcg.eval.plots import latent_plans
from hcg.eval.runner import reset_some
from hcg.eval.sets import SetPlan
from hcg.models.networks import Networks


def _mean_pairwise(x: np.ndarray) -> float:
    """Mean Euclidean distance over the pairs of rows of ``x`` (n, d); 0 for one row."""
    n = len(x)
    if n < 2:
        return 0.0
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    return float(d[np.triu_indices(n, 1)].mean())


@torch.no_grad()
def latent_spread(
    agent: Agent,
    obs: dict,
    world_from_ee: np.ndarray,
    env_ids: Sequence[int] | None = None,
    steps: int = 12,
    *,
    tcp_in_hand_m: Sequence[float],
) -> dict:
    """How different the sampler's latent plans are: for each env in ``env_ids`` (default all)
    the agent samples its ``online.num_latents`` latents and rolls each ``steps`` steps through
    the policy (``imagine_latent_plans``; the grasp centre is ``tcp_in_hand_m``, the server's).
    Per scene: the mean pairwise distance (m) of the final grasp-centre positions
    (``end_spread_m``) and of the predicted goal positions (``goal_spread_m``), how far the
    grasp centre travels (``travel_m``, mean over latents), and the span of the critic's values
    (``q_span``, max - min); the summary means them over the scenes
    (``latent_spread_summary``)."""
    world_from_ee = np.asarray(world_from_ee)
    ids = range(len(world_from_ee)) if env_ids is None else env_ids
    per_scene = []
    for i in ids:
        paths, goals, q, _ = imagine_latent_plans(
            agent, obs, world_from_ee[i], int(i), steps, tcp_in_hand_m=tcp_in_hand_m
        )
        per_scene.append(
            {
                "end_spread_m": _mean_pairwise(paths[:, -1]),
                "goal_spread_m": _mean_pairwise(goals[:, :3, 3]),
                "travel_m": float(np.linalg.norm(paths[:, -1] - paths[:, 0], axis=-1).mean()),
                "q_span": float(np.max(q) - np.min(q)),
                "latents": len(q),
                "latent_scale": agent.latent_scale,
                "learned_prior": agent.nets.sampler.prior is not None,
            }
        )
    return latent_spread_summary(per_scene, steps)


def latent_spread_summary(per_scene: Sequence[dict], steps: int = 12) -> dict:
    """Means over scenes of ``latent_spread``'s per-scene values (kept under ``per_scene``)."""
    per_scene = list(per_scene)
    out: dict = {"scenes": len(per_scene), "steps": steps, "per_scene": per_scene}
    out["latents"] = per_scene[0]["latents"] if per_scene else None
    out["latent_scale"] = per_scene[0].get("latent_scale", 1.0) if per_scene else None
    out["learned_prior"] = bool(per_scene and per_scene[0].get("learned_prior", False))
    for key in ("end_spread_m", "goal_spread_m", "travel_m", "q_span"):
        values = [s[key] for s in per_scene]
        out[key] = float(np.mean(values)) if values else None
    out["q_span_max"] = max((s["q_span"] for s in per_scene), default=None)
    return out


def scene_spreads(env, nets, config, device, plan: SetPlan, k: int, n: int) -> list[dict]:
    """``latent_spread``'s per-scene values on the first ``n`` scenes of run 0 with ``k``
    obstacles."""
    seeds = plan.seeds(k, 0)[:n]
    agent = Agent(nets, "hcg", config, env.num_envs, device, seed=plan.seed + k)
    tcp = env.client.hand().tcp_in_hand_m
    out = []
    for start in range(0, len(seeds), env.num_envs):
        chunk = seeds[start : start + env.num_envs]
        obs, info = reset_some(env, chunk)
        summary = latent_spread(
            agent, obs, info["world_from_ee"], range(len(chunk)), tcp_in_hand_m=tcp
        )
        out += summary["per_scene"]
    return out


def latent_plan_data(env, nets: Networks, config, device, plan: SetPlan, k: int) -> dict:
    """The sampled latent plans of the set's first scene with ``k`` obstacles and its cloud in
    the world frame (numpy arrays), and the server's hand geometry (``hand``) they were
    imagined and are drawn with, for ``draw_latent_plans``."""
    seed = plan.seeds(k, 0)[0]
    obs, info = reset_some(env, [seed])
    agent = Agent(nets, "hcg", config, env.num_envs, device, seed=config.eval.seed)
    world_from_ee = info["world_from_ee"][0]
    hand: HandGeometry = env.client.hand()
    paths, goals, q, chosen = imagine_latent_plans(
        agent, obs, world_from_ee, 0, tcp_in_hand_m=hand.tcp_in_hand_m
    )
    pts = obs["points"][0]
    xyz = pts[:, :3] @ world_from_ee[:3, :3].T + world_from_ee[:3, 3]
    return {
        "cloud": np.concatenate([xyz, pts[:, 3:]], axis=1),
        "world_from_ee": np.array(world_from_ee),
        "paths": paths,
        "goals": goals,
        "q": q,
        "chosen": chosen,
        "hand": hand,
        "title": f"{plan.name} scene seed {seed} ({k} obstacles)",
    }


def draw_latent_plans(data: dict, out: Path) -> None:
    """``latent_plan_data``'s plans drawn over the scene's cloud into ``out/latent_plans.png``."""
    latent_plans(
        data["cloud"],
        data["world_from_ee"],
        data["paths"],
        data["goals"],
        data["q"],
        data["chosen"],
        out / "latent_plans.png",
        title=data["title"],
        hand=data["hand"],
    )
