"""Unit tests of hcg.eval.plots: each picture is a readable PNG of a sensible size, from small
synthetic inputs, and bad inputs raise ValueError. Needs matplotlib, no server."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib.image as mpimg  # noqa: E402
import numpy as np
import pytest
from test_hand_geometry import DOCUMENTED_HAND as HAND  # noqa: E402  (hcg_core's hand)

from hcg.eval import plots  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def assert_png(path: Path) -> None:
    """`path` starts with the PNG signature and decodes to an RGB(A) image over 200 px a side."""
    assert path.is_file()
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    image = mpimg.imread(path)
    assert image.ndim == 3 and image.shape[2] in (3, 4)
    assert image.shape[0] > 200 and image.shape[1] > 200


def write_metrics(path: Path, records: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def fake_metrics() -> list[dict]:
    """Two phases: a long noisy BC phase (smoothed, log loss) and a short online phase with a
    negative loss (linear axis), NaN, null and missing keys."""
    rng = np.random.default_rng(0)
    records: list[dict] = []
    for step in range(0, 2000, 20):
        loss = 2.0 * math.exp(-step / 600) * (1 + 0.3 * rng.random()) + 0.01
        r = {"phase": "offline/bc", "step": step, "loss": loss}
        if step % 100 == 0:
            r["val_loss"] = loss * 1.1
            r["success_rate"] = min(1.0, step / 2000)
        if step == 40:
            r["val_loss"] = float("nan")
        records.append(r)
    for step in range(0, 10):
        records.append(
            {
                "phase": "online",
                "step": step * 500,
                "critic_loss": -0.5 + 0.1 * step,
                "q_mean": None if step == 3 else 0.2 * step,
                "success_rate": step / 10,
            }
        )
    return records


def test_learning_curves_writes_png(tmp_path):
    metrics = write_metrics(tmp_path / "metrics.jsonl", fake_metrics())
    out = plots.learning_curves(metrics, tmp_path / "nested" / "curves.png")
    assert out == tmp_path / "nested" / "curves.png"
    assert_png(out)


def test_learning_curves_many_phases_and_truncated_last_line(tmp_path):
    phases = ["offline/policy", "offline/bc", "offline/sampler", "offline/single", "online"]
    records = [{"phase": p, "step": s, "loss": 1.0 / (s + 1)} for p in phases for s in range(5)]
    metrics = write_metrics(tmp_path / "m.jsonl", records)
    with metrics.open("a") as f:
        f.write('{"phase": "online", "st')  # a log still being written
    assert_png(plots.learning_curves(str(metrics), str(tmp_path / "c.png")))


def test_learning_curves_bad_files(tmp_path):
    empty = tmp_path / "empty.jsonl"
    empty.write_text("\n  \n")
    with pytest.raises(ValueError, match="empty"):
        plots.learning_curves(empty, tmp_path / "x.png")
    with pytest.raises(ValueError, match="not found"):
        plots.learning_curves(tmp_path / "missing.jsonl", tmp_path / "x.png")
    bad = tmp_path / "bad.jsonl"
    bad.write_text('not json\n{"phase": "online", "step": 1, "loss": 1.0}\n')
    with pytest.raises(ValueError, match="bad.jsonl:1"):
        plots.learning_curves(bad, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def eval_row(name: str, key: str, success: float, by_obstacles: bool = True) -> dict:
    row = {
        "name": name,
        "key": key,
        "success_mean": success,
        "success_std": 0.05,
        "collision_mean": 1.0 - success - 0.1,
        "collision_std": 0.03,
        "reward_mean": 10.0 * success - 2.0,
        "reward_std": 1.5,
    }
    if by_obstacles:
        row["by_obstacles"] = {
            str(k): {"success_mean": success - 0.05 * (k - 3), "collision_mean": 0.05 * k}
            for k in range(3, 8)
        }
    return row


def test_eval_bars_writes_png(tmp_path):
    results = {
        "title": "Clutter grasping, 5 seeds",
        "rows": [
            eval_row("HCG (full)", "hcg", 0.82),
            eval_row("HCG w/o critic", "no_critic", 0.71),
            eval_row("Flat policy", "flat", 0.55),
            eval_row("Scripted expert", "expert", 0.15, by_obstacles=False),
        ],
    }
    out = plots.eval_bars(results, tmp_path / "eval" / "bars.png")
    assert out == tmp_path / "eval" / "bars.png"
    assert_png(out)


def test_eval_bars_without_per_obstacle_results(tmp_path):
    results = {"rows": [eval_row("A", "a", 0.4, by_obstacles=False)]}
    assert_png(plots.eval_bars(results, tmp_path / "bars.png"))
    with pytest.raises(ValueError, match="rows"):
        plots.eval_bars({"rows": []}, tmp_path / "none.png")


def interval(count: int, n: int) -> dict:
    """A rate as the evaluation writes it (a symmetric stand-in for the Wilson interval)."""
    r = count / n
    half = 1.96 * math.sqrt(r * (1 - r) / n) + 0.01
    return {"count": count, "n": n, "rate": r, "lo": max(0.0, r - half), "hi": min(1.0, r + half)}


def set_row(name: str, key: str, successes: int, n: int = 60) -> dict:
    return {
        "name": name,
        "key": key,
        "episodes": n,
        "success": interval(successes, n),
        "collision": interval(n // 4, n),
        "by_obstacles": {
            str(k): {
                "episodes": n // 5,
                "success": interval(max(0, successes // 5 - k + 3), n // 5),
            }
            for k in range(3, 8)
        },
    }


def test_eval_bars_draws_wilson_intervals_per_set_and_across_sets(tmp_path):
    rows = [
        set_row("HCG (full)", "hcg", 21),
        set_row("expert, planned once from the true state", "open_loop_expert", 51),
        set_row("untrained HCG", "untrained", 0),
    ]
    rows[2]["collision"] = {"count": 0, "n": 0, "rate": None, "lo": None, "hi": None}
    one = {"title": "test: held-out procedural objects", "rows": rows}
    assert_png(plots.eval_bars(one, tmp_path / "test.png"))
    sets = {
        "validation": {"rows": rows[:1]},
        "test": one,
        "household": {"rows": [set_row("HCG (full)", "hcg", 5, n=20), rows[2]]},
    }
    assert_png(plots.eval_bars({"title": "three sets", "sets": sets}, tmp_path / "all.png"))
    with pytest.raises(ValueError, match="sets"):
        plots.eval_bars({"sets": {}}, tmp_path / "none.png")
    with pytest.raises(ValueError, match="household"):
        plots.eval_bars({"sets": {"household": {"rows": []}}}, tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()


def test_rate_reads_intervals_or_falls_back_to_means():
    assert plots._rate({"success": {"rate": 0.5, "lo": 0.3, "hi": 0.7}}, "success") == (
        0.5,
        0.3,
        0.7,
    )
    assert plots._rate({"success_mean": 0.4}, "success") == (0.4, 0.4, 0.4)  # no interval
    assert plots._rate({"success": {"rate": None}}, "success") is None
    assert plots._rate({"success_mean": float("nan")}, "success") is None


def hand_pose(position, approach) -> np.ndarray:
    """A hand pose at `position` whose +z points along `approach`."""
    z = np.asarray(approach, float) / np.linalg.norm(approach)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y = np.cross(z, helper)
    y /= np.linalg.norm(y)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    pose[:3, 3] = position
    return pose


def latent_scene(n: int = 4, t: int = 12):
    """300 points (60 target, 240 obstacle) and n straight-ish paths from the gripper."""
    rng = np.random.default_rng(1)
    target = np.column_stack([rng.normal([0.5, 0.0, 0.04], 0.015, (60, 3)), np.zeros(60)])
    obstacles = np.column_stack(
        [rng.uniform([0.3, -0.2, 0.0], [0.7, 0.2, 0.08], (240, 3)), np.ones(240)]
    )
    points = np.concatenate([target, obstacles]).astype(np.float32)
    ee = hand_pose([0.4, 0.0, 0.45], [0.0, 0.0, -1.0])
    start = ee[:3, 3] + 0.1 * ee[:3, 2]
    goals = np.stack(
        [
            hand_pose([0.5 + 0.02 * i, 0.03 * (i - 1.5), 0.14], [0.1 * i, 0.0, -1.0])
            for i in range(n)
        ]
    )
    ends = goals[:, :3, 3] + 0.1 * goals[:, :3, 2]
    s = np.linspace(0.0, 1.0, t)[None, :, None]
    paths = start[None, None] * (1 - s) + ends[:, None] * s
    paths = paths + rng.normal(0.0, 0.004, paths.shape)
    q = np.linspace(-0.3, 0.9, n)
    return points, ee, paths, goals, q


def test_latent_plans_writes_png(tmp_path):
    points, ee, paths, goals, q = latent_scene()
    out = plots.latent_plans(
        points,
        ee,
        paths,
        goals,
        q,
        chosen=3,
        out_png=tmp_path / "p" / "plans.png",
        title="ep 7",
        hand=HAND,
    )
    assert out == tmp_path / "p" / "plans.png"
    assert_png(out)


def test_latent_plans_single_plan_equal_q(tmp_path):
    points, ee, paths, goals, q = latent_scene(n=1, t=1)
    one = tmp_path / "one.png"
    assert_png(plots.latent_plans(points, ee, paths, goals, q, np.int64(0), one, hand=HAND))


@pytest.mark.parametrize(
    "change, message",
    [
        ({"goals": lambda g: g[:3]}, "goals_world has 3"),
        ({"q": lambda q: q[:2]}, "q_values"),
        ({"paths": lambda p: p[..., :2]}, "paths_world"),
        ({"points": lambda p: p[:, :3]}, "points_world"),
        ({"ee": lambda e: e[:3]}, "world_from_ee"),
        ({"chosen": lambda c: 4}, "out of range"),
        ({"chosen": lambda c: -1}, "out of range"),
    ],
)
def test_latent_plans_rejects_bad_inputs(tmp_path, change, message):
    points, ee, paths, goals, q = latent_scene()
    args = {"points": points, "ee": ee, "paths": paths, "goals": goals, "q": q, "chosen": 0}
    for name, edit in change.items():
        args[name] = edit(args[name])
    out = tmp_path / "bad.png"
    with pytest.raises(ValueError, match=message):
        plots.latent_plans(
            args["points"],
            args["ee"],
            args["paths"],
            args["goals"],
            args["q"],
            args["chosen"],
            out,
            hand=HAND,
        )
    assert not out.exists()
