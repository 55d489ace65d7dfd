"""The evaluation protocol as a named, versioned thing (docs/evaluation.md#the-protocol), so that
numbers from different people are comparable: ``NAME`` at ``VERSION`` fixes the scene sets (their
objects, splits and seed ranges), the obstacle counts and the standard sizes, the env's rules
(horizon, points, grasp trigger, success lift, action bounds), the expert's planning budget, what
every row means (the mode table, ``hcg.agent.modes``) and the statistics. ``definition()`` holds
all of it; ``digest()`` is a SHA-256 over it and the frozen lists of the scenes the expert solves
(``expert_solved``). The committed ``protocol_lock.json`` keeps, per version, the digest it was
released with, and the lists; ``tests/test_protocol.py`` fails when the definition changes and
the version does not. ``python -m hcg protocol`` prints it; ``--freeze ADDRESS`` recomputes the
expert-solved lists on a server (after a version bump) and writes the lock.

An evaluation records the protocol it ran (``conformance``): the name, version and digest, and
whether its sizes, pool options and the server's rules and planner are the protocol's. Results
whose ``conforms`` is false are still honest tables, of another protocol: compare them only
with results of the same settings.

Versions (docs/evaluation.md#the-protocol): 1.0 held validation on the train objects and test
on seeds 500_000..; 2.0 holds validation out (split ``validation``: objects no stage trains on,
the presets training on split ``fit``), moves test and validation to fresh seed ranges and
reports every set also on its expert-solved subset; 2.1 adds, leaving 2.0's sets, rows and
frozen lists as they were, the set ``test_paper_rule`` (the test set's scenes with 70-step
episodes, its expert-solved subset the test set's) and the row ``hcg_paper_rule`` (the
original's test rule; docs/evaluation.md#the-papers-test-rule). A bump keeps the earlier
version in the lock's ``history`` (its definition, expert-solved lists and who froze them), so
``definition("1.0")`` and ``python -m hcg protocol --version 1.0`` still print it and its
digest still checks (``released_definition``). A bump that only adds (new sets of scenes already
frozen, new rows) carries the earlier version's expert-solved lists (``carry_lists``, ``python
-m hcg protocol --carry``) rather than freezing them again."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from hcg import seeds
from hcg.agent.modes import MODES, RULE_FIELDS
from hcg.config import TrainConfig, load
from hcg.eval.sets import EVAL_SETS

NAME = "hcg-clutter"
VERSION = "2.1"
LOCK = Path(__file__).with_name("protocol_lock.json")
# The preset whose eval section and scene options are the protocol's standard sizes.
STANDARD_PRESET = "cpu-small"
# The env's automatic grasp trigger: a grasp step once this many aggregated target points lie
# between the fingers (the server's default, server/core/src/config.rs). Its one place in the
# definition; every row plays under it, so changing it is a version bump.
GRASP_TRIGGER_POINTS = 30
# The objects every training stage draws from (collect, DAgger, online: ``collect.split``):
# the train objects less the validation ones, so that validation, like test, sees objects no
# stage trained on.
TRAINING = {"object_set": "procedural", "split": "fit"}
# The env's rules as the server's EnvConfig defaults hold them (server/core/src/config.rs);
# an evaluation checks the pools' options and the server's info against them.
ENV_RULES = {
    "grasp_trigger_points": GRASP_TRIGGER_POINTS,
    "horizon": 50,
    "control_period_s": 0.15,
    "success_lift_m": 0.04,
    "max_translation_m": 0.1,
    "max_rotation_rad": 0.5235987755982988,
    "terminations": {
        "success": "the target lifted success_lift_m above its rest height, held in the hand",
        "collision": "the arm or hand touched an obstacle or the table hard enough to count",
        "failed_grasp": "the fingers closed (asked, or the trigger) and the target was not held",
        "dropped": "the target fell out of the hand while lifting",
        "timeout": "horizon steps without another ending (truncated)",
        "unstable": "the simulator's state became invalid (truncated; not the task)",
    },
    "grasp": "a grasp step closes the fingers and lifts; asked by the policy, or automatic "
    "once grasp_trigger_points aggregated target points lie between the fingers",
}
# The expert rows' planner: an iteration budget (the same plans on any machine, under any load).
EXPERT_PLANNER = {"mode": "iterations", "planning_iterations": 240}
STATISTICS = {
    "interval": "95% Wilson score interval over the row's episodes",
    "paired": "two-sided exact McNemar test on the scenes only one of two rows solved",
    "spread": "mean ± std of the per-run rates; reward mean ± standard error",
    "subset": "every set's rows again on its frozen expert-solved scenes (the paper's "
    "protocol), with their intervals, episode counts and endings",
}
# The row whose successes define each set's frozen expert-solved scenes.
SOLVER_ROW = "open_loop_expert"


def standard_config() -> TrainConfig:
    return load(STANDARD_PRESET)


def set_sizes(config: TrainConfig) -> dict[str, dict]:
    """Per set: scenes per obstacle count and runs, as ``config.eval`` asks."""
    e = config.eval
    return {
        "validation": {
            "scenes_per_count": e.validation_scenes_per_count,
            "runs": e.validation_runs,
        },
        "test": {"scenes_per_count": e.scenes_per_count, "runs": e.runs},
        "household": {"scenes_per_count": e.household_scenes_per_count, "runs": e.household_runs},
        # The test set's scenes (``hcg.eval.sets``): its sizes.
        "test_paper_rule": {"scenes_per_count": e.scenes_per_count, "runs": e.runs},
    }


def set_horizon(name: str) -> int:
    """The episode length set ``name``'s pools run (its own, else the protocol's)."""
    declared = EVAL_SETS[name].horizon
    return ENV_RULES["horizon"] if declared is None else declared


def set_definition(name: str, sizes: dict) -> dict:
    """What the protocol fixes of set ``name``; a horizon and a borrowed scene set only where
    the set declares them (so 2.0's sets read as 2.0 defined them)."""
    s = EVAL_SETS[name]
    out = {
        "object_set": s.object_set,
        "split": s.split,
        "label": s.label,
        "seed_offset": s.seed_offset,
        **sizes,
    }
    if s.horizon is not None:
        out["horizon"] = s.horizon
    if s.scenes_of is not None:
        out["scenes_of"] = s.scenes_of
    return out


def row_definition(m) -> dict:
    """What the protocol fixes of a mode: its table entry less its name and networks, the
    rule fields (``hcg.agent.modes.RULE_FIELDS``) only where it sets them (so 2.0's rows read
    as 2.0 defined them)."""
    return {
        k: v
        for k, v in dataclasses.asdict(m).items()
        if k not in ("name", "needs") and not (k in RULE_FIELDS and not v)
    }


def scene_settings(config: TrainConfig) -> dict:
    """What of ``config`` decides the scenes and the observation: the eval seed, the obstacle
    counts, the pool options (the grasp trigger is the env's rule, ``trigger``)."""
    options = config.scene_options()
    return {
        "eval_seed": config.eval.seed,
        "obstacle_counts": list(config.eval.obstacle_counts),
        "num_points": options["num_points"],
        "max_target_points": options["max_target_points"],
    }


def trigger(config: TrainConfig) -> int:
    """The grasp trigger ``config``'s pools run with (None: the server's default, which
    ``conformance`` checks against the pools' echoed options)."""
    value = config.collect.grasp_trigger_points
    return GRASP_TRIGGER_POINTS if value is None else int(value)


def training(config: TrainConfig) -> dict:
    """The objects ``config``'s stages train on."""
    return {"object_set": config.collect.object_set, "split": config.collect.split}


def definition(version: str | None = None) -> dict:
    """Everything the protocol fixes, as plain JSON values; ``version``: an earlier one, as
    the lock's history keeps it (ValueError if it keeps none)."""
    if version not in (None, VERSION):
        return released_definition(version)["definition"]
    config = standard_config()
    return {
        "name": NAME,
        "sets": {name: set_definition(name, set_sizes(config)[name]) for name in EVAL_SETS},
        "seeds": {
            "scene": "eval_seed + set offset + run_stride * run + count_stride * obstacles + i",
            "run_stride": seeds.EVAL_RUN_STRIDE,
            "count_stride": seeds.EVAL_COUNT_STRIDE,
            "set_span": seeds.EVAL_SET_SPAN,
        },
        "scenes": scene_settings(config),
        "training": TRAINING,
        "env": ENV_RULES,
        "expert_planner": EXPERT_PLANNER,
        "rows": {name: row_definition(m) for name, m in MODES.items()},
        "solver_row": SOLVER_ROW,
        "statistics": STATISTICS,
    }


def canonical(value) -> bytes:
    return json.dumps(value, sort_keys=True, separators=(",", ":")).encode()


def digest(expert_solved: dict[str, list[int]] | None = None) -> str:
    """SHA-256 over the definition and the expert-solved lists (the lock's, by default)."""
    solved = read_lock()["expert_solved"] if expert_solved is None else expert_solved
    return digest_of(definition(), solved)


def digest_of(definition_: dict, expert_solved_: dict) -> str:
    return hashlib.sha256(
        canonical({"definition": definition_, "expert_solved": expert_solved_})
    ).hexdigest()


def versions() -> list[str]:
    """Every version the lock knows: the earlier ones its history keeps, then the current."""
    lock = read_lock()
    return sorted(
        set(lock.get("history", {})) | ({lock["version"]} if lock.get("version") else set())
    )


def released_definition(version: str) -> dict:
    """An earlier version as the lock's history keeps it: ``{"definition", "expert_solved",
    "expert_solved_by"}``, checked against the digest it was released with."""
    lock = read_lock()
    kept = lock.get("history", {}).get(version)
    if kept is None:
        raise ValueError(f"protocol {NAME} keeps no version {version!r}; known: {versions()}")
    released = lock["digests"].get(version)
    if digest_of(kept["definition"], kept["expert_solved"]) != released:
        raise ValueError(f"the lock's history of {NAME} {version} does not give its digest")
    return kept


def read_lock() -> dict:
    """The committed lock: ``{"name", "version", "digests": {version: sha256},
    "definition": {...}, "expert_solved": {set: [seeds]}, "expert_solved_by": {...},
    "history": {version: {"definition", "expert_solved", "expert_solved_by"}}}`` (history:
    the earlier versions)."""
    if not LOCK.exists():
        return {"name": NAME, "version": None, "digests": {}, "expert_solved": {}}
    return json.loads(LOCK.read_text())


def write_lock(expert_solved: dict[str, list[int]], solved_by: dict) -> dict:
    """Writes the lock for ``VERSION`` with these expert-solved lists and its definition.
    Refuses to give a released version a second digest: bump ``VERSION`` first. On a bump the
    lock's earlier version moves to its ``history`` with the definition the lock kept for it
    (``definition()`` no longer computes it)."""
    lock = read_lock()
    new = digest(expert_solved)
    released = lock.get("digests", {}).get(VERSION)
    if released is not None and released != new:
        raise ValueError(
            f"protocol {NAME} {VERSION} was released with digest {released[:12]}; this "
            f"definition gives {new[:12]}: bump VERSION in hcg/eval/protocol.py"
        )
    history = dict(lock.get("history", {}))
    previous = lock.get("version")
    if previous not in (None, VERSION) and previous not in history:
        kept = lock.get("definition")
        if kept is None or digest_of(kept, lock["expert_solved"]) != lock["digests"][previous]:
            raise ValueError(
                f"the lock keeps no definition of {NAME} {previous} that gives its digest, so "
                "the bump would lose it: add it to the lock's history first"
            )
        history[previous] = {
            "definition": kept,
            "expert_solved": lock["expert_solved"],
            "expert_solved_by": lock.get("expert_solved_by", {}),
        }
    lock = {
        "name": NAME,
        "version": VERSION,
        "digests": {**lock.get("digests", {}), VERSION: new},
        "definition": definition(),
        "expert_solved": {k: sorted(int(s) for s in v) for k, v in expert_solved.items()},
        "expert_solved_by": solved_by,
        "history": history,
    }
    LOCK.write_text(json.dumps(lock, indent=1) + "\n")
    return lock


def carry_lists() -> dict:
    """Writes the lock for ``VERSION`` with the expert-solved lists (and who froze them) of
    the version the lock holds now: for a bump that adds sets of scenes already frozen and
    rows, and changes no set's scenes (``tests/test_eval_policy.py`` checks that 2.1 keeps
    2.0's)."""
    lock = read_lock()
    solved_by = dict(lock.get("expert_solved_by", {}))
    if lock.get("version") not in (None, VERSION):
        solved_by["carried_from"] = lock["version"]
    return write_lock(lock["expert_solved"], solved_by)


def frozen_sets() -> list[str]:
    """The sets whose expert-solved scenes the lock freezes (a set playing another's scenes
    has that set's)."""
    return [name for name, s in EVAL_SETS.items() if s.scenes_of is None]


def expert_solved(set_name: str) -> frozenset[int] | None:
    """The frozen seeds the protocol's expert solves in ``set_name`` (None if not frozen); a
    set playing another's scenes (``scenes_of``) has that set's."""
    spec = EVAL_SETS.get(set_name)
    key = spec.scenes if spec is not None else set_name
    solved = read_lock().get("expert_solved", {}).get(key)
    return None if solved is None else frozenset(int(s) for s in solved)


def conformance(config: TrainConfig, sets, pool_options: dict | None, server_info=None) -> dict:
    """What an evaluation with ``config`` on ``sets`` ran: the protocol's name, version and
    digest, and ``conforms`` with the reasons it does not (``differs``): sizes, scene settings,
    pool options (``pool_options``: a pool's options as created, if any was) and the server's
    rules and planner (``server_info``: its GetServerInfoResponse)."""
    standard = standard_config()
    differs = []
    sizes, want = set_sizes(config), set_sizes(standard)
    for name in sets:
        if sizes[name] != want[name]:
            differs.append(f"{name} sizes {sizes[name]} (protocol {want[name]})")
    mine, theirs = scene_settings(config), scene_settings(standard)
    for key, value in mine.items():
        if value != theirs[key]:
            differs.append(f"{key} {value} (protocol {theirs[key]})")
    if trigger(config) != GRASP_TRIGGER_POINTS:
        differs.append(f"grasp_trigger_points {trigger(config)} (protocol {GRASP_TRIGGER_POINTS})")
    if training(config) != TRAINING:
        t = training(config)
        differs.append(
            f"trained on {t['object_set']} objects, split {t['split']} (protocol "
            f"{TRAINING['object_set']}, split {TRAINING['split']}: no stage on validation "
            "objects)"
        )
    if pool_options is not None:
        if pool_options.get("horizon") not in (None, ENV_RULES["horizon"]):
            differs.append(f"horizon {pool_options['horizon']} (protocol {ENV_RULES['horizon']})")
        # Per set, the horizons its pools echoed: the set's own (``set_horizon``) and no other.
        for name, seen in (pool_options.get("horizons") or {}).items():
            seen = [seen] if isinstance(seen, int) else list(seen)
            want = set_horizon(name) if name in EVAL_SETS else ENV_RULES["horizon"]
            if any(h != want for h in seen):
                differs.append(f"{name} horizon {seen} (protocol {want})")
        echoed = pool_options.get("grasp_trigger_points")
        if echoed not in (None, GRASP_TRIGGER_POINTS):
            differs.append(
                f"pools' grasp_trigger_points {echoed} (protocol {GRASP_TRIGGER_POINTS})"
            )
    if server_info is not None:
        for key in ("max_translation_m", "max_rotation_rad", "control_period_s"):
            value = getattr(server_info, key, None)
            if value and abs(value - ENV_RULES[key]) > 1e-9:
                differs.append(f"server {key} {value} (protocol {ENV_RULES[key]})")
        budget = getattr(server_info, "planning_iterations", 0)
        if budget != EXPERT_PLANNER["planning_iterations"]:
            said = f"{budget} planning iterations" if budget else "a wall-clock planner"
            differs.append(
                f"server's expert plans with {said} "
                f"(protocol {EXPERT_PLANNER['planning_iterations']} iterations)"
            )
    lock = read_lock()
    released = lock.get("digests", {}).get(VERSION)
    current = digest()
    if released != current:
        differs.append(f"this client's definition ({current[:12]}) is not {VERSION}'s released one")
    return {
        "name": NAME,
        "version": VERSION,
        "digest": current,
        "conforms": not differs,
        "differs": differs,
    }
