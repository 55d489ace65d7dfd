"""The evaluation's scene sets (``EVAL_SETS``), each of seeded scenes per obstacle count, every
row of a set on exactly the same scenes; their seeds come from the one seed map ``hcg.seeds``.

- ``validation``: held-out procedural objects of the validation split (the last 16 of the 80
  train objects; no stage trains on them: the presets train on split ``fit``), on seeds no
  training data uses; for every tuning decision (its own sizes and rows: ``eval.validation_*``).
- ``test``: held-out procedural objects (the test split); for reporting.
- ``household``: the held-out household meshes (test split); for reporting.
- ``test_paper_rule``: the test set's scenes (its seeds, objects and sizes) with 70-step
  episodes, for the original's test rule (``hcg_paper_rule``, its one row by default:
  ``eval.paper_rule_rows``); its expert-solved subset is the test set's
  (docs/evaluation.md#the-papers-test-rule).

``set_plan`` turns the config's ``eval`` section into a set's plan and refuses rows the agent's
mode table does not know, sizes the seed layout cannot hold, seeds that meet the training
data's or protocol 1.0's retired ranges, and a set whose objects the run trains on."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from hcg import seeds
from hcg.agent.modes import MODES, PAPER_HORIZON, check_rows
from hcg.config import TrainConfig

# Which parts of a set's objects each split holds (server/core/src/objects.rs): train is fit
# and validation; the household set has no validation split (its fit is its train split).
SPLIT_PARTS = {
    "fit": {"fit"},
    "validation": {"validation"},
    "train": {"fit", "validation"},
    "test": {"test"},
    "all": {"fit", "validation", "test"},
}


def shares_objects(set_a: str, split_a: str, set_b: str, split_b: str) -> bool:
    """Whether split ``split_a`` of object set ``set_a`` and ``split_b`` of ``set_b`` hold a
    common object."""
    return set_a == set_b and bool(SPLIT_PARTS[split_a] & SPLIT_PARTS[split_b])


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
    # Its pools' episode length (the pool option); None: the protocol's (``ENV_RULES``).
    horizon: int | None = None
    # Another set whose scenes (seeds, objects, sizes) and frozen expert-solved subset it plays.
    scenes_of: str | None = None

    @property
    def scenes(self) -> str:
        """The set whose scenes these are (itself, or ``scenes_of``)."""
        return self.scenes_of or self.name


EVAL_SETS = {
    s.name: s
    for s in (
        EvalSet(
            "validation",
            "procedural",
            "validation",
            seeds.EVAL_SET_OFFSETS["validation"],
            "held-out procedural objects, validation split",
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
        EvalSet(
            "test_paper_rule",
            "procedural",
            "test",
            seeds.EVAL_SET_OFFSETS["test"],
            f"the test set's scenes, {PAPER_HORIZON}-step episodes (the paper's test rule)",
            horizon=PAPER_HORIZON,
            scenes_of="test",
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
    a mode, sizes the seed layout cannot hold, seeds that meet the training data's or a
    retired range (``seeds.RETIRED_EVAL_SET_OFFSETS``), and a held-out set (validation, test)
    whose objects the run's training split (``collect.split``) holds."""
    if name not in EVAL_SETS:
        raise ValueError(f"unknown eval set {name!r}; choose from {list(EVAL_SETS)}")
    e = config.eval
    spec = EVAL_SETS[name]
    if name == "test_paper_rule":  # the test set's scenes, its own rows
        scenes, runs, default_rows = e.scenes_per_count, e.runs, e.paper_rule_rows
    elif name == "validation":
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
    plan = SetPlan(spec, counts, scenes, runs, chosen, seeds.eval_base(e.seed, spec.scenes))
    lo, hi = plan.seed, plan.seed + SET_SEED_SPAN
    for first, n, what in training_seed_ranges(config):
        if n > 0 and lo < first + n and first < hi:
            raise ValueError(
                f"{name} seeds {lo}..{hi - 1} meet the {what} training seeds "
                f"{first}..{first + n - 1}; move eval.seed"
            )
    for old, offset in seeds.RETIRED_EVAL_SET_OFFSETS.items():
        first = e.seed + offset
        if lo < first + SET_SEED_SPAN and first < hi:
            raise ValueError(
                f"{name} seeds {lo}..{hi - 1} meet protocol 1.0's retired {old} seeds "
                f"{first}..{first + SET_SEED_SPAN - 1}, which earlier tables read"
            )
    c = config.collect
    if name == "validation" and shares_objects(c.object_set, c.split, spec.object_set, spec.split):
        raise ValueError(
            f"the {name} set's objects ({spec.object_set}, split {spec.split}) are among "
            f"those this run trains on (collect.split {c.split!r}): train on split 'fit' "
            "(protocol 2.0's presets do); a run trained on 'train' holds the validation "
            "objects and can be scored on test and household only"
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
    for kind, rounds, count in (
        ("clutter", d.rounds, d.episodes),
        ("bc", d.bc_rounds, d.bc_episodes),
        ("single", d.single_rounds, d.single_episodes),
    ):
        for r in range(1, rounds + 1):
            if count:
                ranges.append((seeds.dagger_first(kind, r), count, f"DAgger {kind} round {r}"))
    return ranges
