"""Episodes per second of reading an expert dataset, by reader.

It writes a synthetic dataset with the collector's own writer (``ExpertDatasetWriter``: the
arrays, dtypes and chunking of ``python -m hcg collect``, random values; no server), exports it
to HDF5 (``python -m hcg export``'s robomimic layout), and reads every episode back:

  before   the folder reader as first written (a0b76c8): the chunk's ``NpzFile`` kept open
           and indexed per episode, so numpy re-reads every array of the chunk from the zip
           for each episode it returns
  after    ``hcg.data.ExpertDataset``: each chunk's arrays read once, episodes sliced out
  hdf5     h5py on the exported file, every array of each ``data/demo_N`` read

and prints a Markdown table (medians over repeats; files in the page cache after the first
pass, so this measures decoding, not the disk).

    .venv/bin/python benchmarks/dataset_read.py --episodes 900 --points 512 --repeats 3
"""

from __future__ import annotations

import argparse
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from hcg.client.connection import EPISODE_ARRAYS
from hcg.data.dataset import FORMAT, ExpertDataset, ExpertDatasetWriter, read_index
from hcg.data.export import export_hdf5


def synthetic_episode(rng: np.random.Generator, seed: int, points: int, plan: int) -> dict:
    n = int(rng.integers(10, 21))  # the expert's episodes take about 15 steps
    done = np.zeros(n, bool)
    done[-1] = True
    return {
        "scene_seed": seed,
        "steps": n,
        "termination": "success",
        "failure": "",
        "replans": 1,
        "planning_time_s": 0.1,
        "points": rng.standard_normal((n, points, 4), np.float32),
        "joints": rng.standard_normal((n, 9), np.float32),
        "remaining": np.arange(50, 50 - n, -1, dtype=np.uint32),
        "expert_action": rng.standard_normal((n, 6), np.float32),
        "expert_goal": rng.standard_normal((n, 6), np.float32),
        "expert_grasp": done.copy(),
        "executed_action": rng.standard_normal((n, 6), np.float32),
        "perturbed": rng.random(n) < 0.2,
        "ee_from_plan": rng.standard_normal((n, plan, 4, 4), np.float32),
        "plan_length": rng.integers(0, plan, n).astype(np.uint32),
        "reward": done.astype(np.float32),
        "done": done,
    }


def write_dataset(root: Path, episodes: int, points: int, plan: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    meta = {"format": FORMAT, "options": {"num_points": points}, "rollout": {}}
    writer = ExpertDatasetWriter(root, meta, chunk_episodes=16)
    for s in range(episodes):
        writer.add(synthetic_episode(rng, s, points, plan))
    writer.flush()


class FirstReader:
    """The reader of a0b76c8, kept here to measure against: the NpzFile stays open and each
    ``arrays[name]`` reads that whole array from the zip again."""

    def __init__(self, root: Path):
        self.root = root
        self.index = [e for e in read_index(root) if e["steps"] > 0]
        self._chunk = None

    def episode(self, i: int) -> dict:
        e = self.index[i]
        if self._chunk is None or self._chunk[0] != e["chunk"]:
            self._chunk = (
                e["chunk"],
                np.load(self.root / "chunks" / f"chunk_{e['chunk']:06d}.npz"),
            )
        arrays = self._chunk[1]
        rows = slice(e["start"], e["start"] + e["steps"])
        return {name: arrays[name][rows] for name in EPISODE_ARRAYS}

    def episodes(self):
        for i in range(len(self.index)):
            yield self.episode(i)


def read_hdf5(path: Path):
    import h5py

    with h5py.File(path, "r") as f:
        data = f["data"]
        for i in range(len(data)):
            demo = data[f"demo_{i}"]
            out = {k: demo["obs"][k][()] for k in demo["obs"]}
            out.update({k: demo[k][()] for k in demo if k != "obs"})
            yield out


def timed(episodes) -> tuple[float, int, int]:
    """(seconds, episodes, bytes) of consuming an iterator of episode dicts."""
    started = time.perf_counter()
    count = nbytes = 0
    for ep in episodes:
        count += 1
        nbytes += sum(a.nbytes for a in ep.values() if isinstance(a, np.ndarray))
    return time.perf_counter() - started, count, nbytes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=900)
    p.add_argument("--points", type=int, default=512, help="points per cloud (collect: 4096)")
    p.add_argument("--plan", type=int, default=16, help="plan poses per step")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep", help="folder to write the dataset to (default: a temporary one)")
    args = p.parse_args()

    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="hcg-read-"))
    root, h5 = base / "dataset", base / "dataset.hdf5"
    try:
        started = time.perf_counter()
        write_dataset(root, args.episodes, args.points, args.plan, args.seed)
        write_s = time.perf_counter() - started
        started = time.perf_counter()
        export_hdf5(root, h5)
        export_s = time.perf_counter() - started
        folder_mb = sum(f.stat().st_size for f in (root / "chunks").glob("*.npz")) / 1e6
        readers = {
            "before (NpzFile indexed per episode)": lambda: FirstReader(root).episodes(),
            "after (ExpertDataset: each chunk once)": lambda: ExpertDataset(root).episodes(),
            "hdf5 (h5py, robomimic layout)": lambda: read_hdf5(h5),
        }
        rows = []
        for name, make in readers.items():
            runs = [timed(make()) for _ in range(args.repeats)]
            seconds = float(np.median([r[0] for r in runs]))
            count, nbytes = runs[0][1], runs[0][2]
            assert count == args.episodes, (name, count)
            rows.append((name, count / seconds, nbytes / seconds / 1e6, seconds))
        chunks = len(list((root / "chunks").glob("*.npz")))
        print(
            f"{args.episodes} episodes, {args.points} points, {chunks} chunks of 16 episodes, "
            f"{folder_mb:.0f} MB of npz, {h5.stat().st_size / 1e6:.0f} MB of HDF5; "
            f"written in {write_s:.1f} s, exported in {export_s:.1f} s; "
            f"{platform.machine()}, {args.repeats} repeats (medians)\n"
        )
        print("| reader | episodes/s | MB/s | s for all |")
        print("|---|---:|---:|---:|")
        for name, eps, mbs, seconds in rows:
            print(f"| {name} | {eps:.0f} | {mbs:.0f} | {seconds:.2f} |")
    finally:
        if not args.keep:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
