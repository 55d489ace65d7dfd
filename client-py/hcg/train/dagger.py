"""DAgger with the server's expert: label the states the learned policy itself visits.

A round runs the current networks on fresh training scenes; at every step the server's expert
plans from each env's true state (the ``Plan`` request, the same planner that made the
demonstrations), and that plan labels the step: the action to its first pose, the grasp pose
as the goal, "grasp now" when the plan is empty (the hand is at its grasp), and the plan's
poses for the plan encoder. What is executed is the learner's own action (or, with
``expert_action_prob``, the expert's). The labelled episodes are stored in the expert dataset
format, one folder per round, with their provenance in ``meta.json`` (round, which policy,
which networks file), and are resumable like ``collect``: a rerun skips the seeds already
stored. Steps where the expert finds no plan are executed but not labelled.

The plan-conditioned policy acts as in the ``expert_plan`` evaluation row (the expert's plan
embedded every ``replan_every`` steps as its latent), or, on ``dagger.sampled_fraction`` of a
round's episodes, with the plan sampler's draws (the ``sampled`` mode): the expert's plan tells
the policy where to go, the sampler's latent where the hierarchy itself would have gone, and
only the latter visits the states the hierarchy meets when it acts. The single-object policy
acts alone on scenes without obstacles. BC (the latent-free baseline) has rounds of its own
(kind ``bc``): it acts alone (the ``bc`` mode) on cluttered scenes of its own seed range, the
same expert labels them, and BC is fine-tuned on the expert data plus its own rounds, never the
policy's, so its row's DAgger is its own. Each episode's acting mode is in ``episodes.jsonl``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

import hcg
from hcg import killpoints
from hcg import seeds as seed_map
from hcg.agent.agent import Agent
from hcg.config import TrainConfig
from hcg.data.dataset import FORMAT, ExpertDatasetWriter
from hcg.models.networks import load_networks
from hcg.poses import delta_between
from hcg.progress import progress_bar
from hcg.runtime import torch_threads
from hcg.train.offline import train_offline

# Dataset kind -> acting mode ("clutter": the plan-conditioned policy; the order fixes each
# kind's random streams, ``dagger_round``).
KINDS = {"clutter": "expert_plan", "single": "single", "bc": "bc"}


def round_episodes(config: TrainConfig, kind: str) -> int:
    """Episodes per round of ``kind``."""
    d = config.dagger
    return {"clutter": d.episodes, "single": d.single_episodes, "bc": d.bc_episodes}[kind]


def round_seeds(config: TrainConfig, kind: str, round_index: int) -> list[int]:
    """Training-split scenes of round ``round_index`` (1-based), disjoint from the expert
    data's seeds, from the other kinds' rounds and from every evaluation set (``hcg.seeds``)."""
    return list(seed_map.dagger_seeds(kind, round_index, round_episodes(config, kind)))


def acting_modes(config: TrainConfig, kind: str, seeds: list[int]) -> dict[int, str]:
    """The acting mode of each seed of a round: for clutter, ``sampled`` on an evenly spread
    ``dagger.sampled_fraction`` of them (fixed per seed, so a resumed round acts alike)."""
    f = config.dagger.sampled_fraction
    if not (isinstance(f, int | float) and 0.0 <= f <= 1.0):
        raise ValueError(f"dagger.sampled_fraction must be a number in [0, 1], got {f!r}")
    if kind != "clutter":
        return {s: KINDS[kind] for s in seeds}
    return {
        s: "sampled" if int((i + 1) * f) > int(i * f) else KINDS[kind] for i, s in enumerate(seeds)
    }


def expert_label(world_from_ee: np.ndarray, plan: dict) -> dict:
    """The expert's labels for one state from its plan there (``found`` plans only)."""
    hands = np.asarray(plan["world_from_hand"], np.float64).reshape(-1, 4, 4)
    grasp_now = len(hands) == 0
    action = np.zeros(6, np.float32) if grasp_now else delta_between(world_from_ee, hands[0])
    ee_from_plan = (np.linalg.inv(world_from_ee) @ hands).astype(np.float32)
    return {
        "expert_action": action,
        "expert_goal": delta_between(world_from_ee, np.asarray(plan["world_from_grasp"])),
        "expert_grasp": grasp_now,
        "ee_from_plan": ee_from_plan.reshape(-1, 4, 4),
        "plan_length": len(hands),
    }


def _episode_arrays(steps: list[dict]) -> dict[str, np.ndarray]:
    k = max(1, max(s["plan_length"] for s in steps))
    eye = np.eye(4, dtype=np.float32)
    plans = np.broadcast_to(eye, (len(steps), k, 4, 4)).copy()
    for t, s in enumerate(steps):
        plans[t, : s["plan_length"]] = s["ee_from_plan"]
    probed = {}
    if all("closure_success" in s for s in steps):
        probed["closure_success"] = np.array([s["closure_success"] for s in steps], bool)
    return {
        **probed,
        "points": np.stack([s["points"] for s in steps]).astype(np.float32),
        "joints": np.stack([s["joints"] for s in steps]).astype(np.float32),
        "remaining": np.array([s["remaining"] for s in steps], np.uint32),
        "expert_action": np.stack([s["expert_action"] for s in steps]).astype(np.float32),
        "expert_goal": np.stack([s["expert_goal"] for s in steps]).astype(np.float32),
        "expert_grasp": np.array([s["expert_grasp"] for s in steps], bool),
        "executed_action": np.stack([s["executed_action"] for s in steps]).astype(np.float32),
        "perturbed": np.array([s["perturbed"] for s in steps], bool),
        "ee_from_plan": plans,
        "plan_length": np.array([s["plan_length"] for s in steps], np.uint32),
        "reward": np.array([s["reward"] for s in steps], np.float32),
        "done": np.array([s["done"] for s in steps], bool),
    }


def file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def dagger_round(
    address: str,
    run_dir: str | Path,
    config: TrainConfig,
    device: torch.device,
    kind: str,
    round_index: int,
    progress: bool = True,
) -> Path:
    """Runs round ``round_index`` for ``kind`` ("clutter", "single" or "bc") with the networks
    in ``run_dir/models.pt`` and stores it under ``run_dir/data/dagger_<kind>_r<N>``
    (returned)."""
    if kind not in KINDS:
        raise ValueError(f"unknown DAgger kind {kind!r}; choose from {sorted(KINDS)}")
    run_dir = Path(run_dir)
    out = run_dir / "data" / f"dagger_{kind}_r{round_index}"
    models = run_dir / "models.pt"
    options = config.scene_options(single=kind == "single")  # the dataset's scenes
    d = config.dagger
    corridor = labeller_corridor(config)
    seeds = round_seeds(config, kind, round_index)
    if not seeds:
        raise ValueError(f"DAgger {kind} round {round_index} has no episodes to play")
    modes = acting_modes(config, kind, seeds)
    with torch_threads(d.threads):
        nets, trained = load_networks(config.model_config(), models, device)
        nets.eval()
        meta = {
            "format": FORMAT,
            "hcg_version": hcg.__version__,
            "source": "dagger",
            "options": options,
            "rollout": {
                "kind": kind,
                "round": round_index,
                "acting": KINDS[kind],  # the rest: "sampled" (each episode's in the index)
                "sampled_fraction": d.sampled_fraction if kind == "clutter" else 0.0,
                "expert_action_prob": d.expert_action_prob,
                "probe_grasps": d.probe_grasps,
                "corridor": corridor,
                "noise_seed": config.seed,
            },
            "policy": {"networks": str(models), "phases_trained": sorted(trained)},
            # The labeller plans with the server's default budget (no budget is asked).
            "planner": labeller_planner(address),
            "requested_seeds": {"first": seeds[0], "count": len(seeds)},
        }
        writer = ExpertDatasetWriter(out, meta)
        done = writer.done_seeds()
        todo = [s for s in seeds if s not in done]
        if not todo:
            return out
        # One acting mode per wave: the seeds of each mode in turn, in seed order. The waves
        # are cut from all the round's seeds, not the ones left, and a wave with any seed left
        # is played whole again (storing only what is missing): a resumed round acts every
        # episode in the batch it had in an uninterrupted one, to the same labels.
        waves = []
        for mode in sorted(set(modes.values())):
            group = [s for s in seeds if modes[s] == mode]
            waves += [(mode, group[i : i + d.envs]) for i in range(0, len(group), d.envs)]
        # The networks file it started from (a resumed round may meet newer weights: say so).
        with open(writer.root / "policy_digest.txt", "a") as f:
            f.write(file_digest(models) + "\n")
        # The clutter policies act on the server's groups (the single-object one samples its own).
        acting = config.scene_options(single=kind == "single", grouping=kind != "single")
        env = hcg.make_vec(address, min(d.envs, len(seeds)), seed=seeds[0], **acting)
        bar = progress_bar(
            progress,
            total=len(seeds),
            initial=len(seeds) - len(todo),
            desc=f"dagger {kind} r{round_index}",
            unit="episode",
        )
        ends: dict[str, int] = {}
        try:
            seed = config.seed + round_index
            for w, (mode, wave) in enumerate(waves):
                left = [s for s in wave if s not in done]
                if not left:
                    continue
                # Each wave's own streams: the same draws whichever waves ran before it.
                rng = np.random.default_rng([config.seed, round_index, list(KINDS).index(kind), w])
                agent = Agent(nets, mode, config, env.num_envs, device, seed=seed)
                for ep in run_labelled(
                    env, agent, wave, d.expert_action_prob, rng, corridor, d.probe_grasps
                ):
                    if ep["scene_seed"] not in left:
                        continue  # stored before a kill; played again for the batch's sake
                    writer.add({**ep, "acting": mode})
                    ends[ep["termination"]] = ends.get(ep["termination"], 0) + 1
                    bar.update(1)
                    bar.set_postfix(ends)
                writer.flush()  # a wave is the unit a resume restarts from: stored whole
                killpoints.reached("dagger")
        finally:
            writer.flush()
            bar.close()
            env.close()
    return out


def labeller_planner(address: str) -> dict:
    """The planner the labelling expert plans with: the server's default (``Client.plan``
    without a budget; the iteration-bounded one from hcg-server 0.4.0 on)."""
    with hcg.Client(address) as client:
        return client.planner_budget()


def labeller_corridor(config: TrainConfig) -> dict[str, float]:
    """The approach corridor the labelling expert plans with (``Client.plan``); empty for
    the server's own."""
    d = config.dagger
    corridor = {"approach_rad": d.approach_rad, "approach_lateral_m": d.approach_lateral_m}
    return {k: v for k, v in corridor.items() if v is not None}


def run_labelled(
    env,
    agent: Agent,
    seeds: list[int],
    expert_prob: float,
    rng,
    corridor: dict | None = None,
    probe_grasps: bool = False,
) -> list[dict]:
    """One episode per seed, acted by ``agent`` and labelled by the expert at every step
    (planning with the approach ``corridor``, ``labeller_corridor``); with ``probe_grasps``
    each labelled state also gets ``closure_success``, probed in the server before the step."""
    b = env.num_envs
    padded = list(seeds) + [seeds[-1] + 10_000 + i for i in range(b - len(seeds))]
    obs, info = env.reset(seed=padded)
    agent.reset(np.ones(b, bool))
    active = np.arange(b) < len(seeds)
    steps: list[list[dict]] = [[] for _ in range(b)]
    episodes: list[dict | None] = [None] * b
    planning = np.zeros(b)
    horizon = int(env.pool_options.horizon)
    for _ in range(horizon + 2):
        rows = [int(i) for i in np.flatnonzero(active)]
        if not rows:
            break
        # Probed first: a probe leaves the env as it was, and plans read the same state.
        closure = {}
        if probe_grasps:
            probe = env.probe_grasp(env_ids=rows)
            closure = dict(zip(rows, probe["success"].tolist(), strict=True))
        # The server plans the labels while the agent acts, unless the agent reads them now.
        pending = env.expert_plan_async(env_ids=rows, **(corridor or {}))
        if agent.wants_plans(active):
            plans = dict(zip(rows, pending.result(), strict=True))
            actions, grasp = agent.act(obs, info, env, active, plans=plans)
        else:
            actions, grasp = agent.act(obs, info, env, active)
            plans = dict(zip(rows, pending.result(), strict=True))
        labels: dict[int, dict] = {}
        for i in rows:
            p = plans[i]
            if not p["found"]:
                continue
            planning[i] += float(p.get("planning_time_s", 0.0))
            labels[i] = expert_label(np.asarray(info["world_from_ee"][i]), p)
            if expert_prob > 0 and rng.random() < expert_prob:
                actions[i] = labels[i]["expert_action"]
                grasp[i] = labels[i]["expert_grasp"]
        before = obs
        obs, reward, term, trunc, info = env.step(actions, grasp=grasp)
        done = term | trunc
        for i in rows:
            if i in labels:
                steps[i].append(
                    {
                        "points": np.array(before["points"][i]),
                        "joints": np.array(before["joints"][i]),
                        "remaining": int(before["remaining"][i, 0]),
                        "executed_action": actions[i].copy(),
                        "perturbed": False,
                        "reward": float(reward[i]),
                        "done": bool(done[i]),
                        **labels[i],
                        **({"closure_success": closure[i]} if i in closure else {}),
                    }
                )
            if done[i]:
                labelled = steps[i]
                episodes[i] = {
                    "scene_seed": int(padded[i]),
                    "steps": len(labelled),
                    "termination": str(info["termination_name"][i]),
                    "failure": None if labelled else "the expert found no plan at any step",
                    "replans": len(labelled),
                    "planning_time_s": float(planning[i]),
                    **(_episode_arrays(labelled) if labelled else {}),
                }
                active[i] = False
    if active.any():
        raise RuntimeError(f"episodes of seeds {np.asarray(padded)[active]} did not end")
    return [e for e in episodes if e is not None]


def train_with_dagger(
    address: str,
    run_dir: str | Path,
    config: TrainConfig,
    clutter: str | Path,
    single: str | Path,
    device: torch.device,
    progress: bool = True,
    stage=None,
) -> None:
    """The offline recipe with DAgger: the policy (with embedding and sampler) and the single
    policy on expert data; then per round, label the current policy's states and fine-tune on
    the expert data plus every round so far; last, BC alike with rounds of its own: BC on the
    expert data, then per BC round (``dagger.bc_rounds``) label BC's own states and fine-tune
    on the expert data plus BC's rounds so far (never the policy's). ``stage(name, fn)`` times
    each part (the story's timings: "train offline", "dagger" for the policy's and the single
    policy's rounds, "train bc" for all of BC's); resumable throughout."""
    stage = stage or (lambda name, fn: fn())
    run_dir = Path(run_dir)
    d = config.dagger

    def fit(phases, clutter_roots, single_roots=()):
        train_offline(
            run_dir,
            config,
            list(clutter_roots),
            [Path(single), *single_roots],
            device,
            progress,
            phases,
        )

    stage("train offline", lambda: fit(("policy", "single"), [Path(clutter)]))

    def rounds(kind: str, count: int, tag: str) -> None:
        # The roots are made afresh on each call: a stage run again (a server restart) must
        # train on each round once, as an uninterrupted one does.
        done: list[Path] = []
        for r in range(1, count + 1):
            done.append(dagger_round(address, run_dir, config, device, kind, r, progress))
            if kind == "single":
                fit((f"{tag}@r{r}",), [Path(clutter)], done)
            else:
                fit((f"{tag}@r{r}",), [Path(clutter), *done])

    def policy_rounds() -> None:
        rounds("clutter", d.rounds, "policy")
        rounds("single", d.single_rounds, "single")

    def bc() -> None:
        fit(("bc",), [Path(clutter)])  # the expert demonstrations alone
        rounds("bc", d.bc_rounds, "bc")

    stage("dagger", policy_rounds)
    stage("train bc", bc)
