"""What produced an evaluation, recorded in every ``results.json`` (``provenance``): the code
(the checkout's commit and whether it had uncommitted changes, the client's version), the
config (its SHA-256 and the settings closed-loop outcomes depend on: ``eval.envs``,
``eval.groups``, torch's threads, the device), the server (its version, MuJoCo's, its threads,
the expert's planning budget) and the machine (CPU model, cores, Python, numpy and torch
versions, host, date). A folder's rows may come from several calls (``eval``, then
``eval-policy`` into the same folder): each call appends its own to ``OUT/provenance.jsonl``
with the episodes it played per row, and ``results.json`` holds them all
(``provenance_history``). docs/evaluation.md#what-reproduces says which of these a result's
bits depend on."""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import platform
import subprocess
from pathlib import Path

import numpy as np

import hcg
from hcg.config import TrainConfig

CHECKOUT = Path(hcg.__file__).resolve().parents[2]


def cpu_model() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo; else platform's guess)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def git_state(root: Path = CHECKOUT) -> dict:
    """``{"commit", "dirty"}`` of the checkout the package runs from (None outside git)."""

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(
                ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10
            )
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": bool(status) if status is not None else None}


def config_digest(config: TrainConfig) -> str:
    text = json.dumps(config.to_dict(), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def server_facts(info) -> dict:
    """The server's side from its GetServerInfoResponse (None: not asked)."""
    if info is None:
        return {}
    out = {
        "server_version": info.server_version,
        "api_version": info.api_version,
        "mujoco_version": info.mujoco_version,
        "server_threads": info.threads,
        "capabilities": list(info.capabilities),
    }
    for key in ("planning_iterations", "control_period_s"):
        if hasattr(info, key):
            out[key] = getattr(info, key)
    return out


def provenance(config: TrainConfig, device: str, server_info=None) -> dict:
    """Everything ``results.json`` records of what produced it."""
    try:
        import torch

        torch_facts = {"torch": torch.__version__, "torch_threads": torch.get_num_threads()}
    except ModuleNotFoundError:
        torch_facts = {"torch": None, "torch_threads": None}
    return {
        **git_state(),
        "hcg_version": hcg.__version__,
        "preset": config.preset,
        "config_sha256": config_digest(config),
        "eval_envs": config.eval.envs,
        "eval_groups": config.eval.groups,
        "eval_threads": config.eval.threads,
        "device": str(device),
        **torch_facts,
        **server_facts(server_info),
        "numpy": np.__version__,
        "python": platform.python_version(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "host": platform.node(),
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
