"""PNG pictures for training the HCG hierarchy: learning curves from a JSON-lines metrics log,
evaluation bar charts, and sampled latent plans drawn over a scene's point cloud.

Matplotlib runs headless (Agg) and only through its object-oriented API, so the functions are
safe to call from training scripts and worker processes without a display."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.patheffects as path_effects  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.cm import ScalarMappable  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from hcg.client.hand import HandGeometry  # noqa: E402

DPI = 110


def _save(fig: Any, out_png: str | Path) -> Path:
    """Writes `fig` to `out_png` (creating its folder) and closes it."""
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=DPI)
    finally:
        plt.close(fig)
    return out


def _finite_float(value: Any) -> float | None:
    """`value` as a finite float, or None for null, NaN, infinities, bools and non-numbers."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    v = float(value)
    return v if math.isfinite(v) else None


# --------------------------------------------------------------------------------------------
# Learning curves


def _read_metrics(path: Path) -> dict[str, dict[str, list[tuple[float, float]]]]:
    """phase -> metric key -> [(step, value)], phases and keys in order of first appearance.

    A truncated last line (a log still being written) is ignored; other bad lines raise."""
    if not path.is_file():
        raise ValueError(f"metrics file not found: {path}")
    lines = [(i + 1, ln) for i, ln in enumerate(path.read_text().splitlines()) if ln.strip()]
    if not lines:
        raise ValueError(f"metrics file is empty: {path}")
    phases: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for k, (number, line) in enumerate(lines):
        try:
            record = json.loads(line)
        except json.JSONDecodeError as e:
            if k == len(lines) - 1 and k > 0:
                break
            raise ValueError(f"{path}:{number}: not valid JSON ({e.msg})") from None
        if not isinstance(record, dict):
            raise ValueError(f"{path}:{number}: expected a JSON object, got {type(record)}")
        step = _finite_float(record.get("step"))
        if step is None:
            continue
        metrics = phases.setdefault(str(record.get("phase") or "unknown"), {})
        for key, raw in record.items():
            if key in ("phase", "step"):
                continue
            value = _finite_float(raw)
            if value is not None:
                metrics.setdefault(key, []).append((step, value))
            else:
                metrics.setdefault(key, [])
    if not phases:
        raise ValueError(f"metrics file has no records with a numeric 'step': {path}")
    return phases


def _ema(values: np.ndarray) -> np.ndarray:
    """Exponential moving average whose strength grows with the series length."""
    alpha = min(1.0, 4.0 / math.sqrt(len(values)))
    out = np.empty_like(values)
    acc = values[0]
    for i, v in enumerate(values):
        acc = alpha * v + (1.0 - alpha) * acc
        out[i] = acc
    return out


SMOOTH_MIN_POINTS = 30


def _plot_series(
    ax: Any, steps: np.ndarray, values: np.ndarray, colour: Any, label: str, log: bool, dashed: bool
) -> Line2D:
    """Draws one metric: raw faintly plus an EMA when the series is long; returns the handle."""
    style = "--" if dashed else "-"
    if len(values) < SMOOTH_MIN_POINTS:
        marker = "o" if len(values) < 12 else None
        (line,) = ax.plot(
            steps, values, style, color=colour, lw=1.6, marker=marker, ms=3, label=label
        )
        return line
    ax.plot(steps, values, style, color=colour, lw=0.8, alpha=0.25)
    # Smooth losses on a log axis in log space, so that spikes do not dominate.
    smooth = 10.0 ** _ema(np.log10(values)) if log else _ema(values)
    (line,) = ax.plot(steps, smooth, style, color=colour, lw=1.8, label=label)
    return line


def learning_curves(metrics_path: str | Path, out_png: str | Path) -> Path:
    """One subplot per training phase with every metric against the step: losses on the left
    axis (log scale when positive), other values (success rates, Q means) on a right axis."""
    path = Path(metrics_path)
    phases = _read_metrics(path)
    names = list(phases)
    ncols = min(3, len(names))
    nrows = math.ceil(len(names) / ncols)
    fig = plt.figure(figsize=(5.6 * ncols, 4.0 * nrows), layout="constrained")
    try:
        axes = fig.subplots(nrows, ncols, squeeze=False)
        for ax in axes.flat[len(names) :]:
            ax.set_visible(False)
        colours = plt.get_cmap("tab10").colors
        for ax, name in zip(axes.flat, names, strict=False):
            series = {k: v for k, v in phases[name].items() if v}
            ax.set_title(f"phase: {name}")
            ax.set_xlabel("training step")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.grid(alpha=0.3)
            if not series:
                ax.text(
                    0.5,
                    0.5,
                    "no numeric metrics",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                    color="grey",
                )
                continue
            loss_keys = [k for k in series if "loss" in k.lower()]
            other_keys = [k for k in series if "loss" not in k.lower()]
            loss_log = bool(loss_keys) and all(v > 0 for k in loss_keys for _, v in series[k])
            left_keys, right_keys = (loss_keys, other_keys) if loss_keys else (other_keys, [])
            left_log = loss_log if loss_keys else False
            twin = ax.twinx() if right_keys else None
            handles: list[Line2D] = []
            for i, key in enumerate(left_keys + right_keys):
                on_right = key in right_keys
                target = twin if on_right else ax
                pts = sorted(series[key])
                steps = np.array([s for s, _ in pts], float)
                values = np.array([v for _, v in pts], float)
                log = left_log and not on_right
                handles.append(
                    _plot_series(
                        target, steps, values, colours[i % len(colours)], key, log, dashed=on_right
                    )
                )
            if left_log:
                ax.set_yscale("log")
            if loss_keys:
                ax.set_ylabel("loss (log scale)" if left_log else "loss")
            else:
                ax.set_ylabel("value")
            if twin is not None:
                twin.set_ylabel("value (rates as fractions)")
            ax.legend(handles=handles, fontsize=7, loc="best", framealpha=0.8)
        fig.suptitle(f"Learning curves: {path.name}")
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, out_png)


# --------------------------------------------------------------------------------------------
# Evaluation bars

SUCCESS_COLOUR = "#1a9850"
COLLISION_COLOUR = "#d73027"


def _rate(row: dict, metric: str) -> tuple[float, float, float] | None:
    """(rate, lo, hi) of `metric` in an evaluation row: its interval when the row carries one
    (``row[metric] = {"rate", "lo", "hi"}``), else ``row[metric + "_mean"]`` with none; None
    when the row has no finite value."""
    value = row.get(metric)
    if isinstance(value, dict):
        r = _finite_float(value.get("rate"))
        if r is None:
            return None
        lo, hi = _finite_float(value.get("lo")), _finite_float(value.get("hi"))
        return r, r if lo is None else min(lo, r), r if hi is None else max(hi, r)
    r = _finite_float(row.get(f"{metric}_mean"))
    return None if r is None else (r, r, r)


def _rows_of(results: Any, where: str = "results") -> list[dict]:
    rows = results.get("rows") if isinstance(results, dict) else None
    if not isinstance(rows, Sequence) or isinstance(rows, str) or not rows:
        raise ValueError(f"{where}['rows'] must be a non-empty list of dicts")
    if not all(isinstance(r, dict) for r in rows):
        raise ValueError(f"every entry of {where}['rows'] must be a dict")
    return list(rows)


def _row_label(row: dict, i: int) -> str:
    name = str(row.get("name", row.get("key", f"row {i}")))
    n = row.get("episodes")
    return f"{name}\n(n = {n})" if isinstance(n, int) and not isinstance(n, bool) else name


def _rate_bars(ax: Any, rows: list[dict | None], metrics, labels: list[str] | None) -> None:
    """Horizontal bars, one group per row from the top, one bar per (metric, label, colour),
    each with its interval as an error bar and its value written beside it."""
    height = 0.8 / len(metrics)
    for j, (metric, label, colour) in enumerate(metrics):
        for i, row in enumerate(rows):
            y = i - 0.4 + height * (j + 0.5)
            value = _rate(row, metric) if row is not None else None
            if value is None:
                ax.text(0.01, y, "not run", va="center", fontsize=7, color="grey")
                continue
            r, lo, hi = value
            ax.barh(y, r, height * 0.9, color=colour, edgecolor="black", lw=0.5, label=label)
            if hi > lo:
                ax.errorbar(
                    r, y, xerr=[[r - lo], [hi - r]], fmt="none", ecolor="black", capsize=3, lw=1
                )
            ax.text(hi + 0.012, y, f"{r:.2f}", va="center", fontsize=7.5)
    if labels is not None:
        ax.set_yticks(range(len(rows)), labels)
    else:  # a panel sharing another's rows: its labels stay on that one
        ax.tick_params(labelleft=False)
    ax.set_ylim(len(rows) - 0.5, -0.5)
    ax.set_xlim(0.0, 1.13)
    ax.set_xlabel("fraction of episodes")
    ax.grid(axis="x", alpha=0.3)
    handles, names = ax.get_legend_handles_labels()
    unique = dict(zip(names, handles, strict=True))
    if len(metrics) > 1 and unique:
        ax.legend(unique.values(), unique.keys(), fontsize=8, loc="lower right", framealpha=0.85)


def _by_obstacles(ax: Any, rows: list[dict], colours) -> bool:
    """Success against the obstacle count, one line per row with its intervals; False when no
    row has per-count results."""
    drawn = False
    offsets = np.linspace(-0.15, 0.15, len(rows)) if len(rows) > 1 else np.zeros(1)
    for i, row in enumerate(rows):
        by_obs = row.get("by_obstacles")
        if not isinstance(by_obs, dict):
            continue
        pts = []
        for count, stats in by_obs.items():
            try:
                k = int(count)
            except (TypeError, ValueError):
                continue
            value = _rate(stats, "success") if isinstance(stats, dict) else None
            if value is not None:
                pts.append((k, *value))
        if not pts:
            continue
        pts.sort()
        k, r, lo, hi = (np.array(v, float) for v in zip(*pts, strict=True))
        ax.errorbar(
            k + offsets[i],
            r,
            yerr=[r - lo, hi - r],
            fmt="-o",
            ms=4,
            capsize=2.5,
            lw=1.3,
            color=colours[i % len(colours)],
            label=str(row.get("name", row.get("key", f"row {i}"))),
        )
        drawn = True
    if drawn:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.legend(
            fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncols=3, frameon=False
        )
    else:
        ax.text(
            0.5,
            0.5,
            "no per-obstacle results",
            ha="center",
            va="center",
            transform=ax.transAxes,
            color="grey",
        )
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("number of obstacles in the scene")
    ax.set_ylabel("success rate")
    ax.set_title("Success by clutter (95% intervals)")
    ax.grid(alpha=0.3)
    return drawn


def eval_bars(results: dict, out_png: str | Path) -> Path:
    """Evaluation rates with their 95% (Wilson) intervals as error bars.

    One set's results (``{"rows": [...]}``): success and collision per row, and success
    against the number of obstacles. Combined results (``{"sets": {name: set results}}``):
    success per row, one panel per set, rows aligned across the panels. Rows without
    intervals (only ``success_mean``) get bars without error bars."""
    if isinstance(results, dict) and "sets" in results:
        return _eval_sets(results, out_png)
    rows = _rows_of(results)
    labels = [_row_label(r, i) for i, r in enumerate(rows)]
    colours = plt.get_cmap("tab10").colors
    height = max(4.6, 1.4 + 0.62 * len(rows))
    fig = plt.figure(figsize=(14.0, height), layout="constrained")
    try:
        ax_rates, ax_obs = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.15, 1.0]})
        metrics = (
            ("success", "success", SUCCESS_COLOUR),
            ("collision", "collision", COLLISION_COLOUR),
        )
        _rate_bars(ax_rates, rows, metrics, labels)
        ax_rates.set_title("Success and collision (95% intervals)")
        _by_obstacles(ax_obs, rows, colours)
        title = results.get("title")
        if title:
            fig.suptitle(str(title))
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, out_png)


def _eval_sets(results: dict, out_png: str | Path) -> Path:
    sets = results.get("sets")
    if not isinstance(sets, dict) or not sets:
        raise ValueError("results['sets'] must be a non-empty dict of set results")
    per_set = {str(name): _rows_of(s, f"results['sets'][{name!r}]") for name, s in sets.items()}
    keys: list[str] = []
    names: dict[str, str] = {}
    # Rows in the order of the set with the most rows, then any others.
    for rows in sorted(per_set.values(), key=len, reverse=True):
        for i, r in enumerate(rows):
            key = str(r.get("key", r.get("name", f"row {i}")))
            if key not in keys:
                keys.append(key)
                names[key] = str(r.get("name", key))
    height = max(4.2, 1.6 + 0.45 * len(keys))
    fig = plt.figure(figsize=(4.4 + 3.6 * len(per_set), height), layout="constrained")
    try:
        axes = fig.subplots(1, len(per_set), squeeze=False, sharey=True)[0]
        for j, (ax, (name, rows)) in enumerate(zip(axes, per_set.items(), strict=True)):
            by_key = {str(r.get("key", r.get("name", f"row {i}"))): r for i, r in enumerate(rows)}
            aligned = [by_key.get(k) for k in keys]
            labels = [names[k] for k in keys] if j == 0 else None
            _rate_bars(ax, aligned, (("success", "success", SUCCESS_COLOUR),), labels)
            counts = {r.get("episodes") for r in rows}
            n = counts.pop() if len(counts) == 1 else None
            ax.set_title(f"{name}" + (f" ({n} episodes per row)" if isinstance(n, int) else ""))
            ax.set_xlabel("success rate (95% interval)")
        title = results.get("title")
        fig.suptitle(str(title) if title else "Success by evaluation set")
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, out_png)


# --------------------------------------------------------------------------------------------
# Latent plans


def _gripper_lines(world_from_hand: np.ndarray, hand: HandGeometry) -> list[np.ndarray]:
    """The hand's U outline (the open pads' inner faces from the finger roots to the tips) and
    its stem (flange to finger roots) as world-frame polylines, each (k, 3); the approach
    direction is the hand's +z."""
    y, root, tip = hand.finger_open_m, hand.finger_root_z_m, hand.finger_tip_z_m
    u = np.array([[0, -y, tip], [0, -y, root], [0, y, root], [0, y, tip]], float)
    stem = np.array([[0, 0, 0], [0, 0, root]], float)
    rot, trans = world_from_hand[:3, :3], world_from_hand[:3, 3]
    return [u @ rot.T + trans, stem @ rot.T + trans]


def _check_latent_inputs(
    points_world: np.ndarray,
    world_from_ee: np.ndarray,
    paths_world: np.ndarray,
    goals_world: np.ndarray,
    q_values: np.ndarray,
    chosen: int,
) -> None:
    """Raises ValueError naming the first argument whose shape does not fit the others."""
    if points_world.ndim != 2 or points_world.shape[1] != 4:
        raise ValueError(f"points_world must be (P, 4) [x, y, z, mask], got {points_world.shape}")
    if world_from_ee.shape != (4, 4):
        raise ValueError(f"world_from_ee must be (4, 4), got {world_from_ee.shape}")
    if paths_world.ndim != 3 or paths_world.shape[2] != 3 or paths_world.shape[1] < 1:
        raise ValueError(f"paths_world must be (n, T, 3) with T >= 1, got {paths_world.shape}")
    n = paths_world.shape[0]
    if n < 1:
        raise ValueError("paths_world holds no plans (n = 0)")
    if goals_world.ndim != 3 or goals_world.shape[1:] != (4, 4):
        raise ValueError(f"goals_world must be (n, 4, 4), got {goals_world.shape}")
    if goals_world.shape[0] != n:
        raise ValueError(f"paths_world has {n} plans but goals_world has {goals_world.shape[0]}")
    if q_values.shape != (n,):
        raise ValueError(f"q_values must be ({n},) to match paths_world, got {q_values.shape}")
    if isinstance(chosen, bool) or not isinstance(chosen, int | np.integer):
        raise ValueError(f"chosen must be an int plan index, got {type(chosen).__name__}")
    if not 0 <= chosen < n:
        raise ValueError(f"chosen = {chosen} is out of range for {n} plans")


def latent_plans(
    points_world: np.ndarray,
    world_from_ee: np.ndarray,
    paths_world: np.ndarray,
    goals_world: np.ndarray,
    q_values: np.ndarray,
    chosen: int,
    out_png: str | Path,
    title: str = "",
    *,
    hand: HandGeometry,
) -> Path:
    """Top (x-y) and side (x-z) views of the sampled latent plans over the point cloud: each
    imagined grasp-centre path and goal gripper coloured by its critic value, the chosen plan
    outlined in black, and the current gripper in black. The grippers are drawn with ``hand``,
    the server's geometry (``Client.hand()``)."""
    points = np.asarray(points_world, float)
    ee = np.asarray(world_from_ee, float)
    paths = np.asarray(paths_world, float)
    goals = np.asarray(goals_world, float)
    q = np.asarray(q_values, float)
    _check_latent_inputs(points, ee, paths, goals, q, chosen)
    chosen = int(chosen)
    n = paths.shape[0]

    finite_q = q[np.isfinite(q)]
    lo, hi = (float(finite_q.min()), float(finite_q.max())) if finite_q.size else (0.0, 1.0)
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    norm = Normalize(lo, hi)
    cmap = plt.get_cmap("viridis")
    outline = [path_effects.Stroke(linewidth=4.2, foreground="black"), path_effects.Normal()]
    # Non-finite Q values (a diverged critic) show in magenta, outside the colour map.
    plan_colours = [cmap(norm(v)) if np.isfinite(v) else "magenta" for v in q]
    target = points[:, 3] < 0.5
    # Plans with higher Q drawn later (on top); the chosen one last of all.
    order = sorted(
        (i for i in range(n) if i != chosen), key=lambda i: q[i] if np.isfinite(q[i]) else -np.inf
    ) + [chosen]

    fig = plt.figure(figsize=(13.0, 5.6), layout="constrained")
    try:
        ax_top, ax_side = fig.subplots(1, 2)
        for ax, (a, b), (xl, yl), name in (
            (ax_top, (0, 1), ("x (m)", "y (m)"), "Top view (x-y)"),
            (ax_side, (0, 2), ("x (m)", "z (m)"), "Side view (x-z)"),
        ):
            ax.scatter(points[~target, a], points[~target, b], s=2, c="0.6", lw=0, zorder=1)
            ax.scatter(points[target, a], points[target, b], s=4, c="orangered", lw=0, zorder=2)
            if b == 2:
                ax.axhline(0.0, color="0.3", lw=0.8, ls="--", zorder=0)
                ax.annotate(
                    "table top (z = 0)",
                    (0.01, 0.0),
                    xycoords=("axes fraction", "data"),
                    xytext=(0, 3),
                    textcoords="offset points",
                    fontsize=7,
                    color="0.3",
                )
            for i in order:
                is_chosen = i == chosen
                colour = plan_colours[i]
                effects = outline if is_chosen else None
                lw = 2.6 if is_chosen else 1.3
                z = 6 if is_chosen else 4
                path = paths[i]
                ax.plot(
                    path[:, a],
                    path[:, b],
                    color=colour,
                    lw=lw,
                    zorder=z,
                    path_effects=effects,
                    alpha=1.0 if is_chosen else 0.85,
                )
                ax.plot(
                    path[0, a],
                    path[0, b],
                    "o",
                    ms=6 if is_chosen else 4,
                    color=colour,
                    mec="black",
                    mew=0.8 if is_chosen else 0.4,
                    zorder=z + 0.5,
                )
                for seg in _gripper_lines(goals[i], hand):
                    ax.plot(
                        seg[:, a],
                        seg[:, b],
                        color=colour,
                        lw=2.0 if is_chosen else 1.1,
                        zorder=z,
                        path_effects=effects,
                        solid_capstyle="round",
                    )
            for seg in _gripper_lines(ee, hand):
                ax.plot(
                    seg[:, a], seg[:, b], color="black", lw=2.2, zorder=8, solid_capstyle="round"
                )
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel(xl)
            ax.set_ylabel(yl)
            ax.set_title(name)
            ax.grid(alpha=0.25)
        legend = [
            Line2D([], [], ls="", marker="o", ms=4, color="orangered", label="target points"),
            Line2D([], [], ls="", marker="o", ms=4, color="0.6", label="obstacle points"),
            Line2D([], [], color="black", lw=2.2, label="current gripper"),
            Line2D(
                [],
                [],
                color=plan_colours[chosen],
                lw=2.6,
                path_effects=outline,
                label=f"chosen plan #{chosen} (Q = {q[chosen]:.3g})",
            ),
            Line2D([], [], ls="", marker="o", ms=5, color="white", mec="black", label="path start"),
        ]
        ax_top.legend(handles=legend, fontsize=7, loc="best", framealpha=0.85)
        bar = fig.colorbar(
            ScalarMappable(norm=norm, cmap=cmap), ax=[ax_top, ax_side], fraction=0.035, pad=0.02
        )
        bar.set_label("Q(s, z)")
        heading = f"{n} sampled latent plan" + ("s" if n != 1 else "")
        fig.suptitle(f"{title}: {heading}" if title else heading)
    except BaseException:
        plt.close(fig)
        raise
    return _save(fig, out_png)
