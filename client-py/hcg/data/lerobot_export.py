"""``python -m hcg export --format lerobot``: a dataset folder (``hcg.data.dataset``; expert
demonstrations from ``collect`` and DAgger rounds alike) as a LeRobot dataset, the layout of
``lerobot`` 0.4's ``LeRobotDataset`` (codebase version v3.0), written with ``pyarrow`` alone
(the ``export`` extra; no ``lerobot``, ``datasets`` or ``pandas`` import here)::

    meta/info.json                          codebase_version "v3.0", fps, features, totals, paths
    meta/stats.json                         per feature: min, max, mean, std, count, q01 .. q99
    meta/tasks.parquet                      the task string(s) and their task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode: length, its data file and
                                            frame range, its stats, and HCG's facts (scene_seed,
                                            termination, replans, planning_time_s[, acting])
    meta/hcg.json                           the source folder's meta.json and the export's choices
    data/chunk-000/file-000.parquet ...     the frames, one row group per episode, a new file
                                            past ``data_files_size_in_mb`` (1000 files a chunk)

Frame features (one row per stored step):

    observation.state       float32 (9,)      joints: 7 arm, 2 finger positions
    observation.points      float32 (P, 4)    x, y, z in the current ee frame, mask (0 target)
    observation.remaining   uint32  (1,)      steps left in the episode
    action                  float32 (6,)      the expert's action: the label to imitate
    next.reward             float32 (1,)
    next.done               bool    (1,)      the step ended the episode
    next.success            bool    (1,)      ... with the target lifted (termination "success")
    hcg.executed_action     float32 (6,)      what was executed (DART-perturbed, or DAgger's
                                              learner); the other arrays of the folder follow:
    hcg.perturbed, hcg.expert_goal, hcg.expert_grasp, hcg.plan_length,
    hcg.ee_from_plan        float32 (K, 4, 4) identity-padded to the longest plan of the dataset
    timestamp, frame_index, episode_index, index, task_index   LeRobot's own

``episode_index`` is the folder's stored-episode order (the HDF5 export's ``demo_i``); ``fps``
is 1 / the control period (the folder's ``control_period_s``, else the env's 0.15 s), a
float; ``timestamp`` counts control periods from the episode's first stored step by
``remaining``, so a DAgger round's steps that the expert could not label show as gaps. The
datasets hold no images (the server streams point clouds; pictures are rendered only on
request), so there is no ``videos/`` folder; depth is not stored either. Every array keeps its
values and dtype (``ee_from_plan`` gains identity padding); stats are exact per episode and
aggregated over episodes as ``lerobot`` aggregates them (quantiles as count-weighted means).
The folder is written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

import hcg
from hcg.data.dataset import ExpertDataset

CODEBASE_VERSION = "v3.0"  # lerobot 0.4's LeRobotDataset layout
CONTROL_PERIOD_S = 0.15  # the env's default control step (docs/task.md)
ROBOT_TYPE = "panda"
CHUNKS_SIZE = 1000  # files per chunk folder, lerobot's default
DATA_FILE_SIZE_MB = 100  # a data file is closed past this many MB, lerobot's default
VIDEO_FILE_SIZE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)

JOINT_NAMES = [f"joint{i}" for i in range(1, 8)] + ["finger_left", "finger_right"]
DELTA_NAMES = ["dx", "dy", "dz", "rx", "ry", "rz"]
# (feature, folder array, dtype, names) of the per-step arrays; shapes come from the data.
ARRAYS = (
    ("observation.state", "joints", "float32", JOINT_NAMES),
    ("observation.points", "points", "float32", ["points", "x_y_z_mask"]),
    ("observation.remaining", "remaining", "uint32", None),
    ("action", "expert_action", "float32", DELTA_NAMES),
    ("next.reward", "reward", "float32", None),
    ("next.done", "done", "bool", None),
    ("hcg.executed_action", "executed_action", "float32", DELTA_NAMES),
    ("hcg.perturbed", "perturbed", "bool", None),
    ("hcg.expert_goal", "expert_goal", "float32", DELTA_NAMES),
    ("hcg.expert_grasp", "expert_grasp", "bool", None),
    ("hcg.ee_from_plan", "ee_from_plan", "float32", ["plan_pose", "row", "column"]),
    ("hcg.plan_length", "plan_length", "uint32", None),
)
INDEX_FEATURES = {  # lerobot's DEFAULT_FEATURES
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
# The index's facts of each episode, as columns of meta/episodes.
EPISODE_FACTS = {"scene_seed": "int64", "termination": "string", "replans": "int64"}


def task_string(meta: dict) -> str:
    """The one task of a folder, from its scene options: the server does not say which object
    the target is (its points carry mask 0), only what the scenes are drawn from."""
    o = meta.get("options", {})
    objects = f"{o.get('object_set', 'procedural')} objects, {o.get('split', 'train')} split"
    lo, hi = o.get("min_obstacles"), o.get("max_obstacles")
    if hi == 0:
        clutter = "with no obstacles"
    elif lo is None or hi is None:
        clutter = "among obstacles"
    else:
        clutter = f"among {lo} obstacles" if lo == hi else f"among {lo}-{hi} obstacles"
    return f"grasp and lift the target object {clutter} ({objects})"


def export_lerobot(
    root: str | Path, out: str | Path, data_file_size_mb: float = DATA_FILE_SIZE_MB
) -> dict:
    """Writes the dataset folder ``root`` as a LeRobot dataset folder ``out`` (which must not
    exist, or be empty); returns ``{"episodes", "frames", "files", "bytes"}``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    dataset = ExpertDataset(root)
    if len(dataset) == 0:
        raise ValueError(f"{root}: no stored episodes to export")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"{out} exists and is not an empty folder; choose another --out")
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)  # an interrupted export
    period_s = float(dataset.meta.get("control_period_s") or CONTROL_PERIOD_S)
    task = task_string(dataset.meta)
    plan_poses = max(1, int(dataset.array("plan_length").max()))

    features: dict[str, dict] = {}
    files = None
    frames = 0
    rows: list[dict[str, Any]] = []
    all_stats: list[dict[str, dict[str, np.ndarray]]] = []
    try:
        for i, (entry, ep) in enumerate(zip(dataset.index, dataset.episodes(), strict=True)):
            columns = frame_columns(ep, i, frames, period_s, entry["termination"], plan_poses)
            specs = feature_specs(columns)
            if files is None:
                features = specs
                files = DataFiles(pa, pq, tmp, arrow_schema(pa, features), data_file_size_mb)
            elif specs != features:
                raise ValueError(f"{root}: episode {i}'s arrays differ from episode 0's: {specs}")
            chunk_index, file_index = files.write(
                [arrow_column(pa, columns[k], features[k]) for k in features]
            )
            n = int(entry["steps"])
            stats = {k: feature_stats(v) for k, v in columns.items()}
            all_stats.append(stats)
            rows.append(
                episode_row(entry, i, n, task, chunk_index, file_index, frames, stats, features)
            )
            frames += n
    finally:
        if files is not None:
            files.close()
    write_episodes(pa, pq, tmp, rows, features)
    write_tasks(pa, pq, tmp, [task])
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": len(rows),
        "total_frames": frames,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": data_file_size_mb,
        "video_files_size_in_mb": VIDEO_FILE_SIZE_MB,
        "fps": 1.0 / period_s,
        "splits": {"train": f"0:{len(rows)}"},
        "data_path": DATA_PATH,
        "video_path": None,  # no images in the folder, so no videos
        "features": features,
    }
    write_json(tmp / "meta" / "info.json", info)
    write_json(tmp / "meta" / "stats.json", to_json(aggregate_stats(all_stats)))
    write_json(
        tmp / "meta" / "hcg.json",
        {
            "hcg_version": hcg.__version__,
            "source": str(Path(root).resolve()),
            "source_meta": dataset.meta,
            "control_period_s": period_s,
            "action": "expert_action (the label); hcg.executed_action is what was executed",
            "ee_from_plan_poses": plan_poses,
        },
    )
    if out.exists():
        out.rmdir()  # empty, checked above
    os.replace(tmp, out)
    files = sorted(out.rglob("*"))
    return {
        "episodes": len(rows),
        "frames": frames,
        "files": sum(1 for p in files if p.is_file()),
        "bytes": sum(p.stat().st_size for p in files if p.is_file()),
    }


class DataFiles:
    """The frame files, ``data/chunk-CCC/file-FFF.parquet``: one row group per episode, the
    next file once one holds ``size_mb`` (in memory), ``CHUNKS_SIZE`` files a chunk folder."""

    def __init__(self, pa, pq, root: Path, schema, size_mb: float):
        self.pa, self.pq, self.root, self.schema = pa, pq, root, schema
        self.size_bytes = size_mb * 1e6
        self.chunk_index = self.file_index = 0
        self.writer = None
        self.bytes = 0

    def write(self, arrays: list) -> tuple[int, int]:
        """Appends one episode's columns; returns the (chunk, file) index it went to."""
        if self.writer is not None and self.bytes >= self.size_bytes:
            self.close()
            self.file_index += 1
            if self.file_index == CHUNKS_SIZE:
                self.chunk_index, self.file_index = self.chunk_index + 1, 0
        if self.writer is None:
            path = self.root / DATA_PATH.format(
                chunk_index=self.chunk_index, file_index=self.file_index
            )
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = self.pq.ParquetWriter(path, self.schema, compression="snappy")
            self.bytes = 0
        table = self.pa.Table.from_arrays(arrays, schema=self.schema)
        self.writer.write_table(table)
        self.bytes += table.nbytes
        return self.chunk_index, self.file_index

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def frame_columns(
    ep: dict, episode_index: int, first_index: int, period_s: float, termination: str, k: int
) -> dict[str, np.ndarray]:
    """One episode's features, by feature name, each with one row per stored step."""
    cols = {}
    for feature, name, dtype, _ in ARRAYS:
        a = np.asarray(ep[name])
        if a.dtype != np.dtype(dtype):
            raise ValueError(f"array {name} is {a.dtype}, the format says {dtype}")
        if name == "ee_from_plan":
            a = pad_plans(a, k)
        cols[feature] = a
        if feature == "next.done":
            cols["next.success"] = a & (termination == "success")
    n = len(cols["next.done"])
    # Control periods since the first stored step: `remaining` counts down one per step.
    steps = ep["remaining"][0].astype(np.int64) - ep["remaining"].astype(np.int64)
    cols["timestamp"] = (steps * period_s).astype(np.float32)
    cols["frame_index"] = np.arange(n, dtype=np.int64)
    cols["episode_index"] = np.full(n, episode_index, np.int64)
    cols["index"] = np.arange(first_index, first_index + n, dtype=np.int64)
    cols["task_index"] = np.zeros(n, np.int64)
    return cols


def pad_plans(a: np.ndarray, k: int) -> np.ndarray:
    """(N, K', 4, 4) plan poses, identity-padded (or cut, past every plan's length) to K."""
    if a.shape[1] >= k:
        return np.ascontiguousarray(a[:, :k])
    pad = np.broadcast_to(np.eye(4, dtype=a.dtype), (a.shape[0], k - a.shape[1], 4, 4))
    return np.concatenate([a, pad], axis=1)


def feature_specs(columns: dict[str, np.ndarray]) -> dict[str, dict]:
    """info.json's ``features``: dtype, shape (a scalar is ``[1]``) and names of each."""
    names = {feature: n for feature, _, _, n in ARRAYS}
    specs = {}
    for key, a in columns.items():
        shape = list(a.shape[1:]) or [1]
        specs[key] = {"dtype": str(a.dtype), "shape": shape, "names": names.get(key)}
    return specs


def arrow_schema(pa, features: dict[str, dict]):
    """The data files' schema as ``datasets`` (which ``LeRobotDataset`` reads them with)
    writes it: a scalar a plain column, a vector a fixed-size list, a 2- to 5-D array nested
    lists tagged with datasets' ArrayND extension, and its features under ``huggingface``."""
    fields, hf = [], {}
    for key, spec in features.items():
        value = pa.from_numpy_dtype(np.dtype(spec["dtype"]))
        shape = spec["shape"]
        if shape == [1]:
            fields.append(pa.field(key, value))
            hf[key] = {"dtype": spec["dtype"], "_type": "Value"}
        elif len(shape) == 1:
            fields.append(pa.field(key, pa.list_(value, shape[0])))
            hf[key] = {
                "feature": {"dtype": spec["dtype"], "_type": "Value"},
                "length": shape[0],
                "_type": "List",
            }
        else:
            nested = value
            for _ in shape:
                nested = pa.list_(nested)
            kind = f"Array{len(shape)}D"
            meta = {
                b"ARROW:extension:name": f"datasets.features.features.{kind}ExtensionType".encode(),
                b"ARROW:extension:metadata": json.dumps([shape, spec["dtype"]]).encode(),
            }
            fields.append(pa.field(key, nested, metadata=meta))
            hf[key] = {"shape": shape, "dtype": spec["dtype"], "_type": kind}
    metadata = {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}
    return pa.schema(fields, metadata=metadata)


def arrow_column(pa, a: np.ndarray, spec: dict):
    """One feature's rows as the arrow array ``arrow_schema`` declares."""
    shape = spec["shape"]
    flat = pa.array(np.ascontiguousarray(a).reshape(-1))
    if shape == [1]:
        return flat
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(flat, shape[0])
    out = flat
    count = a.size
    for size in reversed(shape):
        count //= size
        offsets = pa.array(np.arange(count + 1, dtype=np.int32) * size)
        out = pa.ListArray.from_arrays(offsets, out)
    return out


def feature_stats(a: np.ndarray) -> dict[str, np.ndarray]:
    """One episode's stats of one feature, as lerobot keeps them: per entry of the last axis
    (a point cloud's x, y, z and mask; a vector's entries), counted in frames; min and max in
    the feature's dtype. Quantiles are exact (lerobot's own writer estimates them)."""
    x = a.reshape(len(a), -1) if a.ndim == 1 else a.reshape(-1, a.shape[-1])
    xf = x.astype(np.float64)
    stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": xf.mean(axis=0),
        "std": xf.std(axis=0),
        "count": np.array([len(a)], np.int64),
    }
    for q, value in zip(QUANTILES, np.quantile(xf, QUANTILES, axis=0), strict=True):
        stats[f"q{round(q * 100):02d}"] = value
    return stats


def aggregate_stats(episodes: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict]:
    """The dataset's stats from its episodes' as lerobot aggregates them: min of mins, max of
    maxes, the pooled mean and variance, and count-weighted means of the quantiles."""
    out = {}
    for key in episodes[0]:
        parts = [e[key] for e in episodes]
        counts = np.array([p["count"][0] for p in parts], np.float64)[:, None]
        total = counts.sum()
        means = np.stack([p["mean"] for p in parts])
        mean = (means * counts).sum(axis=0) / total
        var = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * counts).sum(
            axis=0
        ) / total
        agg = {
            "min": np.min(np.stack([p["min"] for p in parts]), axis=0),
            "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
            "mean": mean,
            "std": np.sqrt(var),
            "count": np.array([int(total)], np.int64),
        }
        for q in parts[0]:
            if q.startswith("q"):
                agg[q] = (np.stack([p[q] for p in parts]) * counts).sum(axis=0) / total
        out[key] = agg
    return out


def episode_row(
    entry: dict,
    episode_index: int,
    n: int,
    task: str,
    chunk_index: int,
    file_index: int,
    first: int,
    stats: dict[str, dict[str, np.ndarray]],
    features: dict[str, dict],
) -> dict[str, Any]:
    row: dict[str, Any] = {
        "episode_index": episode_index,
        "tasks": [task],
        "length": n,
        "data/chunk_index": chunk_index,
        "data/file_index": file_index,
        "dataset_from_index": first,
        "dataset_to_index": first + n,
    }
    for key in features:
        for stat, value in stats[key].items():
            row[f"stats/{key}/{stat}"] = value.tolist()
    row["meta/episodes/chunk_index"] = 0
    row["meta/episodes/file_index"] = 0
    for key in EPISODE_FACTS:
        row[key] = entry[key]
    row["planning_time_s"] = float(entry["planning_time_s"])
    if "acting" in entry:
        row["acting"] = entry["acting"]  # DAgger rounds: how the learner acted
    return row


def write_episodes(pa, pq, root: Path, rows: list[dict], features: dict[str, dict]) -> None:
    """meta/episodes: one file (a row is a few kB; lerobot splits past 100 MB)."""
    columns = {}
    keys = dict.fromkeys(k for r in rows for k in r)  # every key, in first-seen order
    for key in keys:
        values = [r.get(key) for r in rows]
        if key.startswith("stats/"):
            feature, stat = key[len("stats/") :].rsplit("/", 1)
            kind = features[feature]["dtype"]
            if stat in ("min", "max"):
                value = pa.from_numpy_dtype(np.dtype(kind))
            else:
                value = pa.int64() if stat == "count" else pa.float64()
            columns[key] = pa.array(values, pa.list_(value))
        elif key == "tasks":
            columns[key] = pa.array(values, pa.list_(pa.string()))
        elif key in ("termination", "acting"):
            columns[key] = pa.array(values, pa.string())
        elif key == "planning_time_s":
            columns[key] = pa.array(values, pa.float64())
        else:
            columns[key] = pa.array(values, pa.int64())
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(columns), path, compression="snappy")


def write_tasks(pa, pq, root: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as pandas writes lerobot's tasks frame (the task string is the
    index, ``task_index`` the column), so ``pandas.read_parquet`` gives that frame back."""
    index = "__index_level_0__"
    pandas_meta = {
        "index_columns": [index],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": index,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), index: pa.array(tasks)}
    ).replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path = root / "meta" / "tasks.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {k: {s: v.tolist() for s, v in d.items()} for k, d in stats.items()}


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4))
