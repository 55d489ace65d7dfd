"""``python -m hcg story``'s pipeline: collect the expert datasets, train offline with DAgger,
train online and evaluate, all on one server into one run folder, resumable stage by stage
(each stage skips what the folder already holds); the seconds each stage took add up in
``RUN/timings.json``. Each stage's start (with what it resumes from) and end (with its
seconds) are logged as ``== NAME: ...`` lines (``hcg.stagelog``). Needs the train extra (torch).

A server that goes away under a stage is waited for (``reconnect_s``: the story's clients get
``HCG_RECONNECT_S``); one that comes back without the stage's pools (it restarted: the client's
``ServerRestarted``) has the stage run again from its last checkpointed unit, on new pools
seeded per unit as a resumed run's, at most ``restarts`` times per stage, each logged as an
``== NAME: the server restarted ...`` line (docs/training.md#surviving-a-server-restart)."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import torch

from hcg import seeds
from hcg.client.errors import ServerRestarted
from hcg.config import TrainConfig
from hcg.data.collect import collect
from hcg.data.files import atomic_write
from hcg.eval.evaluate import evaluate
from hcg.runtime import rng_state, set_rng_state
from hcg.stagelog import resume_note, stage_ended, stage_started
from hcg.train.dagger import train_with_dagger
from hcg.train.online import train_online

# Seconds a story's client waits for a server that went away, unless HCG_RECONNECT_S says.
RECONNECT_S = 120.0
# Times a stage is run again after the server restarted under it.
RESTARTS = 3


def run_story(
    address: str,
    run: str | Path,
    config: TrainConfig,
    device: torch.device,
    progress: bool,
    *,
    reconnect_s: float | None = None,
    restarts: int = RESTARTS,
) -> dict[str, float]:
    """Every stage of the pipeline in ``run``; returns the seconds per stage so far.
    ``reconnect_s``: how long its clients wait for a lost server (default ``HCG_RECONNECT_S``,
    else ``RECONNECT_S``; 0 fails at once); ``restarts``: how many times a stage is run again
    after the server restarted under it (0: the ServerRestarted goes up)."""
    if restarts < 0:
        raise ValueError(f"restarts must be >= 0, got {restarts}")
    if reconnect_s is None:
        reconnect_s = float(os.environ.get("HCG_RECONNECT_S") or RECONNECT_S)
    saved = os.environ.get("HCG_RECONNECT_S")
    os.environ["HCG_RECONNECT_S"] = str(reconnect_s)  # every client the stages open
    try:
        return _run_story(address, Path(run), config, device, progress, restarts)
    finally:
        if saved is None:
            os.environ.pop("HCG_RECONNECT_S", None)
        else:
            os.environ["HCG_RECONNECT_S"] = saved


def _run_story(
    address: str, run: Path, config: TrainConfig, device: torch.device, progress, restarts: int
) -> dict[str, float]:
    timings_path = run / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.exists() else {}
    c = config.collect
    # No budget: the server's iteration-bounded expert, the same demonstrations on any machine.
    rollout = {"perturb_probability": c.perturb, "noise_seed": config.seed}
    if c.probe_grasps:
        rollout["probe_grasps"] = True

    wanted = {"clutter": c.clutter_scenes, "single": c.single_scenes}

    def stage(name: str, fn: Callable[[], object]) -> None:
        """Runs one stage, logging its start (what it resumes from) and end (its seconds)."""
        print(stage_started(name, resume_note(run, name, wanted)), flush=True)
        started = time.perf_counter()
        rng = rng_state()
        for attempt in range(restarts + 1):
            try:
                if attempt:
                    # As the first try began: the work it lost drew from these too.
                    set_rng_state(rng)
                fn()
                break
            except ServerRestarted as e:
                if attempt == restarts:
                    print(f"== {name}: the server restarted; {restarts} re-runs spent", flush=True)
                    raise
                note = resume_note(run, name, wanted)
                print(
                    f"== {name}: the server restarted ({e.method}: {e.code.name}); "
                    f"re-run {attempt + 1} of {restarts} on new pools; resumes from: {note}",
                    flush=True,
                )
        took = time.perf_counter() - started
        print(stage_ended(name, took), flush=True)
        timings[name] = timings.get(name, 0.0) + took
        atomic_write(timings_path, json.dumps(timings, indent=2) + "\n")

    clutter, single = run / "data" / "clutter", run / "data" / "single"
    stage(
        "collect",
        lambda: (
            collect(
                address,
                clutter,
                scenes=c.clutter_scenes,
                seed=seeds.CLUTTER_DATA,
                options=config.scene_options(),
                rollout=rollout,
                envs=c.envs,
                progress=progress,
                desc="collect clutter",
            ),
            collect(
                address,
                single,
                scenes=c.single_scenes,
                seed=seeds.SINGLE_DATA,
                options=config.scene_options(single=True),
                rollout=rollout,
                envs=c.envs,
                progress=progress,
                desc="collect single",
            ),
        ),
    )
    train_with_dagger(address, run, config, clutter, single, device, progress, stage)
    stage(
        "train online",
        lambda: train_online(address, run, config, device, progress, expert_data=clutter),
    )
    stage("eval", lambda: evaluate(address, run, config, device, progress=progress))
    return timings
