"""The LeRobot export round trip: expert episodes that ``python -m hcg collect`` wrote on the real
server, and a folder in a DAgger round's form made from them, exported with ``python -m hcg
export --format lerobot``, then loaded by lerobot's own ``LeRobotDataset`` (offline, in the
LeRobot test venv ``.venv-lerobot``: tests/lerobot/read_export.py) and compared frame by frame
with the source folders: joints, points, actions and every other array, exactly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hcg.client.connection import EPISODE_ARRAYS
from hcg.data import ExpertDataset, ExpertDatasetWriter
from hcg.data.lerobot_export import CONTROL_PERIOD_S, export_lerobot, task_string

ROOT = Path(__file__).resolve().parents[1]
LEROBOT_PYTHON = Path(
    os.environ.get("HCG_LEROBOT_PYTHON", ROOT / ".venv-lerobot" / "bin" / "python")
)
READER = ROOT / "tests" / "lerobot" / "read_export.py"
# LeRobot feature -> the folder's array (hcg.data.dataset).
SAME_ARRAYS = {
    "observation.state": "joints",
    "observation.points": "points",
    "observation.remaining": "remaining",
    "action": "expert_action",
    "next.reward": "reward",
    "next.done": "done",
    "hcg.executed_action": "executed_action",
    "hcg.perturbed": "perturbed",
    "hcg.expert_goal": "expert_goal",
    "hcg.expert_grasp": "expert_grasp",
    "hcg.plan_length": "plan_length",
}
DROPPED_STEP = 3  # the DAgger-form folder's first episode lacks this step (no expert label)


def hcg_cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "hcg", *args]


@pytest.fixture(scope="module")
def collected(server, tmp_path_factory):
    """Four expert episodes with DART noise, in chunks of two."""
    out = tmp_path_factory.mktemp("hcg-lerobot") / "expert"
    done = subprocess.run(
        hcg_cli(
            "collect",
            server.address,
            "--out",
            str(out),
            "--scenes",
            "4",
            "--obstacles",
            "0-2",
            "--num-points",
            "128",
            "--envs",
            "2",
            "--chunk",
            "2",
            "--perturb",
            "0.2",
        ),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(scope="module")
def dagger_form(collected, tmp_path_factory):
    """The collected episodes' arrays as a DAgger round stores its own (``hcg.train.dagger``):
    meta ``source: dagger``, each episode's acting mode in the index, and a step the expert
    could not label left out of the first episode."""
    source = ExpertDataset(collected)
    out = tmp_path_factory.mktemp("hcg-lerobot") / "dagger_clutter_r1"
    meta = {**source.meta, "source": "dagger", "rollout": {"kind": "clutter", "round": 1}}
    writer = ExpertDatasetWriter(out, meta, chunk_episodes=3)
    for i, entry in enumerate(source.index):
        ep = source.episode(i)
        arrays = {name: ep[name] for name in EPISODE_ARRAYS}
        if i == 0:
            arrays = {k: np.delete(v, DROPPED_STEP, axis=0) for k, v in arrays.items()}
        writer.add(
            {
                **arrays,
                "scene_seed": entry["scene_seed"],
                "steps": len(arrays["joints"]),
                "termination": entry["termination"],
                "failure": None,
                "replans": entry["replans"],
                "planning_time_s": entry["planning_time_s"],
                "acting": "sampled" if i % 2 else "expert_plan",
            }
        )
    writer.flush()
    return out


def export(dataset: Path, out: Path) -> None:
    done = subprocess.run(
        hcg_cli("export", str(dataset), "--format", "lerobot", "--out", str(out)),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "LeRobot v3.0" in done.stdout


def read_with_lerobot(roots: list[Path], tmp_path: Path) -> list[tuple[dict, dict]]:
    """What lerobot's LeRobotDataset reads from each root (tests/lerobot/read_export.py)."""
    if not LEROBOT_PYTHON.is_file():
        pytest.fail(
            f"{LEROBOT_PYTHON} not found: make the LeRobot test venv with "
            "`scripts/setup.sh --test` (or scripts/setup-lerobot.sh)"
        )
    hf = tmp_path / "hf"
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        "HF_HOME": str(hf),  # datasets' cache and lerobot's home: nothing outside tmp_path
        "HF_LEROBOT_HOME": str(hf / "lerobot"),
    }
    env.pop("PYTHONPATH", None)  # lerobot's venv has no hcg
    read = tmp_path / "read"
    done = subprocess.run(
        [str(LEROBOT_PYTHON), str(READER), str(read), *map(str, roots)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert done.returncode == 0, done.stderr
    out = []
    for i in range(len(roots)):
        with np.load(read / f"{i}.npz") as npz:
            arrays = {k: npz[k] for k in npz.files}
        out.append((arrays, json.loads((read / f"{i}.json").read_text())))
    return out


def same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def check_round_trip(source: ExpertDataset, arrays: dict, meta: dict) -> None:
    """Every episode of ``source`` is in what lerobot read, frame for frame."""
    assert meta["codebase_version"] == "v3.0"
    assert meta["fps"] == 1 / CONTROL_PERIOD_S
    assert meta["num_episodes"] == len(source) == len(meta["episodes"])
    assert meta["num_frames"] == sum(e["steps"] for e in source.index) == len(arrays["index"])
    task = task_string(source.meta)
    assert meta["tasks"] == [task] and set(meta["frame_tasks"]) == {task}
    points = source.meta["options"]["num_points"]
    assert meta["features"]["observation.points"]["shape"] == [points, 4]
    assert meta["features"]["observation.remaining"]["dtype"] == "uint32"
    assert set(meta["stats_keys"]) == set(meta["features"])
    start = 0
    for i, entry in enumerate(source.index):
        ep, n = source.episode(i), entry["steps"]
        e = meta["episodes"][i]
        assert (e["episode_index"], e["length"], e["tasks"]) == (i, n, [task])
        assert (e["dataset_from_index"], e["dataset_to_index"]) == (start, start + n)
        assert (e["scene_seed"], e["termination"]) == (entry["scene_seed"], entry["termination"])
        assert e["replans"] == entry["replans"]
        assert e.get("acting") == entry.get("acting")
        rows = slice(start, start + n)
        for feature, name in SAME_ARRAYS.items():
            got, want = arrays[feature][rows], ep[name]
            if want.dtype == np.uint32:  # lerobot hands integers back as int64 tensors
                assert got.dtype == np.int64 and np.array_equal(got, want), feature
            else:
                assert same(got, want), feature
        plans, k = arrays["hcg.ee_from_plan"][rows], ep["ee_from_plan"].shape[1]
        assert same(plans[:, :k], ep["ee_from_plan"])
        eye = np.eye(4, dtype=np.float32)
        for t in range(n):  # past each plan's length: identity, the folder's padding too
            assert (plans[t, ep["plan_length"][t] :] == eye).all()
        success = ep["done"] & (entry["termination"] == "success")
        assert same(arrays["next.success"][rows], success)
        assert same(arrays["frame_index"][rows], np.arange(n, dtype=np.int64))
        assert same(arrays["episode_index"][rows], np.full(n, i, np.int64))
        assert same(arrays["index"][rows], np.arange(start, start + n, dtype=np.int64))
        assert same(arrays["task_index"][rows], np.zeros(n, np.int64))
        steps = ep["remaining"][0].astype(np.int64) - ep["remaining"]
        assert same(arrays["timestamp"][rows], (steps * CONTROL_PERIOD_S).astype(np.float32))
        # One action ahead by time; the episode's last frame is padded with its own.
        window, pad = arrays["window/action"][rows], arrays["window/action_is_pad"][rows]
        assert same(window[:, 0], ep["expert_action"])
        assert same(window[:-1, 1], ep["expert_action"][1:]) and same(window[-1, 1], window[-1, 0])
        assert same(pad[:, 1], np.arange(n) == n - 1) and not pad[:, 0].any()
        start += n
    # The subset lerobot loaded holds exactly the chosen episodes' frames, in order.
    chosen = np.isin(arrays["episode_index"], meta["subset_episodes"])
    for key in ("observation.points", "action", "index"):
        assert same(arrays[f"subset/{key}"], arrays[key][chosen]), key


def test_lerobot_reads_exported_episodes_exactly(collected, dagger_form, tmp_path):
    roots = [tmp_path / "expert", tmp_path / "dagger", tmp_path / "files"]
    export(collected, roots[0])
    export(dagger_form, roots[1])
    # Data files of 20 kB: a new file for every episode (one holds about 60 kB).
    done = export_lerobot(collected, roots[2], data_file_size_mb=0.02)
    (expert, expert_meta), (dagger, dagger_meta), (files, files_meta) = read_with_lerobot(
        roots, tmp_path
    )
    source = ExpertDataset(collected)
    assert len(source) >= 3
    check_round_trip(source, expert, expert_meta)
    assert expert_meta["tasks"] == [
        "grasp and lift the target object among 0-2 obstacles (procedural objects, train split)"
    ]
    check_round_trip(source, files, files_meta)
    data = sorted(p.relative_to(roots[2]).as_posix() for p in roots[2].glob("data/*/*"))
    assert data == [f"data/chunk-000/file-{i:03d}.parquet" for i in range(len(source))]
    assert [e["data/file_index"] for e in files_meta["episodes"]] == list(range(len(source)))
    assert done["files"] == len(source) + 5  # info, stats, tasks, episodes, hcg.json
    # Expert episodes step one control period at a time.
    for i, entry in enumerate(source.index):
        ep = source.episode(i)
        assert np.array_equal(ep["remaining"][0] - ep["remaining"], np.arange(entry["steps"]))
    rows = ExpertDataset(dagger_form)
    check_round_trip(rows, dagger, dagger_meta)
    assert [e["acting"] for e in dagger_meta["episodes"]][:2] == ["expert_plan", "sampled"]
    # The step the expert could not label is a gap of two periods.
    first = dagger["timestamp"][: rows.index[0]["steps"]]
    gaps = np.round(np.diff(first.astype(np.float64)) / CONTROL_PERIOD_S).astype(int)
    assert gaps[DROPPED_STEP - 1] == 2 and (np.delete(gaps, DROPPED_STEP - 1) == 1).all()
    hcg_meta = json.loads((roots[1] / "meta" / "hcg.json").read_text())
    assert hcg_meta["source_meta"] == rows.meta and not (roots[1] / "videos").exists()


def test_export_refuses_a_non_empty_folder_and_hdf5_options(collected, tmp_path):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    done = subprocess.run(
        hcg_cli("export", str(collected), "--format", "lerobot", "--out", str(out)),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 1 and "not an empty folder" in done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    done = subprocess.run(
        hcg_cli(
            "export",
            str(collected),
            "--format",
            "lerobot",
            "--out",
            str(tmp_path / "x"),
            "--compression",
            "gzip",
        ),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 1 and "--compression is for --format hdf5" in done.stderr
    assert not (tmp_path / "x").exists()
