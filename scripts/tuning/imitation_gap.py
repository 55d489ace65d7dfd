"""Where the low-level imitation falls short: the trained plan-conditioned policy acts on
*validation* scenes with the expert's plan as its latent (the "policy + expert plan" row), and
at every step the server's expert plans from the state the policy reached. Printed:

- the policy's action beside the expert's label from the same state, translation and rotation
  apart, by how many plan steps the expert still has to go: median sizes, their ratio and the
  cosine between them (a policy that turns a quarter as much as its expert shows up here);
- where the hand was when the grasp closed (the pose commanded on that step), against the
  grasp the expert planned from the step before: distance of the grasp centres and the turn
  between the hands, median per ending;
- how often the expert's grasp itself moved from one state to the next (> 1 cm or > 10 deg),
  which would make its labels contradict each other.

The test sets are never touched. About 8 minutes for 60 episodes on 2 cores.

    .venv/bin/python scripts/tuning/imitation_gap.py ADDR --run RUN --out RUN/imitation_gap.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from trained_run import load_trained_run  # this folder's

from hcg.models import pose6_to_matrix
from hcg.poses import rotation_vector
from hcg.train.agent import TCP_IN_HAND_M, Agent
from hcg.train.evaluate import eval_env, set_plan

TCP = np.array([*TCP_IN_HAND_M, 1.0])
BINS = ((0, 3), (3, 6), (6, 10**6))  # plan steps the expert still had to go


def turn_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (degrees) of the rotation between two poses' orientations."""
    return float(np.degrees(np.linalg.norm(rotation_vector(a[:3, :3].T @ b[:3, :3]))))


def centre_m(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm((a @ TCP)[:3] - (b @ TCP)[:3]))


def run_scenes(address, config, nets, seeds_by_count):
    """Acts every scene; returns (per-step label pairs, per-episode records)."""
    plan = set_plan(config, "validation")
    pairs, episodes = [], []
    for count, seeds in seeds_by_count.items():
        env = eval_env(address, config, plan, count)
        b = env.num_envs
        agent = Agent(nets, "expert_plan", config, b, torch.device("cpu"), config.seed)
        try:
            for start in range(0, len(seeds), b):
                chunk = seeds[start : start + b]
                n = len(chunk)
                padded = chunk + [chunk[-1] + 10_000 + j for j in range(b - n)]
                obs, info = env.reset(seed=padded)
                agent.begin(np.ones(b, bool))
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
                            chunk[i], count, info, i, before[i], actions[i], grasp[i], grasps[i]
                        )
                        if grasps[i] and grasps[i][0] is not None:
                            rec["start_turn_deg"] = turn_deg(start_pose[i], grasps[i][0])
                        episodes.append(rec)
        finally:
            env.close()
    return pairs, episodes


def episode_record(seed, count, info, i, before, action, requested, grasps) -> dict:
    rec = {"seed": int(seed), "obstacles": count, "ending": str(info["termination_name"][i])}
    known = [g for g in grasps if g is not None]
    rec["label_switches"] = [
        bool(centre_m(a, b) > 0.01 or turn_deg(a, b) > 10.0)
        for a, b in zip(known, known[1:], strict=False)
    ]
    if bool(info["grasp_attempted"][i]) and grasps and grasps[-1] is not None:
        # A requested grasp closes where the hand was; the trigger fires after the step's move.
        move = pose6_to_matrix(torch.as_tensor(action[None], dtype=torch.float64))[0].numpy()
        hand = before if requested else before @ move
        rec["grasp_centre_off_m"] = centre_m(hand, grasps[-1])
        rec["grasp_turn_deg"] = turn_deg(hand, grasps[-1])
    return rec


def action_table(pairs) -> list[dict]:
    policy = np.array([p[0] for p in pairs])
    expert = np.array([p[1] for p in pairs])
    to_go = np.array([p[2] for p in pairs])
    return agreement_rows(policy, expert, to_go)


def agreement_rows(policy: np.ndarray, expert: np.ndarray, to_go: np.ndarray) -> list[dict]:
    """Poses (N, 6) of the policy against the expert's, translation and rotation apart, by
    ``BINS`` of plan steps left: median sizes, their ratio and the cosine between them."""
    rows = []
    for part, cols in (("translation (m)", slice(0, 3)), ("rotation (rad)", slice(3, 6))):
        a, e = policy[:, cols], expert[:, cols]
        na, ne = np.linalg.norm(a, axis=1), np.linalg.norm(e, axis=1)
        for lo, hi in BINS:
            m = (to_go > lo) & (to_go <= hi) & (ne > 1e-4)
            if not m.any():
                continue
            cos = (a[m] * e[m]).sum(1) / np.maximum(na[m] * ne[m], 1e-12)
            rows.append(
                {
                    "part": part,
                    "steps_to_go": f"{lo + 1}-{hi}" if hi < 10**6 else f"> {lo}",
                    "n": int(m.sum()),
                    "expert": float(np.median(ne[m])),
                    "policy": float(np.median(na[m])),
                    "ratio": float(np.median(na[m] / ne[m])),
                    "cos": float(np.median(cos)),
                }
            )
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("address")
    p.add_argument("--run", required=True, help="a trained run folder (its models.pt, config.json)")
    p.add_argument("--out", help="JSON with every number printed (default RUN/imitation_gap.json)")
    p.add_argument("--scenes", type=int, default=12, help="validation scenes per obstacle count")
    args = p.parse_args()
    run = Path(args.run)
    config, nets, _ = load_trained_run(run, "policy")
    nets.eval()
    plan = set_plan(config, "validation")
    seeds = {
        k: [s for r in range(plan.runs) for s in plan.seeds(k, r)][: args.scenes]
        for k in plan.obstacle_counts
    }
    pairs, episodes = run_scenes(args.address, config, nets, seeds)

    endings: dict[str, int] = {}
    for e in episodes:
        endings[e["ending"]] = endings.get(e["ending"], 0) + 1
    print(f"{len(episodes)} validation episodes, policy + expert plan: {endings}")
    table = action_table(pairs)
    print("\npolicy's action against the expert's label from the same state (medians):")
    head = ("part", "plan steps left", "states", "expert", "policy", "ratio", "cos")
    print("{:<16} {:>15} {:>6} {:>7} {:>7} {:>6} {:>5}".format(*head))
    for r in table:
        print(
            f"{r['part']:<16} {r['steps_to_go']:>15} {r['n']:>6} {r['expert']:>7.3f} "
            f"{r['policy']:>7.3f} {r['ratio']:>6.2f} {r['cos']:>5.2f}"
        )
    at_grasp = {}
    print("\nwhere the grasp closed, against the expert's grasp from the step before (medians):")
    for ending in sorted({e["ending"] for e in episodes if "grasp_turn_deg" in e}):
        es = [e for e in episodes if e["ending"] == ending and "grasp_turn_deg" in e]
        at_grasp[ending] = {
            "n": len(es),
            "centre_off_m": float(np.median([e["grasp_centre_off_m"] for e in es])),
            "turn_deg": float(np.median([e["grasp_turn_deg"] for e in es])),
        }
        g = at_grasp[ending]
        off, turn = 100 * g["centre_off_m"], g["turn_deg"]
        print(f"  {ending}: {g['n']} grasps, centre {off:.1f} cm off, turned {turn:.0f} deg")
    turns = [e for e in episodes if "start_turn_deg" in e]
    by_turn = []
    if turns:
        edges = np.percentile([e["start_turn_deg"] for e in turns], [0, 100 / 3, 200 / 3, 100])
        print("\nsuccess by how far the expert's first grasp is turned from the starting hand:")
        for lo, hi in zip(edges, edges[1:], strict=False):
            es = [e for e in turns if lo <= e["start_turn_deg"] <= hi]
            rate = float(np.mean([e["ending"] == "success" for e in es]))
            by_turn.append({"turn_deg": [float(lo), float(hi)], "n": len(es), "success": rate})
            print(f"  {lo:3.0f}-{hi:3.0f} deg: {rate:.2f} of {len(es)}")
    switches = [s for e in episodes for s in e["label_switches"]]
    switch_rate = float(np.mean(switches)) if switches else 0.0
    print(
        "\nthe expert's grasp moved > 1 cm or > 10 deg between consecutive states: "
        f"{switch_rate:.3f} of {len(switches)}"
    )
    out = Path(args.out) if args.out else run / "imitation_gap.json"
    summary = {
        "endings": endings,
        "actions": table,
        "at_grasp": at_grasp,
        "success_by_start_turn": by_turn,
        "label_switch_rate": switch_rate,
        "episodes": episodes,
    }
    out.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"everything is in {out}")


if __name__ == "__main__":
    main()
