"""How well a trained plan-conditioned policy fits labels it was trained on: on (up to)
``steps`` random steps of a run's datasets, the policy's action and goal against the expert's
labels, given the embedding of the plan from the same step or from up to ``lag`` steps earlier
(a latent held between replans, as the agent holds one), translation and rotation apart, by
the plan steps the expert still had to go: medians of the label's and the prediction's size,
their ratio and the cosine between them. No server; seconds. A policy that cannot fit its own
labels has a problem no amount of closed-loop data fixes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hcg.config import TrainConfig
from hcg.diagnose.agreement import agreement_rows, format_rows
from hcg.models.networks import Networks
from hcg.models.observation import Observation
from hcg.train.batches import ExpertSteps, load_expert_steps


def dataset_folders(run: Path, names: list[str] | None, root: Path | None = None) -> list[Path]:
    """The folders scored: ``names`` under ``root`` (default RUN/data), else every DAgger
    clutter round there; a ValueError when there are none."""
    root = root or run / "data"
    names = names or sorted(d.name for d in root.glob("dagger_clutter_r*"))
    if not names:
        raise ValueError(f"{root}: no dataset folders (name them with --data)")
    return [root / n for n in names]


@torch.no_grad()
def predictions(
    nets: Networks, steps: ExpertSteps, idx: torch.Tensor, lag: int, generator
) -> dict[str, np.ndarray]:
    out: dict[str, list] = {"action": [], "goal": [], "label_action": [], "label_goal": []}
    steps_to_go = []
    for chunk in idx.split(100):
        plan_idx = steps.earlier(chunk, lag, generator) if lag else None
        b = steps.batch(chunk, torch.device("cpu"), plan_idx)
        z = nets.plan_encoder(b["plan_points"], b["ee_from_plan"], b["plan_length"])
        pred = nets.policy(Observation.of(b), z, b["latent_from_ee"])
        out["action"].append(pred.action)
        out["goal"].append(pred.goal)
        out["label_action"].append(b["action"])
        out["label_goal"].append(b["goal"])
        steps_to_go.append(b["steps_to_go"])
    arrays = {k: torch.cat(v).numpy() for k, v in out.items()}
    arrays["steps_to_go"] = torch.cat(steps_to_go).numpy()
    return arrays


def label_fit(
    config: TrainConfig, nets: Networks, folders: list[Path], lag: int = 0, steps: int = 3000
) -> dict:
    """The fit table (``rows``: one per output, part and bin) on ``steps`` random steps."""
    data = load_expert_steps(folders, config.offline.plan_steps)
    generator = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(data), generator=generator)[:steps]
    p = predictions(nets, data, idx, lag, generator)
    rows = []
    for output in ("action", "goal"):
        pairs = agreement_rows(p[output], p[f"label_{output}"], p["steps_to_go"])
        rows += [{"output": output, **r} for r in pairs]
    return {"steps": len(idx), "folders": [str(f) for f in folders], "lag": lag, "rows": rows}


def format_summary(s: dict) -> str:
    names = ", ".join(Path(f).name for f in s["folders"])
    lines = [f"{s['steps']} steps of {names}; plans up to {s['lag']} steps earlier"]
    return "\n".join(lines + format_rows(s["rows"], first="output", label="label"))
