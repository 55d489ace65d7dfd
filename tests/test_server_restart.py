"""Surviving a server restart: a client with ``reconnect_s`` waits for a server that went away
and goes on once it answers on the same address, or fails past the bound naming the address and
the wait; a pool the restarted server does not know is ``ServerRestarted``, never retried;
``hcg.launcher``'s supervisor starts a dead server again on the port the first start bound; and
a tiny story whose server is SIGKILLed four times under the supervisor (in collection, in the
policy's DAgger round, in BC's own round, in the evaluation) finishes with the datasets,
models, evaluation episodes and success counts of an undisturbed one."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import BINARY
from test_progress_logs import TINY_STORY  # noqa: E402  (the same tiny story)

import hcg
from hcg import launcher
from hcg.client.errors import ServerRestarted
from hcg.data.dataset import ExpertDataset

POOL = {"max_obstacles": 1, "num_points": 64}
# Two scenes per evaluation set (the tiny story has one): its episodes say more.
STORY = [*TINY_STORY, "eval.scenes_per_count=2", "eval.validation_scenes_per_count=2"]


def kill(server: launcher.Server) -> None:
    server.proc.send_signal(signal.SIGKILL)
    server.stop()  # reaps it; a killed server's status is -9


def test_a_call_waits_for_a_server_restarted_on_its_port_and_a_lost_pool_is_an_error():
    first = launcher.Server("--threads", "1", binary=BINARY)
    client = hcg.Client(first.address, reconnect_s=30)
    pool = client.create_pool(1, seed=3, **POOL).pool_id
    scene = client.reset(pool, seeds=[5])
    kill(first)
    restarted: list[launcher.Server] = []

    def start_again() -> None:
        restarted.append(launcher.Server("--threads", "1", binary=BINARY, address=first.address))

    timer = threading.Timer(1.5, start_again)
    timer.start()
    try:
        began = time.monotonic()
        assert client.info().server_version  # waits for the restarted server
        waited = time.monotonic() - began
        assert 1.5 <= waited < 20, waited
        # The restarted server has no such pool: a clear error, not a retried call.
        with pytest.raises(ServerRestarted, match=f"no longer has {pool}") as lost:
            client.step(pool, np.zeros((1, 6), np.float32))
        assert isinstance(lost.value, hcg.HcgError) and lost.value.code.name == "NOT_FOUND"
        client.close_pool(pool)  # gone already: nothing to close, no error
        # A pool it never made stays a plain NOT_FOUND (a mistyped id is not a restart).
        with pytest.raises(hcg.HcgError) as unknown:
            client.reset("pool-" + "0" * 32)
        assert type(unknown.value) is hcg.HcgError and unknown.value.code.name == "NOT_FOUND"
        # New pools with explicit seeds go on as on the first server.
        again = client.create_pool(1, seed=3, **POOL).pool_id
        assert np.array_equal(client.reset(again, seeds=[5]).points, scene.points)
        client.close()
    finally:
        timer.join()
        for s in restarted:
            s.stop(expect=0)


def test_a_session_the_restarted_server_does_not_know_is_server_restarted():
    sup = launcher.Supervisor("--threads", "1", binary=BINARY, restarts=1, announce=print)
    try:
        client = hcg.Client(sup.address, session=True, reconnect_s=30)
        pool = client.create_pool(1, seed=0, **POOL).pool_id
        client.reset(pool, seeds=[1])
        sup.server.proc.send_signal(signal.SIGKILL)
        with pytest.raises(ServerRestarted, match="no longer knows this client's session") as e:
            client.reset(pool, seeds=[1])  # waits for the restart, then meets the new server
        assert e.value.code.name == "UNAUTHENTICATED" and sup.restarted == 1
        client.close()
    finally:
        sup.stop()


def test_a_server_gone_past_the_bound_fails_naming_its_address_and_the_wait():
    server = launcher.Server("--threads", "1", binary=BINARY)
    waiting = hcg.Client(server.address, reconnect_s=1.5)
    failing = hcg.Client(server.address)  # reconnect_s 0 (no HCG_RECONNECT_S): at once
    pool = waiting.create_pool(1, seed=0, **POOL).pool_id
    kill(server)
    began = time.monotonic()
    with pytest.raises(hcg.HcgError) as gone:
        waiting.reset(pool, seeds=[1])
    took = time.monotonic() - began
    assert 1.5 <= took < 8, took
    assert type(gone.value) is hcg.HcgError and gone.value.code.name == "UNAVAILABLE"
    assert re.search(
        rf"no HCG server answered at {re.escape(server.address)} for 1\.[5-9] s after Reset",
        gone.value.message,
    ), gone.value.message
    assert "reconnect_s=1.5" in gone.value.message
    began = time.monotonic()
    with pytest.raises(hcg.HcgError, match="UNAVAILABLE"):
        failing.info()
    assert time.monotonic() - began < 1.0
    waiting.close()
    failing.close()


def test_the_supervisor_restarts_a_dead_server_on_the_same_port_a_bounded_number_of_times():
    said: list[str] = []
    sup = launcher.Supervisor("--threads", "1", binary=BINARY, restarts=1, announce=said.append)
    address, first = sup.address, sup.server
    assert not address.endswith(":0")
    first.proc.send_signal(signal.SIGKILL)
    deadline = time.monotonic() + 30
    while sup.restarted < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert sup.restarted == 1 and sup.server is not first and sup.server.address == address
    assert hcg.Client(address).info().server_version
    sup.server.proc.send_signal(signal.SIGKILL)  # the second death: none left
    while len(sup.exits) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert sup.exits == [-9, -9] and sup.restarted == 1, (sup.exits, said)
    assert "restarted on the same address" in said[0] and "not restarted" in said[1], said
    assert sup.stop() == -9


class Story:
    """``python -m hcg.launcher --restarts N -- python -m hcg story ...`` with its output (the
    story's and the launcher's) collected line by line."""

    def __init__(self, run: Path, log: Path, restarts: int):
        cmd = [sys.executable, "-m", "hcg.launcher", "--binary", str(BINARY), "--log", str(log)]
        cmd += ["--server-arg=--threads", "--server-arg=2", "--restarts", str(restarts), "--"]
        cmd += [sys.executable, "-m", "hcg", "story", "{address}", "--out", str(run)]
        cmd += ["--config", "cpu-small", "--device", "cpu", "--quiet"]
        cmd += [x for s in STORY for x in ("--set", s)]
        self.log = log
        self.lines: list[str] = []
        env = {**os.environ, "HCG_PROGRESS_INTERVAL_S": "3600"}
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def text(self) -> str:
        return "\n".join(self.lines)

    def server_pid(self) -> int:
        """The pid of the server running now (the launcher names each start)."""
        return int(re.findall(r"\(pid (\d+)", self.text())[-1])

    def wait(self, found, what: str, timeout_s: float = 300) -> None:
        deadline = time.monotonic() + timeout_s
        while not found():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"no {what}: exit {self.proc.poll()}\n" + self.text()[-4000:])
            time.sleep(0.02)

    def server_log(self) -> str:
        return self.log.read_text() if self.log.exists() else ""

    def kill_server_at(self, text: str, after: str | None = None) -> None:
        """SIGKILLs the server once its log shows ``text`` (after the story printed ``after``,
        and past what the log held then), then waits for the launcher's restart."""
        if after is not None:
            self.wait(lambda: after in self.text(), repr(after))
        start = len(self.server_log())
        self.wait(lambda: text in self.server_log()[start:], f"{text!r} in the server's log")
        restarts = self.text().count("restarted on the same address")
        os.kill(self.server_pid(), signal.SIGKILL)
        self.wait(
            lambda: self.text().count("restarted on the same address") > restarts,
            "restart",
            timeout_s=60,
        )

    def finish(self, timeout_s: float = 600) -> str:
        code = self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=10)
        self.proc.stdout.close()
        assert code == 0, self.text()[-6000:]
        return self.text()


def episodes_of(root: Path) -> dict[int, dict]:
    """A dataset's episodes by scene seed: their arrays and index entries (less where they lie
    in the chunks and the planner's seconds)."""
    data = ExpertDataset(root)
    out = {}
    for i, entry in enumerate(data.index):
        ep = data.episode(i)
        facts = {k: v for k, v in entry.items() if k not in ("chunk", "start", "planning_time_s")}
        out[entry["scene_seed"]] = {"index": facts, **ep}
    return out


def same_episodes(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for s in a:
        if a[s].keys() != b[s].keys():
            return False
        for k in a[s]:
            if isinstance(a[s][k], np.ndarray):
                if not np.array_equal(a[s][k], b[s][k]):
                    return False
            elif a[s][k] != b[s][k]:
                return False
    return True


def eval_episodes(run: Path, name: str) -> list[dict]:
    """An evaluation set's episodes less their timings, in a fixed order."""
    rows = [json.loads(line) for line in (run / "eval" / name / "episodes.jsonl").open()]
    rows = [{k: v for k, v in r.items() if not k.endswith(("_ms", "_s"))} for r in rows]
    return sorted(rows, key=lambda r: (r["mode"], r["seed"], r["run"]))


def success_counts(run: Path) -> dict:
    results = json.loads((run / "eval" / "results.json").read_text())
    return {
        name: {row["key"]: (row["episodes"], row["success"]["count"]) for row in s["rows"]}
        for name, s in results["sets"].items()
    }


def model_tensors(run: Path) -> dict:
    import torch

    return torch.load(run / "models.pt", map_location="cpu", weights_only=True)["state"]


@pytest.mark.timeout(900)
def test_a_tiny_story_survives_four_server_kills_with_an_undisturbed_storys_results(tmp_path):
    plain, killed = tmp_path / "plain", tmp_path / "killed"
    undisturbed = Story(plain, tmp_path / "plain-server.log", restarts=0)
    undisturbed.finish()

    story = Story(killed, tmp_path / "killed-server.log", restarts=4)
    # In collection: the first Rollout in flight.
    story.kill_server_at("rollout started")
    # In the DAgger round, as its pool is made; in the evaluation, as its first pool is made.
    story.kill_server_at("pool created", after="== dagger: started")
    # In BC's own DAgger round, as its pool is made.
    story.kill_server_at("pool created", after="== train bc: started")
    story.kill_server_at("pool created", after="== eval: started")
    text = story.finish()
    assert text.count("restarted on the same address") == 4, text[-4000:]
    reruns = re.findall(r"^== (.+?): the server restarted \(.*re-run 1 of 3", text, re.M)
    assert reruns, text[-6000:]  # at least one stage met a lost pool (the others waited)
    print("\n".join(line for line in text.splitlines() if "restarted" in line))

    for name in ("clutter", "single", "dagger_clutter_r1", "dagger_bc_r1"):
        a, b = episodes_of(plain / "data" / name), episodes_of(killed / "data" / name)
        assert len(a) > 0 and same_episodes(a, b), name
    for name in ("validation", "test", "household"):
        assert eval_episodes(plain, name) == eval_episodes(killed, name), name
    assert success_counts(plain) == success_counts(killed)
    a, b = model_tensors(plain), model_tensors(killed)
    assert a.keys() == b.keys() and all(a[k].equal(b[k]) for k in a), [
        k for k in a if not a[k].equal(b.get(k, a[k] + 1))
    ]
