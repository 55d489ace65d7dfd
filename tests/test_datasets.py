"""Datasets other tools read: a dataset that ``python -m hcg collect`` wrote on the real server,
exported with ``python -m hcg export``, read back with plain h5py in robomimic's layout with
the same arrays; and the folder's reader opening each chunk once."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from hcg.data import ExpertDataset
from hcg.data import dataset as dataset_module


def hcg_cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "hcg", *args]


@pytest.fixture(scope="module")
def collected(server, tmp_path_factory):
    """Five expert episodes in chunks of two (three chunk files)."""
    out = tmp_path_factory.mktemp("hcg-export") / "expert"
    subprocess.run(
        hcg_cli(
            "collect",
            server.address,
            "--out",
            str(out),
            "--scenes",
            "5",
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
        check=True,
        capture_output=True,
        timeout=300,
    )
    return out


def same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_export_round_trips_through_h5py(collected, tmp_path):
    out = tmp_path / "expert.hdf5"
    done = subprocess.run(
        hcg_cli("export", str(collected), "--out", str(out), "--compression", "gzip"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    dataset = ExpertDataset(collected)
    assert len(dataset) >= 3
    with h5py.File(out, "r") as f:
        data = f["data"]
        assert sorted(data) == sorted(f"demo_{i}" for i in range(len(dataset)))
        assert data.attrs["total"] == sum(e["steps"] for e in dataset.index)
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "hcg/PandaClutter-v0"
        assert env_args["env_kwargs"] == dataset.meta["options"]
        meta = {k: v for k, v in dataset.meta.items() if k != "chunks"}
        assert json.loads(data.attrs["hcg_meta"]) == meta and "chunks" in dataset.meta
        for i, entry in enumerate(dataset.index):
            ep, demo = dataset.episode(i), data[f"demo_{i}"]
            assert demo.attrs["num_samples"] == entry["steps"] == len(demo["actions"])
            assert demo.attrs["scene_seed"] == entry["scene_seed"]
            assert demo.attrs["termination"] == entry["termination"]
            for name in ("points", "joints", "remaining"):
                assert same(demo["obs"][name][()], ep[name]), name
            assert same(demo["actions"][()], ep["expert_action"])
            assert same(demo["rewards"][()], ep["reward"])
            assert same(demo["dones"][()], ep["done"].astype(np.uint8))
            assert demo["dones"][-1] == 1 and demo["dones"][:-1].sum() == 0
            for name in ("executed_action", "perturbed", "expert_goal", "expert_grasp"):
                assert same(demo[name][()], ep[name]), name
            assert same(demo["ee_from_plan"][()], ep["ee_from_plan"])
            assert same(demo["plan_length"][()], ep["plan_length"])


def test_export_refuses_a_folder_without_episodes(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "meta.json").write_text(json.dumps({"format": dataset_module.FORMAT}))
    done = subprocess.run(
        hcg_cli("export", str(empty), "--out", str(tmp_path / "x.hdf5")),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 1 and "no stored episodes" in done.stderr
    assert not (tmp_path / "x.hdf5").exists()


def test_reader_opens_each_chunk_once(collected, monkeypatch):
    opened = []
    real_load = np.load

    def counting_load(path, *args, **kwargs):
        opened.append(str(path))
        return real_load(path, *args, **kwargs)

    monkeypatch.setattr(dataset_module.np, "load", counting_load)
    dataset = ExpertDataset(collected)
    episodes = list(dataset.episodes())
    chunks = {e["chunk"] for e in dataset.index}
    assert len(episodes) == len(dataset) > len(chunks) > 1
    assert len(opened) == len(chunks) and len(set(opened)) == len(chunks)
