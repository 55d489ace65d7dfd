"""Reads LeRobot dataset folders with lerobot's own ``LeRobotDataset``, offline, and writes
what it read for tests/test_lerobot_export.py to compare (run in .venv-lerobot, which has
lerobot and not hcg; scripts/setup-lerobot.sh makes it).

    read_export.py OUT ROOT...

For each ROOT (the i-th), ``OUT/i.npz`` holds every frame as ``LeRobotDataset.__getitem__``
returns it, stacked per feature, and ``OUT/i.json`` the metadata lerobot loaded (fps,
features, episodes, tasks, each frame's task string), plus two views through lerobot's
options: a subset of episodes, and ``delta_timestamps`` of one control period on ``action``.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset


def frames(ds: LeRobotDataset) -> dict[str, np.ndarray]:
    items = [ds[i] for i in range(len(ds))]
    keys = [k for k, v in items[0].items() if isinstance(v, torch.Tensor)]
    return {k: torch.stack([item[k] for item in items]).numpy() for k in keys}


def main() -> None:
    assert os.environ.get("HF_HUB_OFFLINE") == "1", "run offline: HF_HUB_OFFLINE=1"
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    for i, root in enumerate(sys.argv[2:]):
        ds = LeRobotDataset("hcg/export", root=root)
        arrays = frames(ds)
        episodes = ds.meta.episodes.to_list()
        # A subset of episodes (the odd ones), as lerobot filters them.
        chosen = [e["episode_index"] for e in episodes][1::2]
        subset = LeRobotDataset("hcg/export", root=root, episodes=chosen)
        sub = frames(subset)
        # The next frame's action beside this one's, by time (1/fps), padded past the end.
        window = LeRobotDataset(
            "hcg/export", root=root, delta_timestamps={"action": [0.0, 1 / ds.fps]}
        )
        win = frames(window)
        np.savez(
            out / f"{i}.npz",
            **arrays,
            **{f"subset/{k}": v for k, v in sub.items()},
            **{f"window/{k}": win[k] for k in ("action", "action_is_pad")},
        )
        meta = {
            "codebase_version": CODEBASE_VERSION,
            "fps": ds.fps,
            "num_episodes": ds.num_episodes,
            "num_frames": ds.num_frames,
            "features": ds.features,
            "episodes": episodes,
            "subset_episodes": chosen,
            "tasks": list(ds.meta.tasks.index),
            "frame_tasks": [ds[j]["task"] for j in range(len(ds))],
            "stats_keys": sorted(ds.meta.stats),
        }
        (out / f"{i}.json").write_text(json.dumps(meta, default=str))


if __name__ == "__main__":
    main()
