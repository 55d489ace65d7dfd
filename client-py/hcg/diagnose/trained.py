"""What every diagnostic starts from: a trained run's config (with ``--set`` overrides laid
over it) and its networks on the CPU, torch on the run's threads."""

from __future__ import annotations

from pathlib import Path

import torch

from hcg import config as cfg
from hcg.models.networks import Networks, load_networks
from hcg.runtime import set_threads


def load_trained_run(
    run: str | Path, needs: str, overrides: list[str] | None = None
) -> tuple[cfg.TrainConfig, Networks, dict]:
    """(config, networks in eval mode, trained phases) of ``run``; a ValueError when it is no
    run folder or the phase ``needs`` ("policy", "critic") has not been trained there."""
    run = Path(run)
    if not (run / "config.json").exists():
        raise ValueError(f"{run}: no config.json (is it a run folder?)")
    config = cfg.load(run / "config.json", overrides or [])
    set_threads(max(1, config.threads))
    nets, trained = load_networks(config.model_config(), run / "models.pt", torch.device("cpu"))
    if not trained.get(needs):
        raise ValueError(f"{run}: the {needs} is not trained yet")
    return config, nets.eval(), trained
