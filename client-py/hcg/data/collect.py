"""Collecting expert episodes from a server into a dataset folder (resumable): the work behind
``python -m hcg collect`` and the collection step of ``python -m hcg story``."""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

import hcg
from hcg.client import Client
from hcg.data.dataset import FORMAT, ExpertDatasetWriter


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
    (perturb_probability, noise_seed, time_budget_s). Returns the writer (its ``index``)."""
    with Client(address, timeout_s=timeout_s) as client:
        info = client.info()
        meta = {
            "format": FORMAT,
            "hcg_version": hcg.__version__,
            "server_version": info.server_version,
            "api_version": info.api_version,
            "mujoco_version": info.mujoco_version,
            "options": options,
            "rollout": rollout,
            "requested_seeds": {"first": seed, "count": scenes},
        }
        writer = ExpertDatasetWriter(out, meta, chunk_episodes=chunk)
        wanted = range(seed, seed + scenes)
        done = writer.done_seeds()
        todo = [s for s in wanted if s not in done]
        bar = tqdm(
            total=len(wanted),
            initial=len(wanted) - len(todo),
            unit="episode",
            desc=desc,
            disable=not progress,
        )
        ends: dict[str, int] = {}
        try:
            if todo:
                for ep in client.rollout(todo, num_envs=envs, **rollout, **options):
                    writer.add(ep)
                    key = ep["termination"] if not ep["failure"] else "no plan"
                    ends[key] = ends.get(key, 0) + 1
                    bar.update(1)
                    bar.set_postfix(ends)
        finally:
            writer.flush()
            bar.close()
    writer.this_run = ends
    return writer
