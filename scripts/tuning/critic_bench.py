"""A tuning bench for the online phase: copies a finished run's networks into a new folder,
resets the critic (with its target) and the option classifier to fresh weights, and trains them
online again under ``--set`` overrides (``online.*``), everything else frozen as in the story.
The new folder is a run that ``scripts/tuning/sampler_gap.py`` and ``hcg eval --sets
validation`` can score. Updates cost most: about 4 minutes per 1000 on 2 cores (cpu-small's
325 take under 2 minutes with the acting); the test sets are never touched.

    .venv/bin/python scripts/tuning/critic_bench.py ADDR --run RUN --out /tmp/critic/u2 \
        --set online.updates_per_step=2
    .venv/bin/python scripts/tuning/sampler_gap.py ADDR --run /tmp/critic/u2 \
        --rows critic_8,prior_1,critic_worst_8
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import torch
from trained_run import load_trained_run  # this folder's

from hcg.train.networks import save_networks, seeded_networks
from hcg.train.online import train_online

RESET = ("critic", "critic_target", "classifier")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("address")
    p.add_argument("--run", required=True, help="a finished run (models.pt, config.json)")
    p.add_argument("--out", required=True, help="a new folder for this setting")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = p.parse_args()
    run, out = Path(args.run), Path(args.out)
    if (out / "models.pt").exists():
        raise SystemExit(f"{out} already holds networks; pick a new folder")
    config, nets, trained = load_trained_run(run, "policy", args.set)
    fresh = seeded_networks(config.model_config(), config.seed)
    for name in RESET:
        getattr(nets, name).load_state_dict(getattr(fresh, name).state_dict())
    trained = {k: v for k, v in trained.items() if k not in ("critic", "classifier")}
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    config.save(out / "config.json")
    save_networks(nets, out / "models.pt", trained)
    for extra in ("data",):  # what the eval's diversity plots may read; links, not copies
        if (run / extra).exists() and not (out / extra).exists():
            (out / extra).symlink_to((run / extra).resolve())
    started = time.perf_counter()
    train_online(args.address, out, config, torch.device("cpu"))
    print(f"online phase: {time.perf_counter() - started:.0f} s; networks in {out / 'models.pt'}")
    shutil.rmtree(out / "checkpoints", ignore_errors=True)


if __name__ == "__main__":
    main()
