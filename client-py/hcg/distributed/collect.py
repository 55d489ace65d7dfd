"""Expert collection across a Ray cluster: ``python -m hcg collect --ray ADDRESS ...``.

The driver splits the seeds still missing from the dataset into chunks of ``seeds_per_call``,
keeps ``inflight`` chunks on every rollout actor (one per ``hcg_slot``), and writes each
returned chunk's episodes with the same ``ExpertDatasetWriter`` as a local ``collect``: the same
folder format, resumable with the same command, a folder with other settings refused. An
expert episode depends only on its scene seed and the noise seed (not on which server or batch
ran it), so the dataset holds the same episodes as a local collection of the same seeds, in
another order. A chunk lost with its node is run again elsewhere; a seed is written once."""

from __future__ import annotations

from pathlib import Path

import ray

from hcg.client import Client
from hcg.client.connection import default_planner
from hcg.data.collect import ending, open_dataset, server_versions
from hcg.data.dataset import ExpertDatasetWriter
from hcg.distributed.cluster import (
    RunStats,
    ServerActor,
    actor_class,
    cluster_slots,
    connect,
    run_on_actors,
)
from hcg.progress import progress_bar


class RolloutActor(ServerActor):
    """Runs the expert on its node's server and returns whole episodes (numpy arrays)."""

    def info(self) -> tuple[dict, dict]:
        """The server's versions and its expert's default planner."""
        with Client(self.serving()) as client:
            info = client.info()
            return server_versions(info), default_planner(info)

    def rollout(self, seeds: list[int], envs: int, rollout: dict, options: dict) -> list[dict]:
        # A channel per call: a pool of a call the driver gave up on closes with its connection.
        with Client(self.serving()) as client:
            return list(client.rollout(seeds, num_envs=envs, **rollout, **options))


def collect_on_ray(
    ray_address: str,
    out: str | Path,
    *,
    scenes: int,
    seed: int,
    options: dict,
    rollout: dict,
    envs: int = 4,
    chunk: int = 16,
    seeds_per_call: int = 8,
    actors: int | None = None,
    inflight: int = 2,
    progress: bool = True,
    desc: str = "collect",
    wait_s: float = 120.0,
) -> ExpertDatasetWriter:
    """``hcg.data.collect.collect`` on the cluster at ``ray_address``: seeds ``seed .. seed +
    scenes - 1`` into ``out``, skipping those already there. ``actors`` defaults to the
    cluster's ``hcg_slot`` count. Returns the writer (``index``, ``this_run``, ``stats``)."""
    connect(ray_address)
    n_actors = actors or cluster_slots()
    if n_actors < 1:
        raise ValueError(f"the cluster at {ray_address} offers no hcg_slot: start nodes first")
    Actor = actor_class(RolloutActor, max_concurrency=inflight)
    probe = Actor.remote()
    try:
        versions, server_planner = ray.get(probe.info.remote(), timeout=wait_s)
    except ray.exceptions.GetTimeoutError:
        raise ValueError(f"no rollout actor started in {wait_s:g} s on {ray_address}") from None
    finally:
        ray.kill(probe, no_restart=True)
    writer, todo = open_dataset(
        out, versions, options, rollout, seed, scenes, chunk, server_planner
    )
    wanted = range(seed, seed + scenes)
    recorded = writer.done_seeds()
    calls = [tuple(todo[i : i + seeds_per_call]) for i in range(0, len(todo), seeds_per_call)]
    bar = progress_bar(
        progress, total=len(wanted), initial=len(wanted) - len(todo), unit="episode", desc=desc
    )
    ends: dict[str, int] = {}

    def on_result(seeds: tuple[int, ...], episodes: list[dict]) -> None:
        got = sorted(int(ep["scene_seed"]) for ep in episodes)
        if got != sorted(seeds):
            raise RuntimeError(f"asked for seeds {sorted(seeds)}, the actor returned {got}")
        for ep in episodes:
            if int(ep["scene_seed"]) in recorded:
                continue  # never twice, whatever came back
            writer.add(ep)
            recorded.add(int(ep["scene_seed"]))
            key = ending(ep)
            ends[key] = ends.get(key, 0) + 1
            bar.update(1)
        bar.set_postfix(ends)

    stats = RunStats()
    try:
        if calls:
            stats = run_on_actors(
                Actor.remote,
                calls,
                lambda actor, seeds: actor.rollout.remote(list(seeds), envs, rollout, options),
                on_result,
                actors=n_actors,
                inflight=inflight,
                wait_s=wait_s,
                on_event=(lambda text: bar.write(f"[ray] {text}")) if progress else None,
            )
    finally:
        writer.flush()
        bar.close()
    writer.this_run = ends
    writer.stats = stats
    return writer
