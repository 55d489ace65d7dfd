"""A quick tuning bench for the low-level imitation: trains only the single-object policy on a
run's single-object data and scores it on obstacle-free *validation* scenes (train-split
objects, seeds no training data uses), beside the expert on the same scenes. One setting takes
about two minutes on 2 cores, so learning rates and step counts can be compared before a
whole story is spent on them. The test sets are never touched.

    .venv/bin/python experiments/single-policy-lr/run.py ADDR --data RUN/data/single \
        --out /tmp/tune/base --set offline.lr=0.0003 --set offline.encoder_lr=0.001
    .venv/bin/python experiments/single-policy-lr/run.py ADDR --data RUN/data/single \
        --out /tmp/tune/lr
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from hcg import config as cfg
from hcg.eval.evaluate import evaluate
from hcg.train.offline import train_offline


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("address")
    p.add_argument("--data", action="append", required=True, help="single-object dataset(s)")
    p.add_argument("--out", required=True, help="a new folder for this setting")
    p.add_argument("--config", default="cpu-small")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--scenes", type=int, default=40, help="obstacle-free validation scenes")
    args = p.parse_args()
    scoring = [
        "eval.obstacle_counts=[0]",
        f"eval.validation_scenes_per_count={args.scenes}",
        "eval.validation_runs=1",
        'eval.validation_rows=["single","open_loop_expert"]',
        "eval.video_episodes=0",
    ]
    config = cfg.load(args.config, args.set + scoring)
    torch.set_num_threads(max(1, config.threads))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config.save(out / "config.json")
    started = time.perf_counter()
    train_offline(out, config, None, args.data, torch.device("cpu"), phases=("single",))
    trained_s = time.perf_counter() - started
    results = evaluate(args.address, out, config, torch.device("cpu"), sets=["validation"])
    rows = {
        r["key"]: {"success": r["success"], "endings": r.get("endings")}
        for r in results["sets"]["validation"]["rows"]
    }
    summary = {"overrides": args.set, "train_s": trained_s, "rows": rows}
    (out / "tuning.json").write_text(json.dumps(summary, indent=2) + "\n")
    for key, r in rows.items():
        s = r["success"]
        print(f"{key}: success {s['rate']:.3f} [{s['lo']:.3f}, {s['hi']:.3f}] of {s['n']}")


if __name__ == "__main__":
    main()
