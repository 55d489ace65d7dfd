"""HCG on a real Ray cluster: two nodes on this machine, each made by ``python -m hcg node
start`` (its own hcg-server on loopback, its own Ray temp dir), the test process the driver.

Collection across both nodes writes exactly the seeds asked for, the same episodes as a local
collect, and resumes; the launcher restarts a server that dies; a distributed evaluation gives
the local evaluation's tables; and killing a whole node (supervisor, raylet, server) in the
middle of a collection still completes it with every seed once. Short Ray health checks make a
lost node visible in about two seconds. Every process the cluster started is gone at the end."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

# Ray reads RAY_AUTH_* when it is imported: the fixture sets them first, then imports it (the
# ray extra, which scripts/setup.sh installs).
from conftest import BINARY  # noqa: E402

from hcg.client.connection import EPISODE_ARRAYS  # noqa: E402
from hcg.client.health import check, wait_until_serving  # noqa: E402
from hcg.data import ExpertDataset  # noqa: E402
from hcg.data.collect import collect  # noqa: E402
from hcg.data.dataset import read_index  # noqa: E402

OPTIONS = {
    "object_set": "procedural",
    "split": "train",
    "min_obstacles": 3,
    "max_obstacles": 5,
    "num_points": 512,
    "max_target_points": 128,
}
# The server's iteration-bounded planner: the same seed gives the same plan however loaded the
# cores are.
ROLLOUT = {"perturb_probability": 0.2, "noise_seed": 0}
RAY_ENV = {
    "RAY_health_check_period_ms": "500",
    "RAY_health_check_timeout_ms": "500",
    "RAY_health_check_failure_threshold": "4",
    "RAY_AUTH_MODE": "token",
    "RAY_AUTH_TOKEN": secrets.token_hex(16),
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def descendants(pids: set[int]) -> set[int]:
    """Every live process below ``pids`` (from /proc), the pids included."""
    parent = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z":
                parent[int(entry.name)] = int(fields[1])
    found, grew = set(pids) & set(parent), True
    while grew:
        more = {p for p, pp in parent.items() if pp in found} - found
        found |= more
        grew = bool(more)
    return found


def alive(pids: set[int]) -> set[int]:
    out = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            out.add(pid)
    return out


class Cluster:
    """Two launcher nodes, the first the head; the test process joins as the driver."""

    def __init__(self):
        self.root = Path(tempfile.mkdtemp(prefix="hcg-ray-", dir="/tmp"))  # short socket paths
        self.env = {**os.environ, **RAY_ENV, "HCG_SERVER_BIN": str(BINARY)}
        self.ray_port = free_port()
        self.address = f"127.0.0.1:{self.ray_port}"
        self.dirs = [self.root / "n1", self.root / "n2"]
        self.start(0)
        self.start(1)

    def start(self, i: int) -> dict:
        where = (
            ["--head", "--ray-port", str(self.ray_port)]
            + [f"--ray-arg=--ray-client-server-port={free_port()}"]
            + [f"--ray-arg=--dashboard-port={free_port()}"]
            if i == 0
            else ["--address", self.address]
        )
        cmd = [sys.executable, "-m", "hcg", "node", "start", *where, "--dir", str(self.dirs[i])]
        cmd += ["--temp-dir", str(self.dirs[i] / "ray"), "--server-port", "0"]
        cmd += ["--server-threads", "1", "--num-cpus", "1"]
        cmd += ["--ray-arg=--object-store-memory=100000000"]
        done = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=180)
        assert done.returncode == 0, done.stdout + done.stderr
        return self.state(i)

    def state(self, i: int) -> dict:
        return json.loads((self.dirs[i] / "node.json").read_text())

    def kill(self, i: int) -> None:
        """The whole node at once, as a machine that dies: supervisor, Ray node, server."""
        s = self.state(i)
        os.kill(s["pid"], signal.SIGKILL)
        os.killpg(s["ray_pid"], signal.SIGKILL)
        os.killpg(s["server_pid"], signal.SIGKILL)

    def stop(self) -> None:
        for d in reversed(self.dirs):
            subprocess.run(
                [sys.executable, "-m", "hcg", "node", "stop", "--dir", str(d)],
                env=self.env,
                capture_output=True,
                timeout=120,
            )


@pytest.fixture(scope="module")
def cluster():
    saved = {k: os.environ.get(k) for k in RAY_ENV}
    os.environ.update(RAY_ENV)  # the driver's token
    import ray

    c = Cluster()
    supervisors = {c.state(i)["pid"] for i in range(2)}
    try:
        yield c
    finally:
        started = descendants(supervisors | {c.state(i)["pid"] for i in range(2)})
        ray.shutdown()
        c.stop()
        deadline = time.monotonic() + 30
        while alive(started) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = alive(started)
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        shutil.rmtree(c.root, ignore_errors=True)
        assert not left, f"processes left by the cluster: {sorted(left)}"


def same_episodes(a: Path, b: Path) -> None:
    da, db = ExpertDataset(a), ExpertDataset(b)
    ea = {e["scene_seed"]: da.episode(i) for i, e in enumerate(da.index)}
    eb = {e["scene_seed"]: db.episode(i) for i, e in enumerate(db.index)}
    assert sorted(ea) == sorted(eb)
    for seed in ea:
        for name in EPISODE_ARRAYS:
            assert np.array_equal(ea[seed][name], eb[seed][name]), (seed, name)


def seed_counts(root: Path) -> Counter:
    return Counter(e["scene_seed"] for e in read_index(root))


def assert_every_item_ran_once(stats, items: int | None = None) -> None:
    """What the work loop guarantees, and no more: it hands each item to whichever actor is
    free first, so one actor may run them all (on a loaded machine the other node's actor may
    still be starting). Every item issued ran to a result once, on a live node of the
    cluster, none lost or re-issued; one actor was asked for per ``hcg_slot`` (one a node)."""
    import ray

    assert stats.items == sum(stats.by_node.values()) > 0, stats
    if items is not None:
        assert stats.items == items, stats
    assert stats.reissued == 0 and stats.actors_lost == 0, stats
    assert stats.actors_started == 2, stats
    nodes = {n["NodeID"] for n in ray.nodes() if n["Alive"]}
    assert set(stats.by_node) <= nodes, (stats.by_node, nodes)


def test_health_of_the_launchers_servers(cluster):
    for i in range(2):
        s = cluster.state(i)
        assert s["status"] == "running"
        assert check(s["server_address"]) == "SERVING"
        assert check(s["server_address"], "hcg.v1.SimulatorService") == "SERVING"
        assert check(s["server_address"], "no.such.Service") == "SERVICE_UNKNOWN"
    nobody = f"127.0.0.1:{free_port()}"
    assert check(nobody, timeout_s=0.5) == "UNAVAILABLE"
    # The command line for probes and scripts: exit 0 only when SERVING.
    for address, code, text in ((s["server_address"], 0, "SERVING"), (nobody, 1, "UNAVAILABLE")):
        done = subprocess.run(
            [sys.executable, "-m", "hcg", "health", address, "--timeout", "1"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert (done.returncode, done.stdout.strip()) == (code, text)


def test_collect_across_two_nodes_is_the_local_collect(cluster, server, tmp_path):
    from hcg.distributed.collect import collect_on_ray

    kw = dict(seed=0, options=OPTIONS, rollout=ROLLOUT, envs=2, progress=False)
    writer = collect_on_ray(cluster.address, tmp_path / "ray", scenes=16, seeds_per_call=4, **kw)
    assert seed_counts(tmp_path / "ray") == Counter(range(16))
    assert_every_item_ran_once(writer.stats, items=16 // 4)
    collect(server.address, tmp_path / "local", scenes=16, **kw)
    same_episodes(tmp_path / "ray", tmp_path / "local")
    meta = [json.loads((tmp_path / d / "meta.json").read_text()) for d in ("ray", "local")]
    # The same settings; the chunk records differ with the order the episodes came back in.
    chunks = [m.pop("chunks") for m in meta]
    assert meta[0] == meta[1] and [len(c) for c in chunks] == [1, 1]
    # Resuming with more seeds runs only the new ones.
    writer = collect_on_ray(cluster.address, tmp_path / "ray", scenes=20, seeds_per_call=4, **kw)
    assert seed_counts(tmp_path / "ray") == Counter(range(20))
    assert sum(writer.this_run.values()) == 4
    # Other settings for the same folder are refused, as locally.
    with pytest.raises(ValueError, match="other options"):
        collect_on_ray(
            cluster.address,
            tmp_path / "ray",
            scenes=20,
            **{**kw, "options": {**OPTIONS, "num_points": 256}},
        )


def test_launcher_restarts_a_dead_server(cluster):
    before = cluster.state(1)
    os.kill(before["server_pid"], signal.SIGKILL)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        s = cluster.state(1)
        if s.get("server_restarts", 0) >= 1 and s["status"] == "running":
            break
        time.sleep(0.1)
    after = cluster.state(1)
    assert after["server_restarts"] == 1 and after["server_pid"] != before["server_pid"]
    assert after["server_address"] == before["server_address"]  # the port the label names
    wait_until_serving(after["server_address"], timeout_s=20)


def test_distributed_evaluation_is_the_local_one(cluster, server, tmp_path):
    import torch

    from hcg.config import load
    from hcg.distributed.evaluate import ray_runner
    from hcg.eval.evaluate import evaluate
    from hcg.models.networks import save_networks, seeded_networks
    from hcg.runtime import torch_threads

    config = load(
        "cpu-small",
        [
            "eval.obstacle_counts=[3,4]",
            "eval.scenes_per_count=2",
            "eval.runs=1",
            "eval.envs=2",
            'eval.rows=["hcg","zero_latent"]',
            "eval.diversity_scenes=2",
            'eval.sets=["test"]',
        ],
    )
    run = tmp_path / "run"
    run.mkdir()
    # Untrained but seeded networks: every row acts, deterministically.
    save_networks(seeded_networks(config.model_config(), 7), run / "models.pt", {"policy": True})
    cpu = torch.device("cpu")
    stats = []
    with torch_threads(1):
        local = evaluate(server.address, run, config, cpu, out_dir=run / "local", progress=False)
        runner = ray_runner(cluster.address, stats_out=stats)
        remote = evaluate(
            None, run, config, cpu, out_dir=run / "ray", progress=False, runner=runner
        )
    assert_every_item_ran_once(stats[0], items=2)  # the two units (obstacle counts 3 and 4)
    # Timings, and what produced each (the local call asked its server, the Ray one has none).
    timing = {"wall_s", "network_ms", "network_ms_per_step", "provenance", "provenance_history"}

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in timing}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x

    assert strip(json.loads(json.dumps(remote))) == strip(json.loads(json.dumps(local)))
    episodes = {}
    for name in ("local", "ray"):
        lines = (run / name / "test" / "episodes.jsonl").read_text().splitlines()
        episodes[name] = sorted(json.dumps(strip(json.loads(x)), sort_keys=True) for x in lines)
    assert episodes["ray"] == episodes["local"] and len(episodes["ray"]) == 8
    for name in ("results.md", "eval_bars.png", "latent_plans.png", "test/results.md"):
        assert (run / "ray" / name).is_file(), name


def test_online_training_with_actors_on_both_nodes(cluster, tmp_path):
    import torch

    from hcg.config import load
    from hcg.distributed.online import train_online_on_ray
    from hcg.models.networks import save_networks, seeded_networks

    config = load(
        "cpu-small",
        [
            "online.envs=2",
            # Untrained networks may act to the 50-step horizon: 256 steps over 4 envs let the
            # first episodes end, fill the replay past its warm-up and earn updates before the
            # last checkpoint.
            "online.env_steps=256",
            "online.warmup_steps=16",
            "online.updates_per_step=0.25",
            "online.log_every=64",
            "online.checkpoint_every=128",
            "online.steps_per_call=8",
        ],
    )
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    before = seeded_networks(config.model_config(), 7)
    save_networks(before, run / "models.pt", {"policy": True})
    stats = []
    train_online_on_ray(
        cluster.address, run, config, torch.device("cpu"), progress=False, stats_out=stats
    )
    saved = torch.load(run / "models.pt", weights_only=False)
    assert saved["trained"] == {"policy": True, "critic": True, "classifier": True}
    old = before.state_dict()
    new = saved["state"]
    assert not all(torch.equal(old[k], new[k]) for k in old if k.startswith("critic."))
    assert all(torch.equal(old[k], new[k]) for k in old if k.startswith(("policy.", "sampler.")))
    assert_every_item_ran_once(stats[0])
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert records and max(r["step"] for r in records) >= 256
    assert any("critic_loss" in r for r in records)
    ckpt = torch.load(run / "checkpoints" / "online.pt", weights_only=False)
    assert ckpt["env_steps"] >= 256 and ckpt["updates"] > 0


def test_a_node_killed_mid_collection_costs_only_its_chunks(cluster, tmp_path):
    from hcg.distributed.collect import collect_on_ray

    out = tmp_path / "ray"
    result: dict = {}

    def run() -> None:
        try:
            result["writer"] = collect_on_ray(
                cluster.address,
                out,
                scenes=64,
                seed=5000,
                options=OPTIONS,
                rollout=ROLLOUT,
                envs=2,
                seeds_per_call=4,
                progress=False,
            )
        except BaseException as e:  # noqa: BLE001 - handed to the test thread
            result["error"] = e

    worker = threading.Thread(target=run)
    worker.start()
    # Kill node 2 once both nodes have work in flight and a first chunk is written.
    deadline = time.monotonic() + 120
    while len(read_index(out)) < 4 and worker.is_alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(read_index(out)) < 64, "finished before the kill: make the collection longer"
    cluster.kill(1)
    killed = time.monotonic()
    worker.join(timeout=300)
    assert not worker.is_alive() and "error" not in result, result.get("error")
    stats = result["writer"].stats
    assert seed_counts(out) == Counter(range(5000, 5064))  # every seed, once
    assert stats.actors_lost >= 1 and stats.reissued >= 1, stats
    print(f"collection finished {time.monotonic() - killed:.1f} s after the kill: {stats.events}")
