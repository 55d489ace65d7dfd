"""The online stage's demonstration replay: the run's own clutter expert and DAgger episodes as
critic transitions, a second ``Replay`` that ``online.expert_fraction`` of every critic batch
is drawn from (the original's pre-filled expert buffer; docs/training.md, the online stage).

Each stored step becomes one transition: ``z`` is the frozen plan encoder's embedding of the
expert's plan from that step (``resample_plan`` to ``offline.plan_steps`` poses, as the agent
embeds a plan it is given), the next state is the episode's next stored step (the last step is
done), reward and done are the dataset's, the Monte-Carlo return and the success label come
from ``episode_targets`` with the episode's termination. ``switched`` and ``option_mask`` are
False: the option classifier keeps learning from the online episodes alone.

A step without a plan (``plan_length`` 0: the expert's grasp step, or a state it found no plan
from) keeps the latent of the episode's last earlier step that had one, as the agent keeps its
latent until it replans; steps before an episode's first plan are left out. Every episode is
kept, failed DAgger episodes with their zero returns included ("with their returns"), unless
the steps exceed ``online.expert_replay_size``: then whole episodes are taken in a permutation
seeded by the run's seed until the next would not fit. The replay is rebuilt, identically, on
every start of the stage (a resume included): it is not checkpointed."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from hcg.config import TrainConfig
from hcg.data import ExpertDataset
from hcg.models.networks import Networks
from hcg.models.plan_encoder import resample_episode_plans
from hcg.train.replay import Replay, episode_targets

CHUNK = 64  # steps per plan-encoder call while filling (fixed: the same sums on every build)
SEED_OFFSET = 13  # the episode permutation's generator: config.seed + this


def expert_folders(run_dir: str | Path, config: TrainConfig, clutter=None) -> list[Path]:
    """The run's clutter expert dataset (``clutter``, by default ``RUN/data/clutter``, the
    story's) and its clutter DAgger rounds ``RUN/data/dagger_clutter_r1 ..`` up to
    ``dagger.rounds`` (those that exist), in that order. Raises ValueError when the expert
    dataset is not there."""
    run_dir = Path(run_dir)
    expert = Path(clutter) if clutter is not None else run_dir / "data" / "clutter"
    if not (expert / "meta.json").exists():
        raise ValueError(
            f"online.expert_fraction {config.online.expert_fraction}: no expert dataset at "
            f"{expert}; name the clutter expert dataset (`train online --data FOLDER`)"
        )
    rounds = [run_dir / "data" / f"dagger_clutter_r{r}" for r in range(1, config.dagger.rounds + 1)]
    return [expert, *(f for f in rounds if (f / "meta.json").exists())]


def episode_rows(
    nets: Networks, ep: dict, plan_steps: int, gamma: float, device: torch.device
) -> dict[str, np.ndarray] | None:
    """One dataset episode's transitions for the replay (without groups), or None when no step
    of it has a plan."""
    n = ep["points"].shape[0]
    plans, lengths = resample_episode_plans(ep, plan_steps)
    planned = np.flatnonzero(lengths > 0)
    if len(planned) == 0:
        return None
    points = np.asarray(ep["points"], np.float32)
    z = np.empty((n, nets.plan_encoder.config.z_dim), np.float32)
    with torch.no_grad():
        for at in range(0, len(planned), CHUNK):
            rows = planned[at : at + CHUNK]
            z[rows] = (
                nets.plan_encoder(
                    torch.as_tensor(points[rows], device=device),
                    torch.as_tensor(plans[rows], device=device),
                    torch.as_tensor(lengths[rows], device=device),
                )
                .cpu()
                .numpy()
            )
    # Plan-less steps keep the last earlier plan's latent; those before the first are left out.
    source = np.maximum.accumulate(np.where(lengths > 0, np.arange(n), -1))
    keep = source >= 0
    z = z[source[keep]]
    following = np.minimum(np.arange(n) + 1, n - 1)  # the last step's next state: its own
    reward = np.asarray(ep["reward"], np.float32)
    done = np.asarray(ep["done"], bool).copy()
    done[-1] = True
    targets = episode_targets(reward, ep["termination"] == "success", gamma)
    remaining = np.asarray(ep["remaining"], np.int64)
    joints = np.asarray(ep["joints"], np.float32)
    cloud = points.astype(np.float16)  # as the replay stores it (half the memory meanwhile)
    rows = {
        "points": cloud,
        "joints": joints,
        "remaining": remaining,
        "reward": reward,
        "done": done.astype(np.float32),
        "next_points": cloud[following],
        "next_joints": joints[following],
        "next_remaining": remaining[following],
        "switched": np.zeros(n, bool),
        "option_mask": np.zeros(n, bool),
        **targets,
    }
    out = {k: v[keep] for k, v in rows.items()}
    out["z"] = z
    out["step"] = np.flatnonzero(keep)  # for the groups' next rows (not a replay field)
    return out


def chosen_episodes(sizes: list[int], capacity: int, seed: int) -> list[int]:
    """Indices (ascending) of whole episodes of ``sizes`` steps within ``capacity`` steps:
    all when they fit, else taken in a permutation seeded by ``seed`` while each fits."""
    if sum(sizes) <= capacity:
        return list(range(len(sizes)))
    chosen, total = [], 0
    for i in np.random.default_rng(seed).permutation(len(sizes)):
        if total + sizes[i] <= capacity:
            chosen.append(int(i))
            total += sizes[i]
    return sorted(chosen)


def build_expert_replay(
    nets: Networks,
    folders: list[Path],
    config: TrainConfig,
    device: torch.device,
    group_size: int = 0,
    cloud_groups: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Replay:
    """The demonstration replay of the episodes stored in ``folders`` (each folder's in
    scene-seed order, the folders in their order), with each transition's groups when
    ``group_size`` (``cloud_groups`` of its clouds, as the online replay keeps them)."""
    started = time.perf_counter()
    o = config.online
    episodes = []  # (folder's dataset, index in it)
    for folder in folders:
        dataset = ExpertDataset(folder)
        order = sorted(range(len(dataset)), key=lambda i: int(dataset.index[i]["scene_seed"]))
        episodes += [(dataset, i) for i in order]
    sizes = [int(d.index[i]["steps"]) for d, i in episodes]
    chosen = chosen_episodes(sizes, o.expert_replay_size, config.seed + SEED_OFFSET)
    replay = Replay(
        max(1, sum(sizes[i] for i in chosen)),
        config.collect.num_points,
        nets.plan_encoder.config.z_dim,
        group_size,
    )
    added = 0
    for dataset in dict.fromkeys(d for d, _ in episodes):  # the folders, in order
        mine = [j for j in chosen if episodes[j][0] is dataset]
        # Read in the folder's own order (each chunk loaded and checked once), added in
        # scene-seed order (a resumed collection stores its episodes in another order).
        built = {}
        for j in sorted(mine, key=lambda j: episodes[j][1]):
            ep = dataset.episode(episodes[j][1])
            built[j] = episode_rows(nets, ep, config.offline.plan_steps, o.gamma, device)
        for j in mine:
            rows = built.pop(j)
            if rows is None:
                continue
            step = rows.pop("step")
            if group_size:
                groups = cloud_groups(rows["points"])
                # The next state is the next stored step, kept too (only leading steps drop).
                rows["groups"] = groups
                rows["next_groups"] = groups[np.minimum(np.arange(len(step)) + 1, len(step) - 1)]
            replay.add_episode(rows)
            added += 1
    if replay.size == 0:
        raise ValueError(
            f"online.expert_fraction {o.expert_fraction}: no expert step with a plan in "
            f"{[str(f) for f in folders]}"
        )
    print(
        f"online: demonstration replay of {replay.size} steps from {added} episodes of "
        f"{len(folders)} folders in {time.perf_counter() - started:.1f} s",
        file=sys.stderr,
        flush=True,
    )
    return replay
