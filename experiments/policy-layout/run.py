"""A quick tuning bench for the plan-conditioned policy: copies a finished run's networks into a
new folder and fine-tunes the policy (with its plan encoder and sampler) once more on the run's
own clutter data and DAgger rounds, under ``--set`` overrides, for ``dagger.finetune_steps``
steps, as one more DAgger round would but without new data. The new folder is a run that
``python -m hcg diagnose imitation-gap`` and ``hcg eval --sets validation`` can score. About 5
minutes on 2 cores; the test sets are never touched.

With ``--scratch STEPS`` it trains fresh networks instead (the ``policy`` phase alone, STEPS
steps, on the same data): the bench for changes to the networks' layout, which a copied
``models.pt`` cannot take. About 12 minutes for 4000 steps on an idle core.

    .venv/bin/python experiments/policy-layout/run.py --run RUN --out /tmp/tune/base
    .venv/bin/python experiments/policy-layout/run.py --run RUN --out /tmp/tune/rot \
        --set offline.rotation_weight=0.1
    .venv/bin/python -m hcg diagnose imitation-gap ADDR --run /tmp/tune/rot
    .venv/bin/python experiments/policy-layout/run.py --run RUN --out /tmp/tune/old \
        --scratch 4000 \
        --set 'model_options={"plan_poses": false, "policy_odometry": false}'
    .venv/bin/python -m hcg eval ADDR --run /tmp/tune/old --sets validation --rows expert_plan
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import torch

from hcg import config as cfg
from hcg.train.offline import train_offline

PHASE = "policy@bench"  # a fine-tune phase no story trains, so the copied flags leave it to do


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="a finished run (models.pt, config.json, data/)")
    p.add_argument("--out", required=True, help="a new folder for this setting")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument(
        "--scratch",
        type=int,
        metavar="STEPS",
        help="train fresh networks' policy phase for STEPS steps instead of fine-tuning",
    )
    args = p.parse_args()
    run, out = Path(args.run), Path(args.out)
    if (out / "models.pt").exists():
        raise SystemExit(f"{out} already holds networks; pick a new folder")
    extra = [f"offline.policy_steps={args.scratch}"] if args.scratch else []
    config = cfg.load(run / "config.json", args.set + extra)
    data = [run / "data" / "clutter", *sorted((run / "data").glob("dagger_clutter_r*"))]
    missing = [str(d) for d in data if not d.is_dir()]
    if missing:
        raise SystemExit(f"{run}: no such dataset folder(s): {missing}")
    out.mkdir(parents=True, exist_ok=True)
    config.save(out / "config.json")
    if not args.scratch:
        shutil.copy(run / "models.pt", out / "models.pt")
    torch.set_num_threads(max(1, config.threads))
    started = time.perf_counter()
    phases = ("policy",) if args.scratch else (PHASE,)
    train_offline(out, config, data, None, torch.device("cpu"), phases=phases)
    done = "trained from scratch" if args.scratch else "fine-tuned"
    print(f"{done} on {len(data)} folder(s) in {time.perf_counter() - started:.0f} s: {out}")


if __name__ == "__main__":
    main()
