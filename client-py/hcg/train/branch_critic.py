"""A critic taught by branched continuations: which latent wins from a state (issue 33,
item 3; ``python -m hcg train branch-critic``).

``collect_labels``: HCG plays clutter scenes of the run's own training objects and split, on
seeds no other stage plays (``seeds.BRANCH_LABELS``, laid out as an evaluation set); at each
of ``steps`` every live env's state is saved and restored into one env per candidate, the
prior's mean and ``online.num_latents`` draws at each of ``scales``, each held to its episode's
end (``hcg.agent.branching.branch_scenes``). Each (state, latent) is a label: that
continuation's discounted return, gamma^(T - t - 1) r_T for an episode ending at T with
success r_T. A file per obstacle count and range of scenes (``RUN/data/branch_labels/
k{K}_s{A}-{B}.npz``, numpy), so a killed collection goes on from the counts it finished and a
second call with more scenes adds to them.

``fit_critic``: the critic (Q1 and Q2) regresses those returns; every batch holds whole states
(all their candidates), so it learns how the latents of one state rank, not only the state's
value. The target critic is set to the result. A tenth of the label scenes (every tenth seed)
is held out: the log gives, on the training and the held-out scenes, the ranking AUC in the
mixed states (where some of a state's draws succeed and some fail): per state, the chance
that min(Q1, Q2) ranks a succeeding draw above a failing one, averaged over those states.

What it bought is measured by the latent ceiling's critic share and AUC on the validation set
and by evaluating HCG with it (docs/reports/diagnostics.md#branch-labels)."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hcg import seeds as seed_map
from hcg.agent.branching import branch_points, branch_scenes
from hcg.config import TrainConfig
from hcg.models.networks import Networks, load_networks, save_networks
from hcg.models.observation import Observation
from hcg.progress import progress_bar
from hcg.train.runlog import RunLog

LABEL_FILE = "k{k}_s{first}-{end}.npz"  # obstacle count k, scenes first..end-1
HELD_OUT_EVERY = 10  # scene i with i % 10 == 9 is held out


def label_seeds(obstacles: int, scenes: int) -> list[int]:
    """The label scenes with ``obstacles`` obstacles: ``BRANCH_LABELS`` laid out as run 0 of
    an evaluation set."""
    if not 0 < scenes <= seed_map.EVAL_COUNT_STRIDE:
        raise ValueError(f"1..{seed_map.EVAL_COUNT_STRIDE} scenes per count, not {scenes}")
    return [seed_map.eval_scene(seed_map.BRANCH_LABELS, 0, obstacles, i) for i in range(scenes)]


def collect_labels(
    address: str,
    config: TrainConfig,
    nets: Networks,
    out: Path,
    scenes_per_count: int,
    steps: Sequence[int],
    scales: Sequence[float],
    scenes_at_once: int = 2,
    on_state: Callable[[dict], None] | None = None,
) -> dict[str, np.ndarray]:
    """The labels of the first ``scenes_per_count`` label scenes of every obstacle count of
    ``eval.obstacle_counts``, read from ``out`` where an earlier call wrote them with the same
    settings, the rest collected into it (a file per count and range of scenes, so that a
    larger ``scenes_per_count`` adds scenes to the ones there)."""
    if config.dagger.rounds >= 30:
        raise ValueError("branch labels' seeds meet DAgger round 30's: use fewer rounds")
    out.mkdir(parents=True, exist_ok=True)
    settings = {
        "steps": [int(s) for s in steps],
        "scales": [float(s) for s in scales],
        "num_latents": int(config.online.num_latents),
        "split": config.collect.split,
        "object_set": config.collect.object_set,
    }
    meta = out / "settings.json"
    if meta.exists() and json.loads(meta.read_text()) != settings:
        raise ValueError(f"{out} holds labels of other settings ({meta}): name another folder")
    meta.write_text(json.dumps(settings, indent=1) + "\n")
    parts = []
    for k in config.eval.obstacle_counts:
        have = label_files(out, k)
        done = max((end for _, end, _ in have), default=0)
        if done < scenes_per_count:
            options = config.scene_options((k, k))
            states = branch_scenes(
                address,
                config,
                nets,
                [(k, label_seeds(k, scenes_per_count)[done:], options)],
                steps,
                scales,
                scenes_at_once=scenes_at_once,
                on_state=on_state,
                pool_seed=config.seed,
                keep_inputs=True,
            )
            path = out / LABEL_FILE.format(k=k, first=done, end=scenes_per_count)
            save_labels(label_arrays(states, scales, config.online.gamma), path)
            have = label_files(out, k)
        wanted = set(label_seeds(k, scenes_per_count))
        for _, _, path in have:
            with np.load(path) as part:
                keep = np.isin(part["seed"], list(wanted))
                parts.append({key: part[key][keep] for key in part.files})
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def label_files(out: Path, k: int) -> list[tuple[int, int, Path]]:
    """The label files of obstacle count ``k`` in ``out``: (first scene, end, path), in order;
    a ValueError where they do not cover scenes 0.. without a gap."""
    found = []
    for path in out.glob(f"k{k}_s*.npz"):
        first, _, end = path.stem.split("_s", 1)[1].partition("-")
        found.append((int(first), int(end), path))
    found.sort()
    covered = 0
    for first, end, path in found:
        if first != covered:
            raise ValueError(f"{path}: label scenes {covered}..{first - 1} are missing")
        covered = end
    return found


def label_arrays(states: list[dict], scales: Sequence[float], gamma: float) -> dict:
    """The branched states' records as arrays: each state's observation (``points`` float16,
    ``joints``, ``remaining``), its candidates' ``z`` (S, C, z), ``success`` and ``ret`` (the
    discounted return) per candidate, and ``seed``, ``step``, ``obstacles`` per state.
    Candidate 0 is the prior's mean, then ``num_latents`` draws per scale."""
    success, ended = [], []
    for s in states:
        draws = [s["scales"][f"{scale:g}"] for scale in scales]
        success.append([s["prior_mean"]["success"]] + [ok for d in draws for ok in d["success"]])
        ended.append([s["prior_mean"]["steps"]] + [n for d in draws for n in d["steps"]])
    t = np.array([s["step"] for s in states])
    ret = np.array(success, np.float32) * gamma ** np.maximum(np.array(ended) - t[:, None] - 1, 0)
    return {
        "points": np.stack([s["inputs"]["points"] for s in states]).astype(np.float16),
        "joints": np.stack([s["inputs"]["joints"] for s in states]).astype(np.float32),
        "remaining": np.stack([s["inputs"]["remaining"] for s in states]).astype(np.int64),
        "z": np.stack([s["inputs"]["z"] for s in states]).astype(np.float32),
        "success": np.array(success, bool),
        "ret": ret.astype(np.float32),
        "seed": np.array([s["seed"] for s in states]),
        "step": t,
        "obstacles": np.array([s["obstacles"] for s in states]),
    }


def save_labels(arrays: dict, path: Path) -> None:
    """``arrays`` as a numpy ``.npz`` at ``path``, whole or not at all."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def held_out(labels: dict) -> np.ndarray:
    """The states of held-out label scenes (every tenth scene of each count)."""
    index = (labels["seed"] - seed_map.BRANCH_LABELS) % seed_map.EVAL_COUNT_STRIDE
    return index % HELD_OUT_EVERY == HELD_OUT_EVERY - 1


def fit_critic(
    nets: Networks,
    labels: dict,
    config: TrainConfig,
    updates: int,
    states_per_batch: int = 8,
    lr: float | None = None,
    seed: int = 0,
    log: Callable[[dict], None] | None = None,
    log_every: int = 200,
) -> dict:
    """The critic fitted to ``labels`` (``updates`` Adam steps on batches of
    ``states_per_batch`` whole states from the training part); the target critic set to it.
    Returns the last log record (loss, AUC on training and held-out scenes)."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    train = np.flatnonzero(~held_out(labels))
    if len(train) == 0:
        raise ValueError("no training label states: collect more scenes per count")
    critic = nets.critic
    nets.requires_grad_(False)
    critic.requires_grad_(True)
    opt = torch.optim.Adam(critic.parameters(), lr=lr or config.online.critic_lr)
    record = {"phase": "branch_critic", "step": 0, **ranking(nets, labels)}
    if log is not None:
        log(record)
    for step in range(1, updates + 1):
        rows = rng.choice(train, size=min(states_per_batch, len(train)), replace=False)
        seen, z, y = batch_of(nets, labels, rows)
        q1, q2 = critic(seen, z)
        loss = (F.mse_loss(q1, y) + F.mse_loss(q2, y)) / 2
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(critic.parameters(), 10.0)
        opt.step()
        if step % log_every == 0 or step == updates:
            record = {"phase": "branch_critic", "step": step, "loss": loss.item()}
            record.update(ranking(nets, labels))
            if log is not None:
                log(record)
    critic.requires_grad_(False)
    nets.critic_target.load_state_dict(critic.state_dict())
    return record


def batch_of(nets: Networks, labels: dict, rows: np.ndarray):
    points = torch.as_tensor(labels["points"][rows], dtype=torch.float32)
    seen = Observation(
        points,
        torch.as_tensor(labels["joints"][rows]),
        torch.as_tensor(labels["remaining"][rows]),
    )
    seen = seen.with_groups(nets.critic.encoder.groups(points))
    return seen, torch.as_tensor(labels["z"][rows]), torch.as_tensor(labels["ret"][rows])


def ranking(nets: Networks, labels: dict, chunk: int = 16) -> dict:
    """The critic's ranking AUC over the draws of the mixed states (the prior's mean left out),
    on the training and the held-out label scenes."""
    with torch.no_grad():
        q = []
        for at in range(0, len(labels["seed"]), chunk):
            seen, z, _ = batch_of(nets, labels, np.arange(at, min(at + chunk, len(labels["seed"]))))
            q1, q2 = nets.critic(seen, z)
            q.append(torch.minimum(q1, q2).numpy())
    q = np.concatenate(q)[:, 1:]
    wins = labels["success"][:, 1:]
    out = {}
    for name, part in (("train", ~held_out(labels)), ("held_out", held_out(labels))):
        out[f"auc_{name}"] = mixed_auc(q[part], wins[part])
    return out


def mixed_auc(q: np.ndarray, wins: np.ndarray) -> float | None:
    """The mean, over the states where the draws disagree, of the chance that a succeeding
    draw's value is above a failing one's (ties count half)."""
    per_state = []
    for qs, ws in zip(q, wins, strict=True):
        good, bad = qs[ws], qs[~ws]
        if len(good) and len(bad):
            diff = good[:, None] - bad[None, :]
            per_state.append(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)
    return float(np.mean(per_state)) if per_state else None


def train_branch_critic(
    address: str,
    run: str | Path,
    config: TrainConfig,
    scenes_per_count: int = 24,
    updates: int = 2000,
    steps: Sequence[int] | None = None,
    scales: Sequence[float] | None = None,
    scenes_at_once: int = 2,
    progress: bool = True,
) -> dict:
    """The whole command on run folder ``run`` (its critic trained online): labels into
    ``RUN/data/branch_labels``, then the critic fitted and saved in ``models.pt`` (phase
    ``branch_critic``). The networks before it are kept in
    ``RUN/checkpoints/before_branch_critic.pt`` and every call starts from them, so a second
    call fits the same critic again instead of fitting it twice."""
    steps, scales = branch_points(config, steps, scales)
    if updates < 1:
        raise ValueError(f"updates must be >= 1, got {updates}")
    label_seeds(0, scenes_per_count)  # raises for a count the seed layout cannot hold
    run = Path(run)
    before = run / "checkpoints" / "before_branch_critic.pt"
    source = before if before.exists() else run / "models.pt"
    nets, trained = load_networks(config.model_config(), source, torch.device("cpu"))
    if not trained.get("critic"):
        raise ValueError(f"{run}: the critic is not trained yet (train online first)")
    if not before.exists():
        before.parent.mkdir(parents=True, exist_ok=True)
        save_networks(nets, before, trained)
    bar = progress_bar(progress, desc="branch labels", unit="state")
    try:
        nets.eval()
        labels = collect_labels(
            address,
            config,
            nets,
            run / "data" / "branch_labels",
            scenes_per_count,
            steps,
            scales,
            scenes_at_once,
            on_state=lambda _: bar.update(1),
        )
    finally:
        bar.close()
    runlog = RunLog(run)
    runlog.truncate("branch_critic", -1)
    try:
        last = fit_critic(
            nets,
            labels,
            config,
            updates,
            seed=config.seed,
            log=lambda r: runlog.log(
                r["phase"], r["step"], **{k: v for k, v in r.items() if k not in ("phase", "step")}
            ),
        )
    finally:
        runlog.close()
    save_networks(nets, run / "models.pt", dict(trained, branch_critic=True))
    return {"states": int(len(labels["seed"])), "held_out": int(held_out(labels).sum()), **last}
