"""Datasets that say when they are broken: a dataset collected on the real server records each
chunk's size and SHA-256; a truncated, a bit-flipped and a deleted chunk are each found and
named by ``python -m hcg verify`` (exit 1) and by the reader, and ``python -m hcg collect`` run
again on the folder redoes exactly their episodes, after which the dataset equals an untouched
one array for array. A dataset written before checksums (no ``meta["chunks"]``) still opens,
and verify says it has none; a torn last index line (a kill mid-append) is left out and cut
off."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hcg.client.connection import EPISODE_ARRAYS, OPTIONAL_EPISODE_ARRAYS
from hcg.data import ExpertDataset
from hcg.data.dataset import read_index
from hcg.data.integrity import DatasetCorruptError

CHUNKS = ("chunk_000000.npz", "chunk_000001.npz", "chunk_000002.npz")


def collect_args(address: str, out: Path, *extra: str) -> list[str]:
    """Six seeds in chunks of two: three chunk files (tiny clouds, few obstacles)."""
    return [
        sys.executable,
        "-m",
        "hcg",
        "collect",
        address,
        "--out",
        str(out),
        "--scenes",
        "6",
        "--obstacles",
        "0-2",
        "--num-points",
        "128",
        "--envs",
        "2",
        "--chunk",
        "2",
        *extra,
    ]


def hcg(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hcg", *args], capture_output=True, text=True, timeout=300
    )


@pytest.fixture(scope="module")
def pristine(server, tmp_path_factory):
    out = tmp_path_factory.mktemp("hcg-integrity") / "expert"
    done = subprocess.run(
        collect_args(server.address, out), capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in (out / "chunks").iterdir()) == list(CHUNKS)
    return out


def copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def flip_bit(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10  # inside the points array, well past the zip headers
    path.write_bytes(bytes(data))


def seeds_of(root: Path, chunk: str) -> list[int]:
    k = int(chunk[len("chunk_") : -len(".npz")])
    return [e["scene_seed"] for e in read_index(root) if e["chunk"] == k]


def assert_same_dataset(a: Path, b: Path) -> None:
    """The same index (but for the planning's wall time) and the same arrays, bit for bit."""
    da, db = ExpertDataset(a), ExpertDataset(b)

    def index(d):
        return [{k: v for k, v in e.items() if k != "planning_time_s"} for e in d.index]

    assert index(da) == index(db)
    for ea, eb in zip(da.episodes(), db.episodes(), strict=True):
        assert ea.keys() == eb.keys()
        for name in [*EPISODE_ARRAYS, *OPTIONAL_EPISODE_ARRAYS]:
            if name not in ea:
                continue
            x, y = ea[name], eb[name]
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name


def test_a_new_dataset_records_each_chunks_size_and_digest(pristine):
    meta = json.loads((pristine / "meta.json").read_text())
    assert sorted(meta["chunks"]) == list(CHUNKS)
    for name, record in meta["chunks"].items():
        assert record["bytes"] == (pristine / "chunks" / name).stat().st_size
        assert len(record["sha256"]) == 64
        assert record["seeds"] == seeds_of(pristine, name)
    done = hcg("verify", str(pristine))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "3 chunks, 6 episodes" in done.stdout and "3 with sha256" in done.stdout
    assert not list(pristine.rglob("*.tmp*")), "a temporary file was left behind"


def test_verify_names_truncated_corrupted_and_missing_chunks_and_collect_repairs_them(
    server, pristine, tmp_path
):
    broken = copy(pristine, tmp_path / "broken")
    chunks = broken / "chunks"
    truncate(chunks / CHUNKS[0])
    flip_bit(chunks / CHUNKS[1])
    (chunks / CHUNKS[2]).unlink()

    done = hcg("verify", str(broken))
    assert done.returncode == 1, done.stdout
    lines = {line.split(":")[0].strip(): line for line in done.stdout.splitlines()}
    for name, kind in zip(CHUNKS, ("truncated", "corrupted", "missing"), strict=True):
        assert kind in lines[name], done.stdout
        seeds = ", ".join(str(s) for s in seeds_of(broken, name))
        assert f"scene seeds {seeds}" in lines[name], done.stdout
    assert "BROKEN: 3 of 3 chunks, 6 of 6 episodes" in done.stdout

    # The reader: sizes on open (truncated, missing), the digest before use (bit flip).
    with pytest.raises(DatasetCorruptError, match=CHUNKS[0]) as e:
        ExpertDataset(broken)
    assert CHUNKS[2] in str(e.value) and "missing" in str(e.value)
    flipped = copy(pristine, tmp_path / "flipped")
    flip_bit(flipped / "chunks" / CHUNKS[1])
    dataset = ExpertDataset(flipped)
    first = dataset.episode(0)  # chunk 0 is sound
    assert first["points"].shape[0] == dataset.index[0]["steps"]
    second = next(i for i, e in enumerate(dataset.index) if e["chunk"] == 1)
    with pytest.raises(DatasetCorruptError, match=f"{CHUNKS[1]}: corrupted"):
        dataset.episode(second)
    with pytest.raises(DatasetCorruptError, match=CHUNKS[1]):
        dataset.array("reward")

    repaired = subprocess.run(
        collect_args(server.address, broken), capture_output=True, text=True, timeout=300
    )
    assert repaired.returncode == 0, repaired.stderr
    for name in CHUNKS:
        assert f"{name}: " in repaired.stdout and "redone" in repaired.stdout, repaired.stdout
    ran = json.loads(repaired.stdout.split("this run: ")[1].replace("'", '"'))
    assert sum(ran.values()) == 6
    assert hcg("verify", str(broken)).returncode == 0
    assert_same_dataset(pristine, broken)


def test_collect_redoes_only_the_broken_chunks_episodes(server, pristine, tmp_path):
    broken = copy(pristine, tmp_path / "one")
    flip_bit(broken / "chunks" / CHUNKS[1])
    before = {n: (broken / "chunks" / n).stat().st_mtime_ns for n in (CHUNKS[0], CHUNKS[2])}
    done = subprocess.run(
        collect_args(server.address, broken), capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert f"{CHUNKS[1]}: corrupted, redone (scene seeds {seeds_of(broken, CHUNKS[1])})" in (
        done.stdout
    )
    ran = json.loads(done.stdout.split("this run: ")[1].replace("'", '"'))
    assert sum(ran.values()) == len(seeds_of(broken, CHUNKS[1]))
    after = {n: (broken / "chunks" / n).stat().st_mtime_ns for n in (CHUNKS[0], CHUNKS[2])}
    assert after == before, "a sound chunk was written again"
    assert_same_dataset(pristine, broken)


def test_a_dataset_without_checksums_still_opens_and_verify_says_so(pristine, tmp_path):
    old = copy(pristine, tmp_path / "old")
    meta = json.loads((old / "meta.json").read_text())
    del meta["chunks"]
    (old / "meta.json").write_text(json.dumps(meta))
    assert_same_dataset(pristine, old)
    done = hcg("verify", str(old))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "no checksums" in done.stdout
    truncate(old / "chunks" / CHUNKS[0])
    done = hcg("verify", str(old))
    assert done.returncode == 1 and f"{CHUNKS[0]}: unreadable" in done.stdout, done.stdout
    with pytest.raises(DatasetCorruptError, match=CHUNKS[0]):
        list(ExpertDataset(old).episodes())


def test_a_torn_last_index_line_is_left_out_and_cut_off(server, pristine, tmp_path):
    torn = copy(pristine, tmp_path / "torn")
    index = torn / "episodes.jsonl"
    lines = index.read_text().splitlines(keepends=True)
    index.write_text("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])
    assert [e["scene_seed"] for e in read_index(torn)] == [
        json.loads(line)["scene_seed"] for line in lines[:-1]
    ]
    # The last chunk's index now disagrees with its record: its episodes are redone.
    done = hcg("verify", str(torn))
    assert done.returncode == 1 and f"{CHUNKS[2]}: index disagrees" in done.stdout, done.stdout
    done = subprocess.run(
        collect_args(server.address, torn), capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert index.read_bytes().endswith(b"\n")
    assert hcg("verify", str(torn)).returncode == 0
    assert sorted(e["scene_seed"] for e in read_index(torn)) == list(range(6))
    np.testing.assert_equal(
        sorted(e["steps"] for e in read_index(torn)),
        sorted(e["steps"] for e in read_index(pristine)),
    )


def test_a_collection_killed_mid_run_is_sound_and_resumes(server, pristine, tmp_path):
    """SIGKILL once the first chunk is indexed: what is there verifies, and the same command
    completes it to the untouched dataset's episodes, seed for seed."""
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        collect_args(server.address, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    index = out / "episodes.jsonl"
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if index.exists() and index.stat().st_size > 0:
            break
        time.sleep(0.01)
    proc.kill()
    proc.wait(timeout=30)
    held = read_index(out)
    assert 0 < len(held) < 6, "finished before the kill: make the collection longer"
    done = hcg("verify", str(out))
    assert done.returncode == 0, done.stdout
    resumed = subprocess.run(
        collect_args(server.address, out), capture_output=True, text=True, timeout=300
    )
    assert resumed.returncode == 0, resumed.stderr
    ran = json.loads(resumed.stdout.split("this run: ")[1].replace("'", '"'))
    assert sum(ran.values()) == 6 - len(held)
    assert hcg("verify", str(out)).returncode == 0
    a, b = ExpertDataset(pristine), ExpertDataset(out)
    by_seed = {e["scene_seed"]: i for i, e in enumerate(b.index)}
    assert sorted(by_seed) == sorted(e["scene_seed"] for e in a.index)
    for i, e in enumerate(a.index):
        x, y = a.episode(i), b.episode(by_seed[e["scene_seed"]])
        for name in EPISODE_ARRAYS:
            assert x[name].tobytes() == y[name].tobytes(), (e["scene_seed"], name)


def test_a_repaired_chunk_keeps_its_grasp_probe_labels(server, tmp_path):
    """With ``--probe-grasps`` (the optional closure_success array) a rotted chunk is redone
    with its labels, equal to the untouched collection's."""
    first = tmp_path / "probed"
    done = subprocess.run(
        collect_args(server.address, first, "--probe-grasps"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "closure_success" in ExpertDataset(first).episode(0)
    broken = copy(first, tmp_path / "probed-broken")
    flip_bit(broken / "chunks" / CHUNKS[0])
    (broken / "chunks" / CHUNKS[2]).unlink()
    assert hcg("verify", str(broken)).returncode == 1
    done = subprocess.run(
        collect_args(server.address, broken, "--probe-grasps"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert hcg("verify", str(broken)).returncode == 0
    assert_same_dataset(first, broken)
