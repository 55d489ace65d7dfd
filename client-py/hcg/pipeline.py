"""``python -m hcg story``'s pipeline: collect the expert datasets, train offline with DAgger,
train online and evaluate, all on one server into one run folder, resumable stage by stage
(each stage skips what the folder already holds); the seconds each stage took add up in
``RUN/timings.json``. Each stage's start (with what it resumes from) and end (with its
seconds) are logged as ``== NAME: ...`` lines (``hcg.stagelog``). Needs the train extra (torch)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import torch

from hcg import seeds
from hcg.config import TrainConfig
from hcg.data.collect import collect
from hcg.data.files import atomic_write
from hcg.eval.evaluate import evaluate
from hcg.stagelog import resume_note, stage_ended, stage_started
from hcg.train.dagger import train_with_dagger
from hcg.train.online import train_online


def run_story(
    address: str, run: str | Path, config: TrainConfig, device: torch.device, progress: bool
) -> dict[str, float]:
    """Every stage of the pipeline in ``run``; returns the seconds per stage so far."""
    run = Path(run)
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
        fn()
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
    stage("train online", lambda: train_online(address, run, config, device, progress))
    stage("eval", lambda: evaluate(address, run, config, device, progress=progress))
    return timings
