"""A dataset's chunks checked against what its ``meta.json`` recorded when each was written:
``meta["chunks"][NAME] = {"bytes", "sha256", "rows", "seeds"}`` (size, digest, the number of
steps and the scene seeds of its episodes in order). ``check_chunks`` finds missing,
truncated and corrupted chunks and chunks the index disagrees with; cheaply (sizes only) or
fully (digests). Chunks written before checksums were recorded (hcg 0.4.0 and older) are
checked for presence and, fully, by loading them. Used by the reader, the writer (which redoes
the broken chunks' episodes) and ``python -m hcg verify``."""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hcg.data.files import sha256_file


class DatasetCorruptError(ValueError):
    """A chunk of a dataset is missing, truncated, corrupted or disagrees with the index; the
    message names the file."""


@dataclass
class ChunkProblem:
    """What is wrong with one chunk file and the episodes (scene seeds) it holds."""

    chunk: int
    path: Path
    kind: str  # "missing", "truncated", "wrong size", "corrupted", "unreadable", "index disagrees"
    detail: str
    seeds: list[int] = field(default_factory=list)

    def __str__(self) -> str:
        return f"{self.path}: {self.kind} ({self.detail})"


def chunk_name(chunk: int) -> str:
    return f"chunk_{chunk:06d}.npz"


def chunk_path(root: Path, chunk: int) -> Path:
    return Path(root) / "chunks" / chunk_name(chunk)


def chunk_record(path: Path, seeds: list[int], rows: int) -> dict[str, Any]:
    """What ``meta["chunks"]`` records of a chunk file just written."""
    return {
        "bytes": path.stat().st_size,
        "sha256": sha256_file(path),
        "rows": int(rows),
        "seeds": [int(s) for s in seeds],
    }


def chunks_of(index: list[dict[str, Any]]) -> dict[int, list[dict[str, Any]]]:
    """Chunk -> its index entries in order (entries without stored steps left out)."""
    out: dict[int, list[dict[str, Any]]] = {}
    for e in index:
        if e["chunk"] >= 0 and e["steps"] > 0:
            out.setdefault(e["chunk"], []).append(e)
    return out


def check_chunk(
    root: Path, chunk: int, entries: list[dict[str, Any]], record: dict | None, full: bool
) -> ChunkProblem | None:
    """The problem with one chunk of the index (``entries``, in order), or None. ``record``
    is its ``meta["chunks"]`` entry (None for a chunk written without one)."""
    path = chunk_path(root, chunk)
    seeds = [int(e["scene_seed"]) for e in entries]
    rows = sum(int(e["steps"]) for e in entries)

    def problem(kind: str, detail: str) -> ChunkProblem:
        return ChunkProblem(chunk, path, kind, detail, seeds)

    if not path.is_file():
        return problem("missing", f"holds {len(seeds)} indexed episodes")
    size = path.stat().st_size
    if record is not None:
        if record["seeds"] != seeds or record["rows"] != rows:
            return problem(
                "index disagrees",
                f"written with seeds {record['seeds']} ({record['rows']} steps), indexed "
                f"with {seeds} ({rows} steps)",
            )
        if size < record["bytes"]:
            return problem("truncated", f"{size} of {record['bytes']} bytes")
        if size != record["bytes"]:
            return problem("wrong size", f"{size} bytes, written with {record['bytes']}")
        if full:
            digest = sha256_file(path)
            if digest != record["sha256"]:
                return problem(
                    "corrupted", f"sha256 {digest[:16]}..., written as {record['sha256'][:16]}..."
                )
        return None
    if full:
        try:
            with np.load(path) as npz:
                lengths = {len(npz[name]) for name in npz.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
            return problem("unreadable", f"{type(e).__name__}: {e}")
        if lengths != {rows}:
            return problem("index disagrees", f"arrays of {sorted(lengths)} rows, indexed {rows}")
    return None


def check_chunks(
    root: Path, meta: dict[str, Any], index: list[dict[str, Any]], full: bool
) -> list[ChunkProblem]:
    """The problems of every chunk the index names, in chunk order."""
    records = meta.get("chunks", {})
    problems = []
    for chunk, entries in sorted(chunks_of(index).items()):
        p = check_chunk(root, chunk, entries, records.get(chunk_name(chunk)), full)
        if p is not None:
            problems.append(p)
    return problems


def load_checked(
    root: Path,
    chunk: int,
    entries: list[dict[str, Any]],
    record: dict | None,
    names: tuple[str, ...] | None = None,
) -> dict[str, np.ndarray]:
    """The arrays ``names`` (all by default; of those, the ones it holds) of one chunk, read
    only after the whole file was checked against its ``record`` (size, digest, the index's
    ``entries``) or, without one, read whole; raises DatasetCorruptError naming the file
    instead of returning part of it."""
    p = check_chunk(root, chunk, entries, record, full=record is not None)
    if p is not None:
        raise corrupt_error(root, [p])
    path = chunk_path(root, chunk)
    try:
        with np.load(path) as npz:
            # An optional array a chunk lacks is left out (the caller says so if it needs it).
            arrays = {name: npz[name] for name in (names or npz.files) if name in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        p = ChunkProblem(chunk, path, "unreadable", f"{type(e).__name__}: {e}")
        raise corrupt_error(root, [p]) from None
    rows = sum(int(e["steps"]) for e in entries)
    lengths = {len(a) for a in arrays.values()}
    if arrays and lengths != {rows}:
        p = ChunkProblem(chunk, path, "index disagrees", f"{sorted(lengths)} rows, indexed {rows}")
        raise corrupt_error(root, [p])
    return arrays


def corrupt_error(root: Path, problems: list[ChunkProblem]) -> DatasetCorruptError:
    listed = "; ".join(str(p) for p in problems)
    return DatasetCorruptError(
        f"dataset {root} is damaged: {listed}. `python -m hcg verify {root}` lists what is "
        "broken; collecting again into this folder (the same `python -m hcg collect` or story) "
        "redoes exactly those episodes"
    )
