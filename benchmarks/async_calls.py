"""What one call costs beyond the simulation: a Step, a StepStream step, and an asynchronous
SendStep + RecvStep pair of a one-env pool, beside GetServerInfo (a call with no work at all).

Each row is the median over `--calls` calls of the wall time the client saw and, for the calls
that step, that less the env step's own time (the median `server_time_s` of the Step rows:
simulation and packing), which is the call's overhead (protobuf, gRPC and HTTP/2 both ways,
Python). A server is started here on a free loopback port with one simulation thread.

    .venv/bin/python benchmarks/async_calls.py --calls 200
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

import hcg
from hcg import launcher

BINARY = os.environ.get("HCG_SERVER_BIN", str(launcher.CHECKOUT_BINARY))
OPTIONS = {"max_obstacles": 2}


def timed(call, calls: int) -> tuple[float, float]:
    """Median wall seconds of `call()` and median of the server_time_s it returns."""
    walls, servers = [], []
    for _ in range(calls):
        t = time.perf_counter()
        server_s = call()
        walls.append(time.perf_counter() - t)
        servers.append(server_s)
    return float(np.median(walls)), float(np.median(servers))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--calls", type=int, default=200)
    args = p.parse_args()
    zero = np.zeros((1, 6), np.float32)
    with launcher.Server("--threads", "1", binary=BINARY) as server:
        client = hcg.Client(server.address)
        pool = client.create_pool(1, seed=0, **OPTIONS).pool_id
        client.reset(pool)
        stream = client.stream()
        for _ in range(10):  # a new GL context's first frames are slow
            client.step(pool, zero)

        def send_recv() -> float:
            client.send(pool, zero)
            return client.recv(pool).server_time_s

        rows = [
            ("GetServerInfo", timed(lambda: (client.info(), 0.0)[1], args.calls)),
            ("Step (1 env)", timed(lambda: client.step(pool, zero).server_time_s, args.calls)),
            (
                "StepStream step (1 env)",
                timed(lambda: stream.step(pool, zero).server_time_s, args.calls),
            ),
            ("SendStep + RecvStep (1 env)", timed(send_recv, args.calls)),
        ]
        stream.close()
        client.close_pool(pool)
        client.close()
    step_s = rows[1][1][1]
    print(
        f"Per-call cost through the service, median of {args.calls} calls, one simulation "
        f"thread ({platform.machine()}); one env step takes {1e3 * step_s:.3f} ms in the server:"
    )
    print("| call | wall ms | overhead ms (wall less the env step) |")
    print("|---|---:|---:|")
    for name, (wall, _) in rows:
        work = 0.0 if name == "GetServerInfo" else step_s
        print(f"| {name} | {1e3 * wall:.3f} | {1e3 * (wall - work):.3f} |")


if __name__ == "__main__":
    main()
