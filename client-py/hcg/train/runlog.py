"""What a run records as it trains: scalars to ``metrics.jsonl`` (read back for the learning-curve
PNG) and to TensorBoard under ``tensorboard/``. A resumed phase first drops the records past its
checkpoint, so curves never hold the same step twice."""

from __future__ import annotations

import json
import math
from pathlib import Path

from hcg.data.files import atomic_write, complete_lines


class RunLog:
    def __init__(self, run_dir: str | Path, tensorboard: bool = True):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / "metrics.jsonl"
        self.writer = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # the train extra pins tensorboard; tolerate its absence
                SummaryWriter = None
            if SummaryWriter is not None:
                self.writer = SummaryWriter(str(self.run_dir / "tensorboard"))

    def truncate(self, phase: str, after_step: int) -> None:
        """Drops ``phase`` records with step > ``after_step`` (a resumed phase rewrites them)."""
        if not self.path.exists():
            return
        kept = []
        for line in complete_lines(self.path):  # a torn last line (a kill mid-append) goes
            if not line.strip():
                continue
            record = json.loads(line)
            if record.get("phase") == phase and record.get("step", 0) > after_step:
                continue
            kept.append(line)
        atomic_write(self.path, "".join(line + "\n" for line in kept))

    def log(self, phase: str, step: int, **scalars: float) -> None:
        clean = {k: float(v) for k, v in scalars.items() if v is not None}
        record = {"phase": phase, "step": int(step)}
        record.update({k: (v if math.isfinite(v) else None) for k, v in clean.items()})
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.writer is not None:
            for k, v in clean.items():
                if math.isfinite(v):
                    self.writer.add_scalar(f"{phase}/{k}", v, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
