"""The evaluation's scene sets (``EVAL_SETS``), each of seeded scenes per obstacle count, every
row of a set on exactly the same scenes; their seeds come from the one seed map ``hcg.seeds``.

- ``validation``: procedural objects of the train split on seeds no training data uses; for
  every tuning decision (its own sizes and rows: ``eval.validation_*``).
- ``test``: held-out procedural objects (the test split); for reporting.
- ``household``: the held-out household meshes (test split); for reporting.

``set_plan`` turns the config's ``eval`` section into a set's plan and refuses rows the agent's
mode table does not know, sizes the seed layout cannot hold and validation seeds that meet the
training data's."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from hcg import seeds
from hcg.agent.modes import MODES, check_rows
from hcg.config import TrainConfig

# A row name of a policy from outside the mode table: it names files and table rows.
OWN_ROW = re.compile(r"[a-z][a-z0-9_-]{0,47}")
SEED_RUN_STRIDE = seeds.EVAL_RUN_STRIDE
SEED_COUNT_STRIDE = seeds.EVAL_COUNT_STRIDE
SET_SEED_SPAN = seeds.EVAL_SET_SPAN


@dataclass(frozen=True)
class EvalSet:
    """A named scene set: its objects, split, and where its seeds start (from ``eval.seed``)."""

    name: str
    object_set: str
    split: str
    seed_offset: int
    label: str


EVAL_SETS = {
    s.name: s
    for s in (
        EvalSet(
            "validation",
            "procedural",
            "train",
            seeds.EVAL_SET_OFFSETS["validation"],
            "procedural objects, train split",
        ),
        EvalSet(
            "test",
            "procedural",
            "test",
            seeds.EVAL_SET_OFFSETS["test"],
            "held-out procedural objects, test split",
        ),
        EvalSet(
            "household",
            "household",
            "test",
            seeds.EVAL_SET_OFFSETS["household"],
            "held-out household meshes, test split",
        ),
    )
}


@dataclass(frozen=True)
class SetPlan:
    """What one set evaluates: run r, obstacle count k holds seeds
    ``seed + 1000 r + 100 k + i`` for i < ``scenes_per_count``."""

    spec: EvalSet
    obstacle_counts: tuple[int, ...]
    scenes_per_count: int
    runs: int
    rows: tuple[str, ...]
    seed: int

    @property
    def name(self) -> str:
        return self.spec.name

    def seeds(self, obstacles: int, run: int) -> list[int]:
        return [
            seeds.eval_scene(self.seed, run, obstacles, i) for i in range(self.scenes_per_count)
        ]

    @property
    def episodes_per_row(self) -> int:
        return len(self.obstacle_counts) * self.runs * self.scenes_per_count


def set_plan(
    config: TrainConfig,
    name: str,
    rows: Sequence[str] | None = None,
    own: Sequence[str] = (),
) -> SetPlan:
    """The plan of set ``name`` from ``config.eval``; ``rows`` (agent modes, if given) replaces
    the set's rows. ``own`` names rows of policies from outside the mode table (a user's,
    ``hcg.eval.api``): they come first, and with them the set's configured rows are left out
    unless ``rows`` names some. Raises ValueError for unknown sets or rows, own rows named like
    a mode, sizes the seed layout cannot hold, and validation seeds that meet the training
    data's."""
    if name not in EVAL_SETS:
        raise ValueError(f"unknown eval set {name!r}; choose from {list(EVAL_SETS)}")
    e = config.eval
    spec = EVAL_SETS[name]
    if name == "validation":
        scenes, runs, default_rows = (
            e.validation_scenes_per_count,
            e.validation_runs,
            e.validation_rows,
        )
    elif name == "household":
        scenes, runs = e.household_scenes_per_count, e.household_runs
        default_rows = e.household_rows or e.rows
    else:
        scenes, runs, default_rows = e.scenes_per_count, e.runs, e.rows
    modes = tuple(rows) if rows else () if own else tuple(default_rows)
    check_rows(modes, "eval rows")
    for key in own:
        if not OWN_ROW.fullmatch(key) or key in MODES:
            raise ValueError(
                f"a policy's row name must match {OWN_ROW.pattern} and not be an agent mode "
                f"({list(MODES)}), got {key!r}"
            )
    chosen = tuple(own) + modes
    if len(set(chosen)) != len(chosen) or not chosen:
        raise ValueError(f"eval rows of {name!r} must be distinct and not empty: {list(chosen)}")
    if not 1 <= scenes <= SEED_COUNT_STRIDE:
        raise ValueError(f"{name}: scenes per count must be 1..{SEED_COUNT_STRIDE}, got {scenes}")
    if not 1 <= runs <= SET_SEED_SPAN // SEED_RUN_STRIDE:
        raise ValueError(f"{name}: runs must be 1..{SET_SEED_SPAN // SEED_RUN_STRIDE}, got {runs}")
    counts = tuple(int(k) for k in e.obstacle_counts)
    if not counts or any(not 0 <= k < SEED_RUN_STRIDE // SEED_COUNT_STRIDE for k in counts):
        raise ValueError(f"eval.obstacle_counts must be in 0..9, got {list(counts)}")
    plan = SetPlan(spec, counts, scenes, runs, chosen, seeds.eval_base(e.seed, name))
    if name == "validation":
        lo, hi = plan.seed, plan.seed + SET_SEED_SPAN
        for first, n, what in training_seed_ranges(config):
            if n > 0 and lo < first + n and first < hi:
                raise ValueError(
                    f"validation seeds {lo}..{hi - 1} meet the {what} training seeds "
                    f"{first}..{first + n - 1}; move eval.seed"
                )
    return plan


def training_seed_ranges(config: TrainConfig) -> list[tuple[int, int, str]]:
    """(first seed, count, what) of every scene the training data is made from: the expert
    datasets and the DAgger rounds (online actors draw hashed 64-bit seeds)."""
    c, d = config.collect, config.dagger
    ranges = [
        (seeds.CLUTTER_DATA, c.clutter_scenes, "clutter"),
        (seeds.SINGLE_DATA, c.single_scenes, "single-object"),
    ]
    for kind, rounds in (("clutter", d.rounds), ("single", d.single_rounds)):
        for r in range(1, rounds + 1):
            count = d.episodes if kind == "clutter" else d.single_episodes
            if count:
                ranges.append((seeds.dagger_first(kind, r), count, f"DAgger {kind} round {r}"))
    return ranges
