"""Where the low-level imitation falls short: the trained plan-conditioned policy acts on
*validation* scenes with the expert's plan as its latent (the ``expert_plan`` row), and at
every step the server's expert plans from the state the policy reached. Measured:

- the policy's action beside the expert's label from the same state, translation and rotation
  apart, by how many plan steps the expert still has to go: median sizes, their ratio and the
  cosine between them (a policy that turns a quarter as much as its expert shows up here);
- where the hand was when the grasp closed (the pose commanded on that step), against the
  grasp the expert planned from the step before: distance of the grasp centres and the turn
  between the hands, median per ending;
- success by how far the expert's first grasp is turned from the starting hand;
- how often the expert's grasp itself moved from one state to the next (> 1 cm or > 10 deg),
  which would make its labels contradict each other.

The test sets are never touched. About 8 minutes for 60 episodes on 2 cores."""

from __future__ import annotations

import numpy as np
import torch

from hcg import seeds as seed_map
from hcg.agent.agent import Agent
from hcg.config import TrainConfig
from hcg.diagnose.agreement import agreement_rows, format_rows
from hcg.eval.runner import eval_env
from hcg.eval.sets import set_plan
from hcg.models.losses import pose6_to_matrix
from hcg.models.networks import Networks
from hcg.poses import rotation_vector


def turn_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (degrees) of the rotation between two poses' orientations."""
    return float(np.degrees(np.linalg.norm(rotation_vector(a[:3, :3].T @ b[:3, :3]))))


def centre_m(a: np.ndarray, b: np.ndarray, tcp: np.ndarray) -> float:
    """How far apart two hand poses hold their grasp centres (m); ``tcp`` is the grasp centre
    as a homogeneous point (4,) in the hand frame (the server's:
    ``Client.hand().tcp_homogeneous()``)."""
    return float(np.linalg.norm((a @ tcp)[:3] - (b @ tcp)[:3]))


def validation_seeds(config: TrainConfig, scenes: int) -> dict[int, list[int]]:
    """The first ``scenes`` validation scenes of each obstacle count (runs in order)."""
    plan = set_plan(config, "validation")
    return {
        k: [s for r in range(plan.runs) for s in plan.seeds(k, r)][:scenes]
        for k in plan.obstacle_counts
    }


def run_scenes(address: str, config: TrainConfig, nets: Networks, seeds_by_count: dict):
    """Acts every scene; returns (per-step (policy action, expert action, steps to go),
    per-episode records)."""
    plan = set_plan(config, "validation")
    pairs, episodes = [], []
    for count, seeds in seeds_by_count.items():
        env = eval_env(address, config, plan, count)
        b = env.num_envs
        agent = Agent(nets, "expert_plan", config, b, torch.device("cpu"), config.seed)
        try:
            tcp = env.client.hand().tcp_homogeneous()
            for start in range(0, len(seeds), b):
                chunk = seeds[start : start + b]
                n = len(chunk)
                obs, info = env.reset(seed=chunk + seed_map.padding(chunk[-1], b - n))
                agent.reset(np.ones(b, bool))
                alive = np.arange(b) < n
                grasps: list[list] = [[] for _ in range(b)]  # the expert's grasp at each state
                start_pose = info["world_from_ee"].copy()
                while alive.any():
                    ids = [int(i) for i in np.flatnonzero(alive)]
                    plans = dict(zip(ids, env.expert_plan(env_ids=ids), strict=True))
                    actions, grasp = agent.act(obs, info, env, alive, plans)
                    for i, p in plans.items():
                        grasps[i].append(p["world_from_grasp"] if p["found"] else None)
                        if p["found"] and len(p["actions"]):
                            pairs.append(
                                (actions[i].copy(), np.asarray(p["actions"][0]), len(p["actions"]))
                            )
                    before = info["world_from_ee"].copy()
                    obs, _, term, trunc, info = env.step(actions, grasp=grasp)
                    for i in np.flatnonzero(alive & (term | trunc)):
                        alive[i] = False
                        rec = episode_record(
                            chunk[i],
                            count,
                            info,
                            i,
                            before[i],
                            actions[i],
                            grasp[i],
                            grasps[i],
                            tcp,
                        )
                        if grasps[i] and grasps[i][0] is not None:
                            rec["start_turn_deg"] = turn_deg(start_pose[i], grasps[i][0])
                        episodes.append(rec)
        finally:
            env.close()
    return pairs, episodes


def episode_record(seed, count, info, i, before, action, requested, grasps, tcp) -> dict:
    rec = {"seed": int(seed), "obstacles": count, "ending": str(info["termination_name"][i])}
    known = [g for g in grasps if g is not None]
    rec["label_switches"] = [
        bool(centre_m(a, b, tcp) > 0.01 or turn_deg(a, b) > 10.0)
        for a, b in zip(known, known[1:], strict=False)
    ]
    if bool(info["grasp_attempted"][i]) and grasps and grasps[-1] is not None:
        # A requested grasp closes where the hand was; the trigger fires after the step's move.
        move = pose6_to_matrix(torch.as_tensor(action[None], dtype=torch.float64))[0].numpy()
        hand = before if requested else before @ move
        rec["grasp_centre_off_m"] = centre_m(hand, grasps[-1], tcp)
        rec["grasp_turn_deg"] = turn_deg(hand, grasps[-1])
    return rec


def summarise(pairs: list, episodes: list[dict]) -> dict:
    """Every number the diagnostic reports (``format_summary`` prints them)."""
    endings: dict[str, int] = {}
    for e in episodes:
        endings[e["ending"]] = endings.get(e["ending"], 0) + 1
    table = []
    if pairs:
        table = agreement_rows(
            np.array([p[0] for p in pairs]),
            np.array([p[1] for p in pairs]),
            np.array([p[2] for p in pairs]),
        )
    at_grasp = {}
    for ending in sorted({e["ending"] for e in episodes if "grasp_turn_deg" in e}):
        es = [e for e in episodes if e["ending"] == ending and "grasp_turn_deg" in e]
        at_grasp[ending] = {
            "n": len(es),
            "centre_off_m": float(np.median([e["grasp_centre_off_m"] for e in es])),
            "turn_deg": float(np.median([e["grasp_turn_deg"] for e in es])),
        }
    turns = [e for e in episodes if "start_turn_deg" in e]
    by_turn = []
    if turns:
        edges = np.percentile([e["start_turn_deg"] for e in turns], [0, 100 / 3, 200 / 3, 100])
        for lo, hi in zip(edges, edges[1:], strict=False):
            es = [e for e in turns if lo <= e["start_turn_deg"] <= hi]
            rate = float(np.mean([e["ending"] == "success" for e in es])) if es else None
            by_turn.append({"turn_deg": [float(lo), float(hi)], "n": len(es), "success": rate})
    switches = [s for e in episodes for s in e["label_switches"]]
    return {
        "endings": endings,
        "actions": table,
        "at_grasp": at_grasp,
        "success_by_start_turn": by_turn,
        "label_switch_rate": float(np.mean(switches)) if switches else 0.0,
        "label_switch_states": len(switches),
        "episodes": episodes,
    }


def imitation_gap(address: str, config: TrainConfig, nets: Networks, scenes: int = 12) -> dict:
    """The diagnostic on the first ``scenes`` validation scenes of each obstacle count."""
    with torch.no_grad():
        pairs, episodes = run_scenes(address, config, nets, validation_seeds(config, scenes))
    return summarise(pairs, episodes)


def format_summary(s: dict) -> str:
    lines = [f"{len(s['episodes'])} validation episodes, policy + expert plan: {s['endings']}"]
    lines += ["", "policy's action against the expert's label from the same state (medians):"]
    lines += format_rows(s["actions"])
    lines += ["", "where the grasp closed, against the expert's grasp from the step before:"]
    for ending, g in s["at_grasp"].items():
        off, turn = 100 * g["centre_off_m"], g["turn_deg"]
        lines.append(f"  {ending}: {g['n']} grasps, centre {off:.1f} cm off, turned {turn:.0f} deg")
    if s["success_by_start_turn"]:
        lines += ["", "success by how far the expert's first grasp is turned from the start:"]
        for b in s["success_by_start_turn"]:
            lo, hi = b["turn_deg"]
            rate = "-" if b["success"] is None else f"{b['success']:.2f}"
            lines.append(f"  {lo:3.0f}-{hi:3.0f} deg: {rate} of {b['n']}")
    lines += [
        "",
        "the expert's grasp moved > 1 cm or > 10 deg between consecutive states: "
        f"{s['label_switch_rate']:.3f} of {s['label_switch_states']}",
    ]
    return "\n".join(lines)
