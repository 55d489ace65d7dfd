"""The one seed map: which scene seeds each kind of episode plays, so that no two kinds meet.
A scene is a pure function of its seed (layout, target, start pose), so these numbers *are*
the datasets and the evaluation sets; changing one changes the scenes.

- Expert data (``hcg collect`` in the story): cluttered scenes from ``CLUTTER_DATA``,
  single-object scenes from ``SINGLE_DATA``, one seed per scene in order.
- DAgger round r (1-based): the plan-conditioned policy's clutter from ``DAGGER_FIRST +
  DAGGER_ROUND_STRIDE r``, BC's own clutter rounds ``DAGGER_BC_OFFSET`` above that, single
  objects ``DAGGER_SINGLE_OFFSET`` above it; each kind's round holds at most
  ``DAGGER_SPAN[kind]`` episodes (``dagger_seeds`` refuses more), so no two meet.
- Evaluation sets: from ``eval.seed`` + the set's offset (``EVAL_SET_OFFSETS``); run r,
  obstacle count k, scene i is ``base + EVAL_RUN_STRIDE r + EVAL_COUNT_STRIDE k + i``, so a set
  spans ``EVAL_SET_SPAN`` seeds. ``eval.seed`` defaults to 500_000: every set lies between the
  clutter data and the single-object data. Protocol 2.0 moved test and validation to fresh
  ranges (test 800_000.., validation 900_000..); protocol 1.0's (``RETIRED_EVAL_SET_OFFSETS``:
  test 500_000.., validation 700_000..) are read by no set now, so 2.0's test scenes are
  scenes no earlier table read.
- Branch labels (``hcg.train.branch_critic``): clutter scenes of the run's training objects
  from ``BRANCH_LABELS``, laid out as an evaluation set (``eval_scene``), above every DAgger
  round a preset can run.
- Single-object RL fine-tune (``hcg.train.single_rl``): obstacle-free scenes of the run's
  training objects from ``SINGLE_RL``, wave w's env i playing ``SINGLE_RL + w * envs + i``,
  at most ``SINGLE_RL_SPAN`` episodes, above the branch labels'.
- Envs of a batch with no counted episode play ``last seed + PAD_OFFSET + j``.

Online actors draw hashed 64-bit seeds (``hcg.envs``), not from this map."""

from __future__ import annotations

CLUTTER_DATA = 0
SINGLE_DATA = 1_000_000
DAGGER_FIRST = 2_000_000
DAGGER_ROUND_STRIDE = 100_000
DAGGER_BC_OFFSET = 25_000
DAGGER_SINGLE_OFFSET = 50_000
DAGGER_OFFSETS = {"clutter": 0, "bc": DAGGER_BC_OFFSET, "single": DAGGER_SINGLE_OFFSET}
DAGGER_SPAN = {  # a round's seeds of each kind end where the next kind's begin
    "clutter": DAGGER_BC_OFFSET,
    "bc": DAGGER_SINGLE_OFFSET - DAGGER_BC_OFFSET,
    "single": DAGGER_ROUND_STRIDE - DAGGER_SINGLE_OFFSET,
}
EVAL_SET_OFFSETS = {"validation": 400_000, "test": 300_000, "household": 100_000}
# Protocol 1.0's offsets of the sets 2.0 moved: no set plays them (``hcg.eval.sets`` refuses a
# set that meets them), so the seeds an earlier table read are not read again as fresh.
RETIRED_EVAL_SET_OFFSETS = {"test": 0, "validation": 200_000}
EVAL_RUN_STRIDE = 1000
EVAL_COUNT_STRIDE = 100
EVAL_SET_SPAN = 100_000
PAD_OFFSET = 10_000
BRANCH_LABELS = 5_000_000  # DAgger round r starts at 2_000_000 + 100_000 r: r < 30 stays below
SINGLE_RL = 6_000_000  # the branch labels' span 5_000_000 .. 5_100_000 lies below
SINGLE_RL_SPAN = 1_000_000
DATA_FIRST = {"clutter": CLUTTER_DATA, "single": SINGLE_DATA}


def data_seeds(kind: str, scenes: int) -> range:
    """The expert dataset's scene seeds of ``kind`` ("clutter" or "single")."""
    return range(DATA_FIRST[kind], DATA_FIRST[kind] + scenes)


def dagger_first(kind: str, round_index: int) -> int:
    """The first scene seed of DAgger round ``round_index`` (1-based) for ``kind``: "clutter"
    (the plan-conditioned policy's rounds), "bc" (BC's own) or "single"."""
    if kind not in DAGGER_OFFSETS:
        raise ValueError(f"unknown DAgger kind {kind!r}; choose from {list(DAGGER_OFFSETS)}")
    return DAGGER_FIRST + DAGGER_ROUND_STRIDE * round_index + DAGGER_OFFSETS[kind]


def dagger_seeds(kind: str, round_index: int, count: int) -> range:
    """The ``count`` scene seeds of DAgger round ``round_index`` for ``kind``; a ValueError
    when they would run into the next kind's (more than ``DAGGER_SPAN[kind]``)."""
    first = dagger_first(kind, round_index)
    if not 0 <= count <= DAGGER_SPAN[kind]:
        raise ValueError(
            f"a DAgger {kind} round holds 0..{DAGGER_SPAN[kind]} episodes, not {count}"
        )
    return range(first, first + count)


def eval_base(seed: int, set_name: str) -> int:
    """The first seed of evaluation set ``set_name`` for ``eval.seed = seed``."""
    return seed + EVAL_SET_OFFSETS[set_name]


def eval_scene(base: int, run: int, obstacles: int, index: int) -> int:
    """Scene ``index`` of run ``run`` with ``obstacles`` obstacles of a set starting at
    ``base``."""
    return base + EVAL_RUN_STRIDE * run + EVAL_COUNT_STRIDE * obstacles + index


def padding(last: int, count: int) -> list[int]:
    """Seeds for ``count`` envs that play no counted episode after the seed ``last``."""
    return [last + PAD_OFFSET + j for j in range(count)]
