"""Stopping: SIGTERM right after pools were closed exits 0 every time (the pools' teardown,
which frees OSMesa contexts on the simulation threads, is waited for before the exit)."""

from __future__ import annotations

import numpy as np

import hcg

TRIALS = 20


def test_sigterm_right_after_pools_close_exits_0_every_time(start_server):
    codes = []
    for trial in range(TRIALS):
        server = start_server("--threads", "2")
        with hcg.Client(server.address) as client:
            pools = [client.create_pool(2, seed=trial, image_size=96).pool_id for _ in range(2)]
            for p in pools:
                client.reset(p)
                client.step(p, np.zeros((2, 6), np.float32))
            for p in pools:
                client.close_pool(p)
            # The teardown jobs ClosePool started are still running.
            codes.append(server.stop(timeout_s=30))
        log = server.log_text()
        assert codes[-1] != 0 or "all pools freed" in log, log
    assert codes == [0] * TRIALS, codes
