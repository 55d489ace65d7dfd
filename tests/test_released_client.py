"""Today's released client against this server: Python stubs generated from the last released
contract (releases/proto/v0.4.0, with the grpcio-tools the package builds its own stubs with)
drive the server through GetServerInfo, CreatePool, Reset, Step, Plan and ClosePool, in a
process that never imports this checkout's ``hcg``. The fields added since (the joint ranges
and control period of GetServerInfo, ...) reach it as unknown fields and change nothing: its
observations are the current client's, bit for bit."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

import hcg

ROOT = Path(__file__).resolve().parents[1]
RELEASE = ROOT / "releases" / "proto" / "v0.4.0"
OPTIONS = {"num_points": 128, "max_obstacles": 2}
SEED, SCENES = 7, [3, 4]
ACTION = [0.0, 0.0, 0.02, 0.0, 0.0, 0.05]
STEPS = 3

# Runs in a fresh interpreter whose `hcg` is only the released stubs (sys.path[0]).
OLD_CLIENT = """
import hashlib, json, sys
import grpc
import numpy as np
from google.protobuf.unknown_fields import UnknownFieldSet
from hcg.v1 import sim_pb2 as pb, sim_pb2_grpc

assert pb.__file__.startswith(sys.argv[1]), pb.__file__
address, options, seed, scenes, action, steps = json.loads(sys.argv[2])
DTYPES = {pb.DTYPE_FLOAT32: np.float32, pb.DTYPE_UINT32: np.uint32, pb.DTYPE_FLOAT64: np.float64}


def array(t):
    return np.frombuffer(t.data, DTYPES[t.dtype]).reshape(tuple(t.shape))


def digest(reply):
    o = reply.observation
    tensors = (o.points, o.joints, o.remaining)
    return [hashlib.sha256(array(t).tobytes()).hexdigest() for t in tensors]


with grpc.insecure_channel(address) as channel:
    stub = sim_pb2_grpc.SimulatorServiceStub(channel)
    info = stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=60)
    created = stub.CreatePool(
        pb.CreatePoolRequest(num_envs=len(scenes), seed=seed, options=pb.PoolOptions(**options)),
        timeout=120,
    )
    replies = [stub.Reset(pb.ResetRequest(pool_id=created.pool_id, seeds=scenes), timeout=60)]
    actions = np.tile(np.array(action, np.float32), (len(scenes), 1))
    tensor = pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=list(actions.shape), data=actions.tobytes())
    for _ in range(steps):
        step = pb.StepRequest(pool_id=created.pool_id, actions=tensor)
        replies.append(stub.Step(step, timeout=60))
    plan = stub.Plan(pb.PlanRequest(pool_id=created.pool_id, env_ids=[0]), timeout=120).plans[0]
    stub.ClosePool(pb.ClosePoolRequest(pool_id=created.pool_id), timeout=60)
print(json.dumps({
    "server_version": info.server_version,
    "capabilities": list(info.capabilities),
    "horizon": info.default_options.horizon,
    "unknown_fields": sorted({f.field_number for f in UnknownFieldSet(info)}),
    "num_points": created.options.num_points,
    "remaining_shape": list(replies[0].observation.remaining.shape),
    "steps": [digest(r) for r in replies],
    "plan": [plan.env_id, plan.found, list(array(plan.actions).shape) if plan.found else None],
}))
"""


def stubs_of_the_release(out: Path) -> Path:
    from grpc_tools import protoc

    include = Path(protoc.__file__).parent / "_proto"
    out.mkdir(parents=True)
    args = [
        "grpc_tools.protoc",
        f"-I{RELEASE}",
        f"-I{include}",
        f"--python_out={out}",
        f"--grpc_python_out={out}",
        str(RELEASE / "hcg" / "v1" / "sim.proto"),
    ]
    assert protoc.main(args) == 0, "protoc failed on the released proto"
    for package in (out / "hcg", out / "hcg" / "v1"):
        (package / "__init__.py").touch()
    return out


def sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def test_the_released_client_drives_this_server(server, tmp_path):
    out = stubs_of_the_release(tmp_path / "stubs")
    argument = json.dumps([server.address, OPTIONS, SEED, SCENES, ACTION, STEPS])
    env = {**os.environ, "PYTHONPATH": str(out)}
    run = subprocess.run(
        [sys.executable, "-c", OLD_CLIENT, str(out), argument],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr
    old = json.loads(run.stdout)

    client = hcg.Client(server.address)
    try:
        info = client.info()
        assert old["server_version"] == info.server_version
        assert old["capabilities"] == list(info.capabilities)
        assert old["horizon"] == info.default_options.horizon
        # The fields the release lacks reach the old client as unknown fields, ignored:
        # max_sessions (24, since 0.5.0; sessions_open, 23, is 0 here and so not sent).
        assert info.max_sessions > 0
        assert 24 in old["unknown_fields"], old["unknown_fields"]
        assert old["num_points"] == OPTIONS["num_points"]
        assert old["remaining_shape"] == [len(SCENES)]  # the wire keeps (B,)
        # The same pool and actions through this checkout's client: the same bytes.
        created = client.create_pool(len(SCENES), seed=SEED, **OPTIONS)
        batches = [client.reset(created.pool_id, seeds=SCENES)]
        actions = np.tile(np.array(ACTION, np.float32), (len(SCENES), 1))
        for _ in range(STEPS):
            batches.append(client.step(created.pool_id, actions))
        client.close_pool(created.pool_id)
        new = [[sha(b.points), sha(b.joints), sha(b.remaining)] for b in batches]
        assert old["steps"] == new
        env_id, found, shape = old["plan"]
        assert env_id == 0 and isinstance(found, bool)
        assert shape is None or (len(shape) == 2 and shape[1] == 6)
    finally:
        client.close()
