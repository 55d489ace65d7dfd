"""Expert episodes on disk: a folder of NumPy ``.npz`` chunks with a JSON index, appendable and
resumable without duplicates.

Layout of a dataset folder::

    meta.json            format "hcg-expert-v1", hcg and server versions, scene options,
                         rollout settings (perturbation, noise seed), the expert's planner
                         ("planner": {"planner": "iterations", "planning_iterations": N} or
                         "wall_clock" with "time_budget_s"), the seeds asked for
    episodes.jsonl       one line per finished episode, in the order written:
                         {"scene_seed", "chunk", "start", "steps", "termination", "failure",
                          "replans", "planning_time_s"[, "acting": DAgger's acting mode]}
    chunks/chunk_000000.npz ...

Each chunk holds the steps of its episodes back to back (episode e's steps are rows
``start .. start + steps`` of every array):

    points           float32 (N, P, 4)   observation: x, y, z in the current ee frame, mask
    joints           float32 (N, 9)
    remaining        uint32  (N,)
    expert_action    float32 (N, 6)      the (replanned) expert's action (translation, rotvec)
    expert_goal      float32 (N, 6)      the expert's grasp pose relative to the current hand pose
    expert_grasp     bool    (N,)        the expert grasps on this step
    executed_action  float32 (N, 6)      what was executed (perturbed or not)
    perturbed        bool    (N,)
    ee_from_plan     float32 (N, K, 4, 4) remaining plan poses, current ee frame, identity-padded
    plan_length      uint32  (N,)        valid entries of ee_from_plan
    reward           float32 (N,)
    done             bool    (N,)
    closure_success  bool    (N,)        optional (``collect.probe_grasps``, DAgger's
                                         ``dagger.probe_grasps``): a grasp asked on this step
                                         instead of its action would have succeeded

A chunk is written to a temporary name and renamed when complete; its index lines are appended
after the rename. An interrupted collection therefore leaves no partial episode in the index,
and resuming skips exactly the seeds already indexed.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from hcg.client.connection import EPISODE_ARRAYS, OPTIONAL_EPISODE_ARRAYS

FORMAT = "hcg-expert-v1"
# Rollout keys that choose the expert's planner: recorded under meta["planner"], not "rollout".
PLANNER_KEYS = ("time_budget_s", "planning_iterations")


def rollout_settings(rollout: dict[str, Any] | None) -> dict[str, Any] | None:
    """A dataset's rollout settings without the planner's budget keys (``PLANNER_KEYS``)."""
    if rollout is None:
        return None
    return {k: v for k, v in rollout.items() if k not in PLANNER_KEYS}


def dataset_planner(meta: dict[str, Any]) -> dict[str, Any] | None:
    """The planner a dataset's episodes were planned by: ``meta["planner"]``; for a dataset
    collected before it was recorded (hcg 0.3.0 and older), the wall clock its rollout
    settings name (1 s by default, the only planner then); None for a dataset without
    rollout settings."""
    if "planner" in meta:
        return meta["planner"]
    rollout = meta.get("rollout")
    if rollout is None or "source" in meta:
        return None
    return {"planner": "wall_clock", "time_budget_s": float(rollout.get("time_budget_s", 1.0))}


class ExpertDatasetWriter:
    """Appends episodes to ``root`` in chunks of ``chunk_episodes``. Episodes without steps
    (the expert found no plan) are indexed, not stored."""

    def __init__(self, root: str | Path, meta: dict[str, Any], chunk_episodes: int = 16):
        self.root = Path(root)
        (self.root / "chunks").mkdir(parents=True, exist_ok=True)
        meta_path = self.root / "meta.json"
        if meta_path.exists():
            old = json.loads(meta_path.read_text())
            mine = {**old, "rollout": rollout_settings(old.get("rollout"))}
            theirs = {**meta, "rollout": rollout_settings(meta.get("rollout"))}
            for key in ("format", "options", "rollout"):
                if mine.get(key) != theirs.get(key):
                    raise ValueError(
                        f"{self.root} holds a dataset with other {key} ({mine.get(key)} vs "
                        f"{theirs.get(key)}); use another folder"
                    )
            # Compared by the collector, which knows whether any episode is left to add.
            self.planner = dataset_planner(old)
        else:
            meta_path.write_text(json.dumps(meta, indent=2, sort_keys=True))
            self.planner = dataset_planner(meta)
        for stale in (self.root / "chunks").glob("*.tmp.npz"):
            stale.unlink()  # an interrupted write; its episodes were never indexed
        self.index = read_index(self.root)
        self.next_chunk = 1 + max((e["chunk"] for e in self.index if e["chunk"] >= 0), default=-1)
        self.chunk_episodes = chunk_episodes
        self.pending: list[dict[str, Any]] = []

    def done_seeds(self) -> set[int]:
        return {e["scene_seed"] for e in self.index}

    def add(self, episode: dict[str, Any]) -> None:
        self.pending.append(episode)
        if sum(1 for e in self.pending if e["steps"] > 0) >= self.chunk_episodes:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        stored = [e for e in self.pending if e["steps"] > 0]
        lines = []
        chunk = -1
        if stored:
            chunk = self.next_chunk
            arrays = _concatenate(stored)
            tmp = self.root / "chunks" / f"chunk_{chunk:06d}.tmp.npz"
            np.savez(tmp, **arrays)
            os.replace(tmp, self.root / "chunks" / f"chunk_{chunk:06d}.npz")
            self.next_chunk += 1
        start = 0
        for e in self.pending:
            entry = {
                "scene_seed": int(e["scene_seed"]),
                "chunk": chunk if e["steps"] > 0 else -1,
                "start": start if e["steps"] > 0 else 0,
                "steps": int(e["steps"]),
                "termination": e["termination"],
                "failure": e["failure"],
                "replans": int(e["replans"]),
                "planning_time_s": float(e["planning_time_s"]),
            }
            if "acting" in e:
                entry["acting"] = str(e["acting"])
            if e["steps"] > 0:
                start += int(e["steps"])
            lines.append(json.dumps(entry))
        with open(self.root / "episodes.jsonl", "a") as f:
            f.write("".join(line + "\n" for line in lines))
            f.flush()
            os.fsync(f.fileno())
        self.index.extend(json.loads(line) for line in lines)
        self.pending = []


def _concatenate(episodes: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    k = max(e["ee_from_plan"].shape[1] for e in episodes)
    out = {}
    for name in EPISODE_ARRAYS:
        parts = []
        for e in episodes:
            a = e[name]
            if name == "ee_from_plan" and a.shape[1] < k:
                pad = np.broadcast_to(np.eye(4, dtype=a.dtype), (a.shape[0], k - a.shape[1], 4, 4))
                a = np.concatenate([a, pad], axis=1)
            parts.append(a)
        out[name] = np.concatenate(parts)
    for name in OPTIONAL_EPISODE_ARRAYS:
        # Kept when every episode of the chunk has it (a dataset is collected one way).
        if all(name in e for e in episodes):
            out[name] = np.concatenate([np.asarray(e[name]) for e in episodes])
    return out


def read_index(root: Path) -> list[dict[str, Any]]:
    path = Path(root) / "episodes.jsonl"
    if not path.exists():
        return []
    entries = []
    for line in path.read_text().splitlines():
        if line.strip():
            entries.append(json.loads(line))
    return entries


class ExpertDataset:
    """Reads a dataset folder: ``meta``, ``index`` (one dict per episode), ``episode(i)``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.meta = json.loads((self.root / "meta.json").read_text())
        if self.meta.get("format") != FORMAT:
            raise ValueError(f"{self.root}: format {self.meta.get('format')!r}, want {FORMAT!r}")
        self.index = [e for e in read_index(self.root) if e["steps"] > 0]
        self._chunk: tuple[int, Any] | None = None

    def __len__(self) -> int:
        return len(self.index)

    def _load(self, chunk: int):
        if self._chunk is None or self._chunk[0] != chunk:
            # Read every array once: an NpzFile re-reads an array from the zip on each access.
            with np.load(self.root / "chunks" / f"chunk_{chunk:06d}.npz") as npz:
                self._chunk = (chunk, {name: npz[name] for name in npz.files})
        return self._chunk[1]

    def episode(self, i: int) -> dict[str, np.ndarray]:
        e = self.index[i]
        arrays = self._load(e["chunk"])
        rows = slice(e["start"], e["start"] + e["steps"])
        out = {name: arrays[name][rows] for name in EPISODE_ARRAYS}
        for name in OPTIONAL_EPISODE_ARRAYS:
            if name in arrays:
                out[name] = arrays[name][rows]
        out["scene_seed"] = e["scene_seed"]
        out["termination"] = e["termination"]
        return out

    def episodes(self) -> Iterator[dict[str, np.ndarray]]:
        for i in range(len(self)):
            yield self.episode(i)

    def array(self, name: str) -> np.ndarray:
        """One per-step array of every stored episode back to back, in index order, read
        alone from each chunk (a dataset's plan lengths, say, without loading its points)."""
        known = EPISODE_ARRAYS + OPTIONAL_EPISODE_ARRAYS
        if name not in known:
            raise ValueError(f"unknown array {name!r}; choose from {known}")
        parts, chunk, arrays = [], None, None
        for e in self.index:
            if e["chunk"] != chunk:
                chunk = e["chunk"]
                with np.load(self.root / "chunks" / f"chunk_{chunk:06d}.npz") as npz:
                    if name not in npz.files:
                        raise KeyError(f"{self.root}: chunk {chunk} holds no {name!r}")
                    arrays = npz[name]
            parts.append(arrays[e["start"] : e["start"] + e["steps"]])
        return np.concatenate(parts)
