"""Collecting expert episodes from a server into a dataset folder (resumable): the work behind
``python -m hcg collect`` and the collection step of ``python -m hcg story``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import hcg
from hcg.client import Client
from hcg.client.connection import default_planner, planner_of
from hcg.data.dataset import FORMAT, PLANNER_KEYS, ExpertDatasetWriter, rollout_settings
from hcg.progress import progress_bar


def server_versions(info) -> dict[str, Any]:
    """What a dataset records of the server that made it (from ``Client.info()``): versions,
    and the control period where the server reports one (the LeRobot export's fps)."""
    out: dict[str, Any] = {
        "server_version": info.server_version,
        "api_version": info.api_version,
        "mujoco_version": info.mujoco_version,
    }
    period_s = getattr(info, "control_period_s", 0.0)  # absent from servers before 0.4
    if period_s > 0:
        out["control_period_s"] = float(period_s)
    return out


def open_dataset(
    out,
    versions: dict,
    options: dict,
    rollout: dict,
    seed: int,
    scenes: int,
    chunk: int,
    server_planner: dict,
) -> tuple[ExpertDatasetWriter, list[int]]:
    """The dataset at ``out`` for seeds ``seed .. seed + scenes - 1``, made or resumed (the
    writer refuses a folder made with other settings), and the seeds it still lacks.
    ``rollout``'s budget keys (``PLANNER_KEYS``) with the server's default planner
    (``server_planner``, ``default_planner``) make the dataset's recorded ``planner``; a folder
    planned by another planner is refused while it lacks seeds (a complete one has nothing to
    mix in)."""
    planner = planner_of({k: rollout.get(k) for k in PLANNER_KEYS}, server_planner)
    meta = {
        "format": FORMAT,
        "hcg_version": hcg.__version__,
        **versions,
        "options": options,
        "rollout": rollout_settings(rollout),
        "planner": planner,
        "requested_seeds": {"first": seed, "count": scenes},
    }
    writer = ExpertDatasetWriter(out, meta, chunk_episodes=chunk)
    done = writer.done_seeds()
    todo = [s for s in range(seed, seed + scenes) if s not in done]
    if todo and writer.planner != planner:
        raise ValueError(
            f"{writer.root} holds episodes planned by {writer.planner}, this collection plans "
            f"by {planner}; use another folder, or the folder's budget (--budget SECONDS for a "
            "wall clock, --planning-iterations N for a count)"
        )
    return writer, todo


def ending(episode: dict) -> str:
    """How a rollout episode ended, for progress counts: its termination, or "no plan"."""
    return episode["termination"] if not episode["failure"] else "no plan"


def collect(
    address: str,
    out: str | Path,
    *,
    scenes: int,
    seed: int,
    options: dict,
    rollout: dict,
    envs: int = 4,
    chunk: int = 16,
    timeout_s: float = 5.0,
    progress: bool = True,
    desc: str = "collect",
) -> ExpertDatasetWriter:
    """Expert episodes for seeds ``seed .. seed + scenes - 1`` into ``out``, skipping the seeds
    already there. ``options`` are pool options, ``rollout`` the Rollout settings
    (perturb_probability, noise_seed; the expert's budget: time_budget_s, planning_iterations,
    neither for the server's iteration-bounded default). Returns the writer (its ``index``)."""
    with Client(address, timeout_s=timeout_s) as client:
        info = client.info()
        writer, todo = open_dataset(
            out,
            server_versions(info),
            options,
            rollout,
            seed,
            scenes,
            chunk,
            default_planner(info),
        )
        wanted = range(seed, seed + scenes)
        bar = progress_bar(
            progress, total=len(wanted), initial=len(wanted) - len(todo), unit="episode", desc=desc
        )
        ends: dict[str, int] = {}
        try:
            if todo:
                for ep in client.rollout(todo, num_envs=envs, **rollout, **options):
                    writer.add(ep)
                    key = ending(ep)
                    ends[key] = ends.get(key, 0) + 1
                    bar.update(1)
                    bar.set_postfix(ends)
        finally:
            writer.flush()
            bar.close()
    writer.this_run = ends
    return writer
