"""Expert episodes on disk: a folder of NumPy ``.npz`` chunks with a JSON index, appendable and
resumable without duplicates.

Layout of a dataset folder::

    meta.json            format "hcg-expert-v1", hcg and server versions, scene options,
                         rollout settings (perturbation, noise seed), the expert's planner
                         ("planner": {"planner": "iterations", "planning_iterations": N} or
                         "wall_clock" with "time_budget_s"), the seeds asked for, and
                         "chunks": {"chunk_000000.npz": {"bytes", "sha256", "rows", "seeds"}}
                         (absent from datasets written by hcg 0.4.0 and older)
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

A chunk is written to a temporary name, fsynced and renamed when complete; then its size,
SHA-256, step count and seeds go into ``meta["chunks"]["chunk_NNNNNN.npz"]`` (``meta.json``
replaced atomically), then its index lines are appended. An interrupted collection therefore
leaves no partial episode in the index (a torn last index line is ignored and cut off), and
resuming skips exactly the seeds already stored. The reader checks every indexed chunk's size
on open and its digest before using any of its arrays (``hcg.data.integrity``); the writer
checks every digest on open and treats the episodes of a missing, truncated or corrupted chunk
as not stored: collecting them again rewrites that chunk in place, in its old order.
"""

from __future__ import annotations

import io
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from hcg import killpoints
from hcg.client.connection import EPISODE_ARRAYS, OPTIONAL_EPISODE_ARRAYS
from hcg.data.files import atomic_write, complete_lines, drop_torn_line, fsync_dir
from hcg.data.integrity import (
    check_chunks,
    chunk_name,
    chunk_path,
    chunk_record,
    chunks_of,
    corrupt_error,
    load_checked,
)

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
            self.meta = old  # chunks written before checksums have no record: checked by loading
            self.meta.setdefault("chunks", {})
        else:
            self.meta = {**meta, "chunks": {}}
            self._write_meta()
            self.planner = dataset_planner(meta)
        for stale in (self.root / "chunks").glob("*.tmp.npz"):
            stale.unlink()  # an interrupted write; its episodes were never indexed
        drop_torn_line(self.root / "episodes.jsonl")  # a kill mid-append
        self.index = read_index(self.root)
        self.next_chunk = 1 + max((e["chunk"] for e in self.index if e["chunk"] >= 0), default=-1)
        self.chunk_episodes = chunk_episodes
        self.pending: list[dict[str, Any]] = []
        # Missing, truncated or corrupted chunks: their episodes count as not stored, and the
        # episodes collected again are written back into the same chunk, in the same order.
        self.broken = check_chunks(self.root, self.meta, self.index, full=True)
        self.found_broken = list(self.broken)  # what this writer found on open (for reports)
        for p in self.broken:
            print(
                f"{p}: its {len(p.seeds)} episodes (scene seeds {p.seeds}) are collected again",
                file=sys.stderr,
                flush=True,
            )
        entries = chunks_of(self.index)
        self._repair = {p.chunk: [e["scene_seed"] for e in entries[p.chunk]] for p in self.broken}
        self._repair_of = {s: k for k, seeds in self._repair.items() for s in seeds}
        self._repaired: dict[int, dict[int, dict[str, Any]]] = {k: {} for k in self._repair}

    def done_seeds(self) -> set[int]:
        """The seeds whose episodes are stored (not those of a broken chunk)."""
        return {e["scene_seed"] for e in self.index} - set(self._repair_of)

    def broken_chunks(self) -> set[int]:
        """The chunks still broken (those found on open, less those written again since)."""
        return {p.chunk for p in self.broken}

    def add(self, episode: dict[str, Any]) -> None:
        chunk = self._repair_of.get(int(episode["scene_seed"]))
        if chunk is not None:
            got = self._repaired[chunk]
            got[int(episode["scene_seed"])] = episode
            if len(got) == len(self._repair[chunk]):
                self._rewrite(chunk)
            return
        self.pending.append(episode)
        if sum(1 for e in self.pending if e["steps"] > 0) >= self.chunk_episodes:
            self.flush()

    def _write_meta(self) -> None:
        atomic_write(self.root / "meta.json", json.dumps(self.meta, indent=2, sort_keys=True))

    def _write_chunk(self, chunk: int, stored: list[dict[str, Any]]) -> None:
        """Writes chunk ``chunk`` (temporary file, fsync, rename) and records its checksum."""
        arrays = _concatenate(stored)
        path = chunk_path(self.root, chunk)
        tmp = path.with_name(f"chunk_{chunk:06d}.tmp.npz")
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        with open(tmp, "wb") as f:
            killpoints.write("chunk", buffer.getvalue(), f.write)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
        seeds = [int(e["scene_seed"]) for e in stored]
        rows = sum(int(e["steps"]) for e in stored)
        self.meta["chunks"][chunk_name(chunk)] = chunk_record(path, seeds, rows)
        self._write_meta()
        killpoints.written("chunk")

    def _rewrite(self, chunk: int) -> None:
        """The episodes of broken chunk ``chunk``, collected again, written back in its place
        (the index's order), with their index lines rewritten where they stood."""
        got = self._repaired.pop(chunk)
        order = self._repair.pop(chunk)
        for s in order:
            del self._repair_of[s]
        episodes = [got[s] for s in order]
        stored = [e for e in episodes if e["steps"] > 0]
        if stored:
            self._write_chunk(chunk, stored)
        else:  # collected again without steps (a wall-clock planner found no plan this time)
            chunk_path(self.root, chunk).unlink(missing_ok=True)
            self.meta["chunks"].pop(chunk_name(chunk), None)
            self._write_meta()
        entries = {int(e["scene_seed"]): e for e in index_entries(episodes, chunk)}
        self.index = [entries.get(int(e["scene_seed"]), e) for e in self.index]
        atomic_write(
            self.root / "episodes.jsonl", "".join(json.dumps(e) + "\n" for e in self.index)
        )
        self.broken = [p for p in self.broken if p.chunk != chunk]

    def flush(self) -> None:
        if not self.pending:
            return
        stored = [e for e in self.pending if e["steps"] > 0]
        chunk = -1
        if stored:
            chunk = self.next_chunk
            self._write_chunk(chunk, stored)
            self.next_chunk += 1
        lines = [json.dumps(entry) for entry in index_entries(self.pending, chunk)]
        with open(self.root / "episodes.jsonl", "a") as f:
            f.write("".join(line + "\n" for line in lines))
            f.flush()
            os.fsync(f.fileno())
        self.index.extend(json.loads(line) for line in lines)
        self.pending = []


def index_entries(episodes: list[dict[str, Any]], chunk: int) -> list[dict[str, Any]]:
    """The index lines of ``episodes`` written together, those with steps stored in ``chunk``
    back to back in their order."""
    out = []
    start = 0
    for e in episodes:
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
        out.append(entry)
    return out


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
    """Every episode line of ``root/episodes.jsonl`` (a torn last line, a kill mid-append,
    left out); another line that is not an episode is an error naming the file and line."""
    path = Path(root) / "episodes.jsonl"
    entries = []
    for i, line in enumerate(complete_lines(path), 1):
        if line.strip():
            try:
                entries.append(json.loads(line))
            except ValueError as e:
                raise ValueError(
                    f"{path}, line {i}, is not an episode ({e}): {line[:80]!r}"
                ) from None
    return entries


class ExpertDataset:
    """Reads a dataset folder: ``meta``, ``index`` (one dict per episode), ``episode(i)``.
    Opening checks that every indexed chunk is there with its recorded size; a chunk's arrays
    are used only after its digest matched (DatasetCorruptError, naming the file, otherwise)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.meta = json.loads((self.root / "meta.json").read_text())
        if self.meta.get("format") != FORMAT:
            raise ValueError(f"{self.root}: format {self.meta.get('format')!r}, want {FORMAT!r}")
        self.index = [e for e in read_index(self.root) if e["steps"] > 0]
        problems = check_chunks(self.root, self.meta, self.index, full=False)
        if problems:
            raise corrupt_error(self.root, problems)
        self._entries = chunks_of(self.index)
        self._chunk: tuple[int, Any] | None = None

    def __len__(self) -> int:
        return len(self.index)

    def _read(self, chunk: int, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        record = self.meta.get("chunks", {}).get(chunk_name(chunk))
        return load_checked(self.root, chunk, self._entries[chunk], record, names)

    def _load(self, chunk: int):
        if self._chunk is None or self._chunk[0] != chunk:
            # Read every array once: an NpzFile re-reads an array from the zip on each access.
            self._chunk = (chunk, self._read(chunk))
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
                read = self._read(chunk, (name,))
                if name not in read:
                    raise KeyError(f"{self.root}: chunk {chunk} holds no {name!r}")
                arrays = read[name]
            parts.append(arrays[e["start"] : e["start"] + e["steps"]])
        return np.concatenate(parts)
