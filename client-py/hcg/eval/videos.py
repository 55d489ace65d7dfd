"""Videos of the evaluation: for every row of one set, ``eval.video_episodes`` episodes on the
set's first scenes (the first obstacle count, run 0: the scenes every row's counted episodes
start with), the wrist camera beside the overview camera, the row, scene and step written
above, the outcome on the last frame. One ``OUT/<set>/videos/<row>.mp4`` per row with a
``<row>.json`` beside it (seeds, endings, steps, frames); rows whose video exists are skipped.
The episodes are played again for the video (on a pool of their own, rendering every step), so
the counted episodes stay as they were; ``eval.video_episodes = 0`` turns videos off.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import hcg
from hcg.client.connection import options_dict
from hcg.envs.vector import RENDER_FPS
from hcg.eval import policy as policies
from hcg.video import episode_frames, record_episodes, write_mp4

RENDER_KINDS = ("rgb", "overview")


def record_row_videos(
    address: str,
    eval_env,
    rows: Sequence[tuple[str, str]],
    seeds: Sequence[int],
    policy_for: Callable[[str, object], policies.Policy],
    out: Path,
    seed: int,
) -> list[dict]:
    """One video per (row key, row name) in ``rows``, of the scenes ``seeds``, on a pool like
    ``eval_env``'s (same options). ``policy_for(row, env)`` makes the row's policy for an env.
    Returns the videos' summaries (also written beside them as JSON)."""
    if not seeds:
        return []
    env = hcg.make_vec(
        address,
        len(seeds),
        seed=seed,
        render_kinds=RENDER_KINDS,
        **options_dict(eval_env.pool_options),
    )
    summaries = []
    try:
        for key, name in rows:
            path = out / f"{key}.mp4"
            if path.exists():
                continue
            policy = policy_for(key, env)
            episodes = record_episodes(
                env,
                lambda obs, info, active, p=policy: policies.act(p, obs, info, env, active),
                seeds,
                begin=lambda mask, p=policy: policies.reset_policy(p, mask),
            )
            frames = [f for ep in episodes for f in episode_frames(ep, name, RENDER_FPS)]
            summary = {
                "row": key,
                "name": name,
                "fps": RENDER_FPS,
                "frames": len(frames),
                "episodes": [
                    {
                        "seed": ep.seed,
                        "termination": ep.termination,
                        "reward": ep.reward,
                        "steps": ep.steps,
                    }
                    for ep in episodes
                ],
            }
            out.mkdir(parents=True, exist_ok=True)
            (out / f"{key}.json").write_text(json.dumps(summary, indent=2) + "\n")
            write_mp4(path, frames, RENDER_FPS)  # last: an existing MP4 has its JSON
            summaries.append(summary)
    finally:
        env.close()
    return summaries
