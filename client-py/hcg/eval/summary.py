"""A set's summary as typed dataclasses: per row the pooled rates with Wilson intervals, mean ±
std over runs, reward ± s.e., the episode endings, success by obstacle count, network time and
the paired comparisons with every other row on the same scenes (``paired_vs_hcg`` for the
``hcg`` row, as the tables have always shown), whether the row read the simulator's true state
(``privileged``) and, where the protocol froze the set's expert-solved scenes
(``hcg.eval.protocol``), the row again on that subset, the one the original paper reports on
(``expert_solved_subset``: rates with intervals, episodes, endings, paired with HCG there).
A set's rows are the plan's, then every other row whose episodes in the folder cover the same
scenes (so a policy scored into a folder is paired with the rows already there).
``SetSummary.to_dict()`` is the form ``results.json`` holds (its fields unchanged) and the one
``hcg.eval.report`` and ``hcg.eval.plots`` read, so a summary read back from a file reads alike.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from hcg.agent.modes import MODES, mode, row_name
from hcg.eval.sets import SEED_COUNT_STRIDE, SEED_RUN_STRIDE, SetPlan
from hcg.eval.stats import mean_se, paired_with, rate

METRICS = ("success", "collision", "reward")
# Episode endings in table order (the env's termination names); others found are appended.
ENDINGS = ("success", "collision", "timeout", "failed_grasp", "dropped", "unstable")


@dataclass(frozen=True)
class Rate:
    """Episodes with a flag set of ``n``, and the 95% Wilson interval (None without any)."""

    count: int
    n: int
    rate: float | None
    lo: float | None
    hi: float | None


@dataclass(frozen=True)
class MeanSe:
    mean: float | None
    std: float | None
    se: float | None
    n: int


@dataclass(frozen=True)
class Ending:
    count: int
    fraction: float | None


@dataclass(frozen=True)
class AtObstacles:
    episodes: int
    success: Rate
    collision: Rate


@dataclass(frozen=True)
class Paired:
    """Two rows on the scenes both ran: solved by both, only the reference, only this row,
    neither; the exact McNemar p-value."""

    scenes: int
    both: int
    only_reference: int
    only_this: int
    neither: int
    p_mcnemar: float


@dataclass
class SubsetSummary:
    """A row on the set's frozen expert-solved scenes (the paper's protocol): its pooled
    success and collision with Wilson intervals, the episodes, the endings, and the paired
    comparison with HCG on the same subset."""

    episodes: int
    success: Rate
    collision: Rate
    endings: dict[str, Ending]
    paired_vs_hcg: Paired | None = None


@dataclass
class RowSummary:
    key: str
    name: str
    episodes: int
    success: Rate
    collision: Rate
    reward: MeanSe
    per_run: dict[str, list[float | None]]
    success_mean: float | None
    success_std: float | None
    collision_mean: float | None
    collision_std: float | None
    reward_mean: float | None
    reward_std: float | None
    endings: dict[str, Ending]
    by_obstacles: dict[str, AtObstacles]
    network_ms_per_step: float | None
    privileged: bool | None = None  # read the simulator's true state (None: not recorded)
    on_expert_solved: Rate | None = None  # success on the protocol's expert-solved scenes
    expert_solved_subset: SubsetSummary | None = None  # the row on that subset, in full
    paired_vs_hcg: Paired | None = None
    paired: dict[str, Paired] = field(default_factory=dict)  # other row key -> comparison
    latent_spread: dict | None = None  # hcg.eval.spread.latent_spread_summary's, hcg row

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        for optional in (
            "paired_vs_hcg",
            "latent_spread",
            "on_expert_solved",
            "expert_solved_subset",
            "privileged",
        ):
            if out[optional] is None:
                del out[optional]
        subset = out.get("expert_solved_subset")
        if subset is not None and subset["paired_vs_hcg"] is None:
            del subset["paired_vs_hcg"]
        return out


@dataclass
class SetProtocol:
    set: str
    object_set: str
    split: str
    obstacle_counts: list[int]
    scenes_per_count: int
    runs: int
    seed: int
    seeds: str
    episodes_per_row: int
    obstacle_counts_from: str  # "scene": the counts the env's info reports; "asked"
    episodes_with_other_count: int | None
    expert_solved: int | None = None  # of the set's scenes, those the protocol froze as solved
    horizon: int | None = None  # the set's own episode length (None: the protocol's)
    scenes_of: str | None = None  # the set whose scenes it plays (None: its own)


@dataclass
class SetSummary:
    set: str
    title: str
    protocol: SetProtocol
    rows: list[RowSummary] = field(default_factory=list)
    wall_s: float | None = None  # seconds the set's units took in this call

    def to_dict(self) -> dict:
        out = {
            "set": self.set,
            "title": self.title,
            "protocol": dataclasses.asdict(self.protocol),
            "rows": [r.to_dict() for r in self.rows],
        }
        if self.wall_s is not None:
            out["wall_s"] = self.wall_s
        return out


def endings_table(episodes: Sequence[dict]) -> dict[str, dict]:
    """Per termination name (``ENDINGS`` first, then any other found, in order of first
    appearance): ``{"count", "fraction"}`` of the episodes."""
    return {k: dataclasses.asdict(v) for k, v in endings(episodes).items()}


def endings(episodes: Sequence[dict]) -> dict[str, Ending]:
    names = list(ENDINGS)
    for ep in episodes:
        t = str(ep.get("termination", ""))
        if t not in names:
            names.append(t)
    n = len(episodes)
    out = {}
    for name in names:
        count = sum(1 for ep in episodes if str(ep.get("termination", "")) == name)
        out[name] = Ending(count, count / n if n else None)
    return out


def row_summary(
    key: str, eps: list[dict], runs: int, count_key: str, solved: frozenset | None = None
) -> RowSummary:
    per_run: dict[str, list[float | None]] = {m: [] for m in METRICS}
    for r in range(runs):
        in_run = [ep for ep in eps if ep.get("run") == r]
        for m in METRICS:
            per_run[m].append(float(np.mean([ep[m] for ep in in_run])) if in_run else None)
    spread = {}
    for m, values in per_run.items():
        v = [x for x in values if x is not None]
        spread[f"{m}_mean"] = float(np.mean(v)) if v else None
        spread[f"{m}_std"] = float(np.std(v)) if v else None
    by_obstacles = {}
    for k in sorted({int(ep[count_key]) for ep in eps}):
        at_k = [ep for ep in eps if int(ep[count_key]) == k]
        by_obstacles[str(k)] = AtObstacles(
            len(at_k), Rate(**rate(at_k, "success")), Rate(**rate(at_k, "collision"))
        )
    ms = [ep["network_ms"] for ep in eps if ep.get("network_ms") is not None]
    flags = [ep["privileged"] for ep in eps if "privileged" in ep]
    privileged = any(flags) if flags else (mode(key).plans if key in MODES else None)
    subset, in_subset = None, None
    if solved is not None:
        on = [ep for ep in eps if ep["seed"] in solved]
        subset = Rate(**rate(on, "success"))
        in_subset = SubsetSummary(
            episodes=len(on),
            success=subset,
            collision=Rate(**rate(on, "collision")),
            endings=endings(on),
        )
    return RowSummary(
        key=key,
        name=row_name(key),
        episodes=len(eps),
        success=Rate(**rate(eps, "success")),
        collision=Rate(**rate(eps, "collision")),
        reward=MeanSe(**mean_se([ep["reward"] for ep in eps])),
        per_run=per_run,
        endings=endings(eps),
        by_obstacles=by_obstacles,
        network_ms_per_step=float(np.mean(ms)) if ms else None,
        privileged=privileged,
        on_expert_solved=subset,
        expert_solved_subset=in_subset,
        **spread,
    )


def set_rows(plan: SetPlan, done: dict[tuple[str, int], dict]) -> list[str]:
    """In the order they first appear in ``done`` (the folder's log: the order they were
    played in), the plan's rows and every other row that ran every one of the plan's
    scenes; then the plan's rows without an episode yet."""
    wanted = [s for k in plan.obstacle_counts for r in range(plan.runs) for s in plan.seeds(k, r)]
    rows: list[str] = []
    for key, _ in done:
        if key not in rows and (key in plan.rows or all((key, s) in done for s in wanted)):
            rows.append(key)
    return rows + [key for key in plan.rows if key not in rows]


def summarise(
    plan: SetPlan, done: dict[tuple[str, int], dict], solved: frozenset | None = None
) -> SetSummary:
    """The summary of ``plan``'s episodes found in ``done`` (``(row, seed)`` -> episode);
    ``solved``: the set's frozen expert-solved seeds, if the protocol has them."""
    keys = set_rows(plan, done)
    wanted = {s for k in plan.obstacle_counts for r in range(plan.runs) for s in plan.seeds(k, r)}
    episodes = {
        key: [
            done[(key, s)]
            for k in plan.obstacle_counts
            for r in range(plan.runs)
            for s in plan.seeds(k, r)
            if (key, s) in done
        ]
        for key in keys
    }
    every = [ep for eps in episodes.values() for ep in eps]
    real = bool(every) and all("obstacles_real" in ep for ep in every)
    count_key = "obstacles_real" if real else "obstacles"
    differing = sum(1 for ep in every if real and ep["obstacles_real"] != ep["obstacles"])
    rows = []
    for key in keys:
        row = row_summary(key, episodes[key], plan.runs, count_key, solved)
        for other in keys:
            if other != key:
                row.paired[other] = Paired(**paired_with(episodes[other], episodes[key]))
        row.paired_vs_hcg = row.paired.get("hcg")
        if row.expert_solved_subset is not None and "hcg" in episodes and key != "hcg":
            on_hcg = [ep for ep in episodes["hcg"] if ep["seed"] in solved]
            on_row = [ep for ep in episodes[key] if ep["seed"] in solved]
            row.expert_solved_subset.paired_vs_hcg = Paired(**paired_with(on_hcg, on_row))
        rows.append(row)
    p = plan
    counts = list(p.obstacle_counts)
    protocol = SetProtocol(
        set=p.name,
        object_set=p.spec.object_set,
        split=p.spec.split,
        obstacle_counts=counts,
        scenes_per_count=p.scenes_per_count,
        runs=p.runs,
        seed=p.seed,
        seeds=f"{p.seed} + {SEED_RUN_STRIDE} run + {SEED_COUNT_STRIDE} obstacles + i, "
        f"i < {p.scenes_per_count}",
        episodes_per_row=p.episodes_per_row,
        obstacle_counts_from="scene" if real else "asked",
        episodes_with_other_count=differing if real else None,
        expert_solved=None if solved is None else len(solved.intersection(wanted)),
        horizon=p.spec.horizon,
        scenes_of=p.spec.scenes_of,
    )
    title = (
        f"{p.name}: {p.spec.label}, obstacles {counts[0]}-{counts[-1]}"
        if counts == list(range(counts[0], counts[-1] + 1))
        else f"{p.name}: {p.spec.label}, obstacles {counts}"
    )
    return SetSummary(p.name, title, protocol, rows)


def plan_episodes(plan: SetPlan, done: dict[tuple[str, int], dict]) -> dict[str, list[dict]]:
    """Per row of the set (``set_rows``) with any: its episodes of the plan's scenes found in
    ``done``."""
    wanted = [s for k in plan.obstacle_counts for r in range(plan.runs) for s in plan.seeds(k, r)]
    rows = {
        key: [done[(key, s)] for s in wanted if (key, s) in done] for key in set_rows(plan, done)
    }
    return {key: eps for key, eps in rows.items() if eps}


def paired_across(
    plan: SetPlan,
    done: dict[tuple[str, int], dict],
    other: SetPlan,
    other_done: dict[tuple[str, int], dict],
    solved: frozenset | None = None,
) -> dict:
    """A set playing another's scenes (``scenes_of``) paired with that set's rows, scene by
    scene (the same seeds, another rule): ``{"set": other's name, "rows": {row: {other row:
    {"all": Paired, "expert_solved": Paired or None}}}}`` as plain dicts."""
    mine, theirs = plan_episodes(plan, done), plan_episodes(other, other_done)
    out: dict = {}
    for key, eps in mine.items():
        out[key] = {}
        for ref, ref_eps in theirs.items():
            on = None
            if solved is not None:
                on = paired_with(
                    [ep for ep in ref_eps if ep["seed"] in solved],
                    [ep for ep in eps if ep["seed"] in solved],
                )
            out[key][ref] = {"all": paired_with(ref_eps, eps), "expert_solved": on}
    return {"set": other.name, "rows": out}


def summarise_set(
    plan: SetPlan, done: dict[tuple[str, int], dict], solved: frozenset | None = None
) -> dict:
    """``summarise``'s summary in the form ``results.json`` holds."""
    return summarise(plan, done, solved).to_dict()
