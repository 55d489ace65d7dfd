"""``python -m hcg verify``'s work: a dataset folder's chunks checked whole against the sizes
and digests its ``meta.json`` recorded (``hcg.data.integrity``), with the episodes each broken
chunk holds; a run folder's datasets found below it."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from hcg.data.dataset import read_index
from hcg.data.integrity import ChunkProblem, check_chunks, chunk_name, chunks_of


@dataclass
class Verdict:
    """``verify_dataset``'s findings for one dataset folder."""

    root: Path
    chunks: int  # chunk files the index names
    checksummed: int  # of those, with a recorded size and digest
    episodes: int  # stored episodes (with steps)
    steps: int
    problems: list[ChunkProblem]

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_dataset(root: str | Path) -> Verdict:
    """Every chunk the index of the dataset at ``root`` names, checked fully (digests; chunks
    without a recorded digest by loading them)."""
    root = Path(root)
    meta_path = root / "meta.json"
    if not meta_path.is_file():
        raise ValueError(f"{root} is not a dataset folder (no meta.json)")
    meta = json.loads(meta_path.read_text())
    index = read_index(root)
    entries = chunks_of(index)
    records = meta.get("chunks", {})
    stored = [e for e in index if e["chunk"] >= 0 and e["steps"] > 0]
    return Verdict(
        root=root,
        chunks=len(entries),
        checksummed=sum(1 for k in entries if chunk_name(k) in records),
        episodes=len(stored),
        steps=sum(int(e["steps"]) for e in stored),
        problems=check_chunks(root, meta, index, full=True),
    )


def find_datasets(path: str | Path) -> list[Path]:
    """``path`` if it is a dataset folder (holds meta.json), else every dataset folder below it
    (a story's run folder: data/clutter, data/single, data/dagger_*), sorted."""
    path = Path(path)
    if (path / "meta.json").is_file():
        return [path]
    return sorted(p.parent for p in path.rglob("meta.json") if (p.parent / "chunks").is_dir())
