"""Freezing the protocol's expert-solved scenes: the ``open_loop_expert`` row (``protocol.
SOLVER_ROW``, planned once from the true state with the server's iteration-bounded planner, so
the same on any machine) on every set at the protocol's standard sizes (a set that plays
another's scenes, ``protocol.frozen_sets``, has that set's); the seeds it solves
are written to the lock with the protocol's version (``python -m hcg protocol --freeze``)."""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

from hcg.agent.agent import agent_rows
from hcg.eval import protocol
from hcg.eval.evaluate import evaluate_rows
from hcg.eval.provenance import git_state
from hcg.eval.report import read_episodes
from hcg.runtime import pick_device


def freeze_expert_solved(address: str, progress: bool = True) -> dict:
    """Runs the solver row on every set against ``address`` and writes the lock."""
    config = protocol.standard_config()
    config.eval = dataclasses.replace(config.eval, video_episodes=0)
    with tempfile.TemporaryDirectory() as out:
        results = evaluate_rows(
            address,
            config,
            agent_rows(None, None, config, pick_device("cpu")),
            out,
            sets=protocol.frozen_sets(),
            rows=[protocol.SOLVER_ROW],
            progress=progress,
            title="Expert-solved scenes",
        )
        solved = {}
        for name in protocol.frozen_sets():
            episodes = read_episodes(Path(out) / name / "episodes.jsonl")
            solved[name] = sorted(
                seed
                for (row, seed), ep in episodes.items()
                if row == protocol.SOLVER_ROW and ep["success"] >= 0.5
            )
    facts = results["provenance"]
    solved_by = {
        "row": protocol.SOLVER_ROW,
        "planning_iterations": facts.get("planning_iterations"),
        "server_version": facts.get("server_version"),
        "mujoco_version": facts.get("mujoco_version"),
        "commit": git_state()["commit"],
        "episodes": {name: s["rows"][0]["episodes"] for name, s in results["sets"].items()},
    }
    return protocol.write_lock(solved, solved_by)
