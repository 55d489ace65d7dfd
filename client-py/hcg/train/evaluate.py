"""The evaluation protocol: named scene sets (``EVAL_SETS``), each of seeded scenes per obstacle
count, every row of a set on exactly the same scenes.

- ``validation``: procedural objects of the train split on seeds no training data uses; for
  every tuning decision (its own sizes and rows: ``eval.validation_*``).
- ``test``: held-out procedural objects (the test split); for reporting.
- ``household``: the held-out household meshes (test split); for reporting.

Per set, ``OUT/<set>/``: ``results.json``, ``results.md`` (success and collision rates with 95%
Wilson score intervals over the row's episodes, mean ± std over runs, reward ± standard error,
the episode endings, success by obstacle count, paired comparisons with HCG on the same scenes),
``episodes.jsonl`` (one line per episode: a rerun skips what is there) and ``eval_bars.png``.
``OUT/results.json`` and ``OUT/results.md`` hold every set, ``OUT/eval_bars.png`` compares them,
``OUT/latent_plans.png`` draws the sampled plans of the first test scene, the ``hcg`` row of
the test set carries the measured spread of its sampled plans (``latent_spread``), and
``OUT/<set>/videos/<row>.mp4`` shows a few episodes of each row (``hcg.train.video``)."""

from __future__ import annotations

import json
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import hcg
from hcg.eval.stats import (  # noqa: F401  (moving to hcg.eval)
    Z_95,
    mcnemar_exact,
    mean_se,
    paired_with,
    rate,
    wilson_interval,
)
from hcg.train.agent import MODE_NAMES, MODES, Agent, imagine_latent_plans
from hcg.train.config import TrainConfig
from hcg.train.dagger import torch_threads
from hcg.train.networks import Networks, load_networks, seeded_networks
from hcg.train.progress import progress_bar
from hcg.train.video import record_row_videos

METRICS = ("success", "collision", "reward")
# Episode endings in table order (the env's termination names); others found are appended.
ENDINGS = ("success", "collision", "timeout", "failed_grasp", "dropped", "unstable")
# The env's info key for the number of obstacles a scene really holds, when the server reports
# one; without it episodes carry the count asked for.
REAL_OBSTACLES_KEYS = ("num_obstacles", "obstacles")
SEED_RUN_STRIDE, SEED_COUNT_STRIDE, SET_SEED_SPAN = 1000, 100, 100_000
# Seeds of the expert data (hcg.pipeline: clutter from 0, single objects from 1_000_000).
CLUTTER_SEED, SINGLE_SEED = 0, 1_000_000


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
        EvalSet("validation", "procedural", "train", 200_000, "procedural objects, train split"),
        EvalSet("test", "procedural", "test", 0, "held-out procedural objects, test split"),
        EvalSet("household", "household", "test", 100_000, "held-out household meshes, test split"),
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
        base = self.seed + SEED_RUN_STRIDE * run + SEED_COUNT_STRIDE * obstacles
        return [base + i for i in range(self.scenes_per_count)]

    @property
    def episodes_per_row(self) -> int:
        return len(self.obstacle_counts) * self.runs * self.scenes_per_count


def row_name(mode: str) -> str:
    return MODE_NAMES.get(mode, mode)


def set_plan(config: TrainConfig, name: str, rows: Sequence[str] | None = None) -> SetPlan:
    """The plan of set ``name`` from ``config.eval``; ``rows`` (if given) replaces the set's
    rows. Raises ValueError for unknown sets or rows, sizes the seed layout cannot hold, and
    validation seeds that meet the training data's."""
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
    chosen = tuple(rows) if rows else tuple(default_rows)
    unknown = [r for r in chosen if r not in MODES]
    if unknown:
        raise ValueError(f"unknown eval rows {unknown}; choose from {list(MODES)}")
    if len(set(chosen)) != len(chosen) or not chosen:
        raise ValueError(f"eval rows of {name!r} must be distinct and not empty: {list(chosen)}")
    if not 1 <= scenes <= SEED_COUNT_STRIDE:
        raise ValueError(f"{name}: scenes per count must be 1..{SEED_COUNT_STRIDE}, got {scenes}")
    if not 1 <= runs <= SET_SEED_SPAN // SEED_RUN_STRIDE:
        raise ValueError(f"{name}: runs must be 1..{SET_SEED_SPAN // SEED_RUN_STRIDE}, got {runs}")
    counts = tuple(int(k) for k in e.obstacle_counts)
    if not counts or any(not 0 <= k < SEED_RUN_STRIDE // SEED_COUNT_STRIDE for k in counts):
        raise ValueError(f"eval.obstacle_counts must be in 0..9, got {list(counts)}")
    plan = SetPlan(spec, counts, scenes, runs, chosen, e.seed + spec.seed_offset)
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
    from hcg.train.dagger import round_seeds

    c, d = config.collect, config.dagger
    ranges = [
        (CLUTTER_SEED, c.clutter_scenes, "clutter"),
        (SINGLE_SEED, c.single_scenes, "single-object"),
    ]
    for kind, rounds in (("clutter", d.rounds), ("single", d.single_rounds)):
        for r in range(1, rounds + 1):
            seeds = round_seeds(config, kind, r)
            if seeds:
                ranges.append((seeds[0], len(seeds), f"DAgger {kind} round {r}"))
    return ranges


# -- statistics ----------------------------------------------------------------------------------


def endings_table(episodes: Sequence[dict]) -> dict[str, dict]:
    """Per termination name (``ENDINGS`` first, then any other found, in order of first
    appearance): ``{"count", "fraction"}`` of the episodes."""
    names = list(ENDINGS)
    for ep in episodes:
        t = str(ep.get("termination", ""))
        if t not in names:
            names.append(t)
    n = len(episodes)
    out = {}
    for name in names:
        count = sum(1 for ep in episodes if str(ep.get("termination", "")) == name)
        out[name] = {"count": count, "fraction": count / n if n else None}
    return out


# -- plan diversity ------------------------------------------------------------------------------


def _mean_pairwise(x: np.ndarray) -> float:
    """Mean Euclidean distance over the pairs of rows of ``x`` (n, d); 0 for one row."""
    n = len(x)
    if n < 2:
        return 0.0
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    return float(d[np.triu_indices(n, 1)].mean())


@torch.no_grad()
def latent_spread(
    agent: Agent,
    obs: dict,
    world_from_ee: np.ndarray,
    env_ids: Sequence[int] | None = None,
    steps: int = 12,
) -> dict:
    """How different the sampler's latent plans are: for each env in ``env_ids`` (default all)
    the agent samples its ``online.num_latents`` latents and rolls each ``steps`` steps through
    the policy (``imagine_latent_plans``). Per scene: the mean pairwise distance (m) of the
    final grasp-centre positions (``end_spread_m``) and of the predicted goal positions
    (``goal_spread_m``), how far the grasp centre travels (``travel_m``, mean over latents),
    and the span of the critic's values (``q_span``, max - min); the summary means them over
    the scenes (``latent_spread_summary``)."""
    world_from_ee = np.asarray(world_from_ee)
    ids = range(len(world_from_ee)) if env_ids is None else env_ids
    per_scene = []
    for i in ids:
        paths, goals, q, _ = imagine_latent_plans(agent, obs, world_from_ee[i], int(i), steps)
        per_scene.append(
            {
                "end_spread_m": _mean_pairwise(paths[:, -1]),
                "goal_spread_m": _mean_pairwise(goals[:, :3, 3]),
                "travel_m": float(np.linalg.norm(paths[:, -1] - paths[:, 0], axis=-1).mean()),
                "q_span": float(np.max(q) - np.min(q)),
                "latents": len(q),
                "latent_scale": agent.latent_scale,
                "learned_prior": agent.nets.sampler.prior is not None,
            }
        )
    return latent_spread_summary(per_scene, steps)


def latent_spread_summary(per_scene: Sequence[dict], steps: int = 12) -> dict:
    """Means over scenes of ``latent_spread``'s per-scene values (kept under ``per_scene``)."""
    per_scene = list(per_scene)
    out: dict = {"scenes": len(per_scene), "steps": steps, "per_scene": per_scene}
    out["latents"] = per_scene[0]["latents"] if per_scene else None
    out["latent_scale"] = per_scene[0].get("latent_scale", 1.0) if per_scene else None
    out["learned_prior"] = bool(per_scene and per_scene[0].get("learned_prior", False))
    for key in ("end_spread_m", "goal_spread_m", "travel_m", "q_span"):
        values = [s[key] for s in per_scene]
        out[key] = float(np.mean(values)) if values else None
    out["q_span_max"] = max((s["q_span"] for s in per_scene), default=None)
    return out


# -- running episodes ----------------------------------------------------------------------------


def eval_env(address: str, config: TrainConfig, plan: SetPlan, obstacles: int):
    """One pool for a set's scenes with ``obstacles`` obstacles (asked as min = max)."""
    e, c = config.eval, config.collect
    envs = max(1, min(e.envs, plan.scenes_per_count * plan.runs))
    return hcg.make_vec(
        address,
        envs,
        seed=plan.seed,
        object_set=plan.spec.object_set,
        split=plan.spec.split,
        min_obstacles=obstacles,
        max_obstacles=obstacles,
        num_points=c.num_points,
        max_target_points=c.max_target_points,
        grasp_trigger_points=c.grasp_trigger_points,
    )


def real_obstacles(info: dict, i: int) -> int | None:
    """The obstacles env ``i``'s scene really holds, if the env's info reports them."""
    for key in REAL_OBSTACLES_KEYS:
        if key in info:
            return int(np.asarray(info[key])[i])
    return None


def reset_some(env, seeds: Sequence[int]):
    """Resets envs 0..len(seeds)-1 to ``seeds`` (the others keep their state)."""
    mask = np.arange(env.num_envs) < len(seeds)
    if mask.all():
        return env.reset(seed=[int(s) for s in seeds])
    return env.reset(seed=[int(s) for s in seeds], options={"reset_mask": mask})


def run_episodes(
    env, agent: Agent, seeds: Sequence[int], on_episode: Callable[[dict], None] | None = None
) -> list[dict]:
    """One episode per seed, acted by ``agent``. The first ``num_envs`` seeds start together;
    whenever an env's episode ends it takes the next seed (a masked reset), so no env runs
    scenes nobody counts while seeds are left. Returns the episodes in the order of ``seeds``;
    ``on_episode`` sees each as it ends."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        return []
    b = env.num_envs
    horizon = int(env.pool_options.horizon)
    start = seeds[:b]
    # Envs beyond the seeds run a scene no episode counts.
    padded = start + [start[-1] + 10_000 + i for i in range(b - len(start))]
    obs, info = env.reset(seed=padded)
    agent.begin(np.ones(b, bool))
    slot = np.full(b, -1, np.int64)  # index into seeds of each env's episode, -1: none
    slot[: len(start)] = np.arange(len(start))
    pending = deque(range(len(start), len(seeds)))
    total = np.zeros(b)
    age = np.zeros(b, np.int64)
    results: list[dict | None] = [None] * len(seeds)
    while (slot >= 0).any():
        active = slot >= 0
        actions, grasp = agent.act(obs, info, env, active)
        obs, reward, term, trunc, info = env.step(actions, grasp=grasp)
        total[active] += reward[active]
        age[active] += 1
        ended = np.flatnonzero(active & (term | trunc))
        for i in ended:
            ep = {
                "seed": seeds[slot[i]],
                "success": float(info["success"][i]),
                "collision": float(info["collision"][i]),
                "reward": float(total[i]),
                "steps": int(info["step"][i]),
                "termination": str(info["termination_name"][i]),
            }
            real = real_obstacles(info, i)
            if real is not None:
                ep["obstacles_real"] = real
            results[slot[i]] = ep
            slot[i] = -1
            if on_episode is not None:
                on_episode(ep)
        stuck = (slot >= 0) & (age > horizon + 1)
        if stuck.any():
            raise RuntimeError(f"episodes of seeds {[seeds[j] for j in slot[stuck]]} did not end")
        refill = ended[: len(pending)]
        if len(refill):
            mask = np.zeros(b, bool)
            mask[refill] = True
            nxt = [pending.popleft() for _ in refill]
            obs, info = env.reset(seed=[seeds[j] for j in nxt], options={"reset_mask": mask})
            agent.begin(mask)
            slot[refill] = nxt
            total[refill] = 0.0
            age[refill] = 0
    return [r for r in results if r is not None]


def make_agent(mode, nets, untrained, config, env, device, seed: int) -> Agent:
    networks = untrained if mode == "untrained" else nets
    return Agent(
        networks, "hcg" if mode == "untrained" else mode, config, env.num_envs, device, seed
    )


def read_episodes(path: Path) -> dict[tuple[str, int], dict]:
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                ep = json.loads(line)
                done[(ep["mode"], ep["seed"])] = ep
    return done


def diversity_quota(total: int, counts: Sequence[int]) -> dict[int, int]:
    """``total`` scenes spread over the obstacle counts, the first counts taking the rest."""
    n = len(counts)
    return {k: total // n + (1 if j < total % n else 0) for j, k in enumerate(counts)}


@dataclass(frozen=True)
class EvalUnit:
    """One unit of the protocol, run exactly so wherever it runs: set ``plan``'s scenes with
    ``obstacles`` obstacles, every row in order on one pool of ``eval.envs`` envs, each row's
    agent seeded with ``plan.seed + obstacles`` and fed the row's seeds in order; then (on the
    same pool) the latent-plan picture's data and ``spread_scenes`` scenes of the plan spread.
    ``done`` holds the ``(mode, seed)`` pairs already evaluated (skipped).

    Closed-loop results depend on the batch (which scenes share it, in which order) and on
    torch's thread count, so a distributed evaluation (``hcg.distributed.evaluate``) runs whole
    units with the same thread count to match a one-machine evaluation bit for bit."""

    plan: SetPlan
    obstacles: int
    done: frozenset = frozenset()
    spread_scenes: int = 0
    picture: bool = False


def evaluate_unit(
    address: str,
    config: TrainConfig,
    unit: EvalUnit,
    nets: Networks,
    untrained: Networks,
    device: torch.device,
    on_episode: Callable[[dict], None],
) -> dict:
    """Runs ``unit`` against the server at ``address``; ``on_episode`` sees each labelled
    episode as it ends. Returns ``{"spread": [per-scene spreads], "picture": arrays or None,
    "wall_s": seconds}``."""
    plan, k = unit.plan, unit.obstacles
    started = time.perf_counter()
    out: dict = {"spread": [], "picture": None}
    env = eval_env(address, config, plan, k)
    try:
        for mode in plan.rows:
            wanted = [(s, r) for r in range(plan.runs) for s in plan.seeds(k, r)]
            todo = [(s, r) for s, r in wanted if (mode, s) not in unit.done]
            if not todo:
                continue
            agent = make_agent(mode, nets, untrained, config, env, device, plan.seed + k)
            record = episode_labeller(on_episode, mode, plan.name, k, dict(todo), agent)
            run_episodes(env, agent, [s for s, _ in todo], on_episode=record)
        if unit.picture:
            out["picture"] = latent_plan_data(env, nets, config, device, plan, k)
        if unit.spread_scenes > 0:
            out["spread"] = scene_spreads(env, nets, config, device, plan, k, unit.spread_scenes)
    finally:
        env.close()
    out["wall_s"] = time.perf_counter() - started
    return out


# A runner runs units and reports back: runner(units, on_episode(unit, ep), on_unit(unit,
# result)). The local one runs them one after another against one server.
UnitRunner = Callable[
    [Sequence[EvalUnit], Callable[[EvalUnit, dict], None], Callable[[EvalUnit, dict], None]], None
]


def local_runner(address: str, config: TrainConfig, nets, untrained, device) -> UnitRunner:
    def run(units, on_episode, on_unit) -> None:
        for unit in units:
            result = evaluate_unit(
                address,
                config,
                unit,
                nets,
                untrained,
                device,
                lambda ep, unit=unit: on_episode(unit, ep),
            )
            on_unit(unit, result)

    return run


def eval_videos(address, config, plan: SetPlan, nets, untrained, device, out: Path) -> None:
    """``eval.video_episodes`` episodes of every row of ``plan`` on its first scenes, as
    videos in ``OUT/<set>/videos`` (``hcg.train.video``), played on the driver's server apart
    from the counted episodes; with a distributed evaluation and no local server, none."""
    k = plan.obstacle_counts[0]
    env = eval_env(address, config, plan, k)
    try:
        record_row_videos(
            address,
            env,
            [(m, row_name(m)) for m in plan.rows],
            plan.seeds(k, 0)[: config.eval.video_episodes],
            lambda m, venv: make_agent(m, nets, untrained, config, venv, device, plan.seed + k),
            out / plan.name / "videos",
            plan.seed,
        )
    finally:
        env.close()


def evaluate(
    address: str | None,
    run_dir: str | Path,
    config: TrainConfig,
    device: torch.device,
    rows: list[str] | None = None,
    out_dir: str | Path | None = None,
    progress: bool = True,
    sets: Sequence[str] | None = None,
    runner: Callable[..., UnitRunner] | None = None,
) -> dict:
    """Evaluates the run's networks on ``sets`` (default ``eval.sets``) into ``out_dir``
    (default RUN/eval), resuming from each set's ``episodes.jsonl``, with torch at
    ``eval.threads``; returns the combined results (``{"sets": {name: set results}, ...}``, as
    in ``OUT/results.json``). ``runner(config, nets, untrained, device)`` makes the
    ``UnitRunner`` (default: every unit here, against the server at ``address``)."""
    with torch_threads(config.eval.threads):
        return _evaluate(address, run_dir, config, device, rows, out_dir, progress, sets, runner)


def _evaluate(address, run_dir, config, device, rows, out_dir, progress, sets, runner) -> dict:
    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir else run_dir / "eval"
    names = list(sets or config.eval.sets)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"eval sets must be distinct and not empty: {names}")
    plans = [set_plan(config, name, rows) for name in names]
    out.mkdir(parents=True, exist_ok=True)
    model_config = config.model_config()
    nets, trained = load_networks(model_config, run_dir / "models.pt", device)
    untrained = seeded_networks(model_config, config.seed + 1).to(device)
    nets.eval()
    untrained.eval()
    e = config.eval
    with_hcg = [p for p in plans if "hcg" in p.rows]
    picture_set = next((p for p in with_hcg if p.name == "test"), with_hcg[0] if with_hcg else None)
    video_set = next((p for p in plans if p.name == e.video_set), plans[0])
    bar = progress_bar(
        progress,
        total=sum(len(p.rows) * p.episodes_per_row for p in plans),
        desc="eval",
        unit="episode",
    )
    done: dict[str, dict] = {}
    units: list[EvalUnit] = []
    for plan in plans:
        (out / plan.name).mkdir(parents=True, exist_ok=True)
        done[plan.name] = read_episodes(out / plan.name / "episodes.jsonl")
        quota = diversity_quota(e.diversity_scenes, plan.obstacle_counts)
        for k in plan.obstacle_counts:
            seeds = {s for r in range(plan.runs) for s in plan.seeds(k, r)}
            keys = frozenset(key for key in done[plan.name] if key[1] in seeds)
            bar.update(len([key for key in keys if key[0] in plan.rows]))
            units.append(
                EvalUnit(
                    plan,
                    k,
                    keys,
                    quota[k] if plan.name == "test" and "hcg" in plan.rows else 0,
                    plan is picture_set and k == plan.obstacle_counts[0],
                )
            )
    logs = {plan.name: open(out / plan.name / "episodes.jsonl", "a") for plan in plans}
    unit_results: dict[tuple[str, int], dict] = {}
    per_set = {}

    def on_episode(unit: EvalUnit, ep: dict) -> None:
        logs[unit.plan.name].write(json.dumps(ep) + "\n")
        logs[unit.plan.name].flush()
        done[unit.plan.name][(ep["mode"], ep["seed"])] = ep
        bar.update(1)

    def on_unit(unit: EvalUnit, result: dict) -> None:
        plan = unit.plan
        unit_results[(plan.name, unit.obstacles)] = result
        if result.get("picture") is not None:
            draw_latent_plans(result["picture"], out)
        if all((plan.name, k) in unit_results for k in plan.obstacle_counts):
            per_set[plan.name] = finish_set(plan, done[plan.name], unit_results, out)

    make_runner = runner or (lambda *a: local_runner(address, *a))
    try:
        make_runner(config, nets, untrained, device)(units, on_episode, on_unit)
        if address and e.video_episodes:
            eval_videos(address, config, video_set, nets, untrained, device, out)
    finally:
        bar.close()
        for log in logs.values():
            log.close()
    per_set = {plan.name: per_set[plan.name] for plan in plans}
    combined = {
        "title": "HCG evaluation: " + ", ".join(per_set),
        "preset": config.preset,
        "device": str(device),
        "trained": trained,
        "protocol": {
            "sets": names,
            "seed": e.seed,
            "interval": "95% Wilson score interval over the row's episodes",
        },
        "sets": per_set,
    }
    (out / "results.json").write_text(json.dumps(combined, indent=2) + "\n")
    (out / "results.md").write_text(markdown(combined))
    from hcg.train.plots import eval_bars

    eval_bars(combined, out / "eval_bars.png")
    return combined


def finish_set(plan: SetPlan, done: dict, unit_results: dict, out: Path) -> dict:
    """A set's summary once all its units are in: the rows, the plan spread (the units' scenes
    in obstacle-count order), the seconds its units took; written to ``out/<set>/``."""
    results = summarise_set(plan, done)
    spread = [s for k in plan.obstacle_counts for s in unit_results[(plan.name, k)]["spread"]]
    if spread:
        summary = latent_spread_summary(spread)
        for row in results["rows"]:
            if row["key"] == "hcg":
                row["latent_spread"] = summary
    results["wall_s"] = sum(unit_results[(plan.name, k)]["wall_s"] for k in plan.obstacle_counts)
    write_set(results, out / plan.name)
    return results


def episode_labeller(on_episode, mode: str, set_name: str, k: int, run_of: dict, agent: Agent):
    """A ``run_episodes`` callback: labels each episode (row, set, obstacles, run, network
    time) and hands it to ``on_episode``."""

    def record(ep: dict) -> None:
        calls = agent.network_calls
        ep.update(
            mode=mode,
            set=set_name,
            obstacles=k,
            run=run_of[ep["seed"]],
            network_ms=1000 * agent.network_s / calls if calls else None,
        )
        on_episode(ep)

    return record


def write_set(results: dict, set_out: Path) -> None:
    from hcg.train.plots import eval_bars

    (set_out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (set_out / "results.md").write_text(markdown_set(results, level=1))
    eval_bars(results, set_out / "eval_bars.png")


def scene_spreads(env, nets, config, device, plan: SetPlan, k: int, n: int) -> list[dict]:
    """``latent_spread``'s per-scene values on the first ``n`` scenes of run 0 with ``k``
    obstacles."""
    seeds = plan.seeds(k, 0)[:n]
    agent = Agent(nets, "hcg", config, env.num_envs, device, seed=plan.seed + k)
    out = []
    for start in range(0, len(seeds), env.num_envs):
        chunk = seeds[start : start + env.num_envs]
        obs, info = reset_some(env, chunk)
        summary = latent_spread(agent, obs, info["world_from_ee"], range(len(chunk)))
        out += summary["per_scene"]
    return out


# -- summaries -----------------------------------------------------------------------------------


def summarise_set(plan: SetPlan, done: dict[tuple[str, int], dict]) -> dict:
    """Per row over the set's episodes found in ``done``: pooled rates with Wilson intervals,
    mean ± std over runs, reward ± s.e., endings, success by obstacle count, network time,
    and (rows other than ``hcg``) the paired comparison with ``hcg``."""
    episodes = {
        mode: [
            done[(mode, s)]
            for k in plan.obstacle_counts
            for r in range(plan.runs)
            for s in plan.seeds(k, r)
            if (mode, s) in done
        ]
        for mode in plan.rows
    }
    every = [ep for eps in episodes.values() for ep in eps]
    real = bool(every) and all("obstacles_real" in ep for ep in every)
    count_key = "obstacles_real" if real else "obstacles"
    differing = sum(1 for ep in every if real and ep["obstacles_real"] != ep["obstacles"])
    out_rows = []
    for mode in plan.rows:
        eps = episodes[mode]
        row: dict = {"key": mode, "name": row_name(mode), "episodes": len(eps)}
        row["success"] = rate(eps, "success")
        row["collision"] = rate(eps, "collision")
        row["reward"] = mean_se([ep["reward"] for ep in eps])
        per_run = {m: [] for m in METRICS}
        for r in range(plan.runs):
            in_run = [ep for ep in eps if ep.get("run") == r]
            for m in METRICS:
                per_run[m].append(float(np.mean([ep[m] for ep in in_run])) if in_run else None)
        row["per_run"] = per_run
        for m, values in per_run.items():
            v = [x for x in values if x is not None]
            row[f"{m}_mean"] = float(np.mean(v)) if v else None
            row[f"{m}_std"] = float(np.std(v)) if v else None
        row["endings"] = endings_table(eps)
        by_obstacles = {}
        for k in sorted({int(ep[count_key]) for ep in eps}):
            at_k = [ep for ep in eps if int(ep[count_key]) == k]
            by_obstacles[str(k)] = {
                "episodes": len(at_k),
                "success": rate(at_k, "success"),
                "collision": rate(at_k, "collision"),
            }
        row["by_obstacles"] = by_obstacles
        ms = [ep["network_ms"] for ep in eps if ep.get("network_ms") is not None]
        row["network_ms_per_step"] = float(np.mean(ms)) if ms else None
        if mode != "hcg" and "hcg" in episodes:
            row["paired_vs_hcg"] = paired_with(episodes["hcg"], eps)
        out_rows.append(row)
    p = plan
    counts = list(p.obstacle_counts)
    return {
        "set": p.name,
        "title": f"{p.name}: {p.spec.label}, obstacles {counts[0]}-{counts[-1]}"
        if counts == list(range(counts[0], counts[-1] + 1))
        else f"{p.name}: {p.spec.label}, obstacles {counts}",
        "protocol": {
            "set": p.name,
            "object_set": p.spec.object_set,
            "split": p.spec.split,
            "obstacle_counts": counts,
            "scenes_per_count": p.scenes_per_count,
            "runs": p.runs,
            "seed": p.seed,
            "seeds": f"{p.seed} + {SEED_RUN_STRIDE} run + {SEED_COUNT_STRIDE} obstacles + i, "
            f"i < {p.scenes_per_count}",
            "episodes_per_row": p.episodes_per_row,
            "obstacle_counts_from": "scene" if real else "asked",
            "episodes_with_other_count": differing if real else None,
        },
        "rows": out_rows,
    }


# -- markdown ------------------------------------------------------------------------------------


def _f(x, digits: int = 3) -> str:
    return (
        "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"
    )


def _rate_cell(r: dict | None, digits: int = 3) -> str:
    if not r or r.get("rate") is None:
        return "-"
    return f"{r['rate']:.{digits}f} [{r['lo']:.{digits}f}, {r['hi']:.{digits}f}]"


def _counts_phrase(counts: Sequence[int]) -> str:
    counts = list(counts)
    if len(counts) > 1 and counts == list(range(counts[0], counts[-1] + 1)):
        return f"{counts[0]}-{counts[-1]}"
    return ", ".join(str(k) for k in counts)


def spread_line(s: dict) -> str:
    scale = s.get("latent_scale")
    scale = 1.0 if scale is None else scale  # summaries written before the scale existed
    if s.get("learned_prior"):
        draws = f"c = m(s) + {scale:g} s(s) eps from the learned prior p(c | s), as HCG draws them"
    else:
        draws = f"c ~ N(0, {scale:g}^2 I), as HCG draws them"
    return (
        f"Latent plan diversity (HCG): on {s['scenes']} test scenes, {s['latents']} sampled "
        f"latents ({draws}) each "
        f"rolled {s['steps']} steps through the policy end "
        f"{100 * s['end_spread_m']:.2f} cm apart (mean pairwise distance of the final "
        f"grasp-centre positions; their predicted goals {100 * s['goal_spread_m']:.2f} cm) while "
        f"the grasp centre travels {100 * s['travel_m']:.1f} cm; the critic's values across "
        f"the latents span {s['q_span']:.4f} (max - min, mean over scenes; largest "
        f"{s['q_span_max']:.4f})."
    )


def markdown_set(results: dict, level: int = 2) -> str:
    """One set's tables; ``level`` is its heading's level."""
    h = "#" * level
    p = results["protocol"]
    rows = results["rows"]
    counts = p["obstacle_counts"]
    lines = [
        f"{h} Evaluation set {results['title']}",
        "",
        f"{p['episodes_per_row']} episodes per row: {p['scenes_per_count']} scenes for each "
        f"obstacle count {_counts_phrase(counts)} x {p['runs']} run(s), each run its own "
        f"scenes (seeds {p['seeds']}). Every row ran on exactly these scenes (the same seeds: "
        "the same layouts, targets and start poses), so rows differ only in the policy. "
        "Rates: pooled over the row's episodes, with the 95% Wilson score interval; reward: "
        "mean ± standard error (+1 success, -1 collision, 0 otherwise).",
        "",
        "| policy | success [95% CI] | collision [95% CI] | reward ± s.e. | episodes "
        "| success per run, mean ± std | network ms / step |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        rw = r["reward"]
        reward = f"{_f(rw['mean'])} ± {_f(rw['se'])}" if rw["mean"] is not None else "-"
        lines.append(
            f"| {r['name']} | {_rate_cell(r['success'])} | {_rate_cell(r['collision'])} "
            f"| {reward} | {r['episodes']} "
            f"| {_f(r['success_mean'])} ± {_f(r['success_std'])} "
            f"| {_f(r['network_ms_per_step'], 1)} |"
        )
    endings = []
    for r in rows:
        for name in r["endings"]:
            if name not in endings:
                endings.append(name)
    lines += [
        "",
        "Episode endings, count (fraction of the row's episodes):",
        "",
        "| policy | " + " | ".join(n or "(none)" for n in endings) + " |",
        "|---|" + "---:|" * len(endings),
    ]
    for r in rows:
        cells = []
        for name in endings:
            c = r["endings"].get(name, {"count": 0, "fraction": None})
            frac = c["fraction"]
            cells.append(f"{c['count']} ({_f(frac, 2)})" if frac is not None else "-")
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    keys = sorted({int(k) for r in rows for k in r["by_obstacles"]})
    sizes = {b["episodes"] for r in rows for b in r["by_obstacles"].values()}
    n_each = next(iter(sizes)) if len(sizes) == 1 else None
    if p["obstacle_counts_from"] == "scene":
        source = (
            "obstacle counts are those the scenes really hold (the env's info); "
            f"{p['episodes_with_other_count']} episode(s) held a count other than asked"
        )
    else:
        source = (
            "obstacle counts are as asked (min = max = the count; this server's info does "
            "not report the count placed, and its scene generator places exactly the asked count)"
        )
    lines += [
        "",
        "Success by obstacle count, rate [95% CI]"
        + (f" over {n_each} episodes each" if n_each else " (episodes)")
        + f"; {source}:",
        "",
        "| policy | " + " | ".join(str(k) for k in keys) + " |",
        "|---|" + "---:|" * len(keys),
    ]
    for r in rows:
        cells = []
        for k in keys:
            b = r["by_obstacles"].get(str(k))
            if b is None:
                cells.append("-")
                continue
            cell = _rate_cell(b["success"], 2)
            cells.append(cell if n_each else f"{cell} ({b['episodes']})")
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    paired = [r for r in rows if "paired_vs_hcg" in r]
    if paired:
        lines += [
            "",
            "Paired with HCG (full) on the same scenes: scenes both rows solved, only HCG, only "
            "the row, neither; p: two-sided exact McNemar test on the scenes only one solved.",
            "",
            "| policy | scenes | both | only HCG | only this row | neither | p |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for r in paired:
            c = r["paired_vs_hcg"]
            lines.append(
                f"| {r['name']} | {c['scenes']} | {c['both']} | {c['only_reference']} "
                f"| {c['only_this']} | {c['neither']} | {c['p_mcnemar']:.3g} |"
            )
    for r in rows:
        if r.get("latent_spread"):
            lines += ["", spread_line(r["latent_spread"])]
    notes = [
        "Network ms / step: forward passes for one batched step of the acting envs (sampler "
        "and critic included on replanning steps; planner calls not included)."
    ]
    if any(r["key"] == "open_loop_expert" for r in rows):
        notes.append(
            f"'{row_name('open_loop_expert')}' plans once, on the first step, from the "
            "simulator's privileged state and then tracks that plan: a reference, not the "
            "paper's open-loop baseline (which plans from the observed cloud)."
        )
    if results.get("wall_s") is not None:
        notes.append(f"This call took {results['wall_s']:.0f} s (episodes read back cost none).")
    lines += ["", " ".join(notes)]
    return "\n".join(lines) + "\n"


def markdown(results: dict) -> str:
    """Every set: a success table across the sets, then each set's tables."""
    sets = results["sets"]
    trained = results.get("trained") or {}
    phases = ", ".join(k for k, v in trained.items() if v) or "none"
    lines = [
        f"# {results['title']}",
        "",
        f"Preset `{results['preset']}`, networks on `{results['device']}`, trained phases: "
        f"{phases}. Sets: "
        + "; ".join(f"`{name}` ({s['title'].split(': ', 1)[-1]})" for name, s in sets.items())
        + ". Tune on `validation` (train-split objects, scenes no training data used); "
        "`test` and `household` are for reporting. Within a set every row runs on the same "
        "scenes. Rates carry 95% Wilson score intervals over the row's episodes.",
        "",
    ]
    keys: list[str] = []
    names: dict[str, str] = {}
    for s in sorted(sets.values(), key=lambda s: len(s["rows"]), reverse=True):
        for r in s["rows"]:
            if r["key"] not in keys:
                keys.append(r["key"])
                names[r["key"]] = r["name"]
    lines += [
        "Success rate [95% CI] (episodes) by set:",
        "",
        "| policy | " + " | ".join(sets) + " |",
        "|---|" + "---:|" * len(sets),
    ]
    for key in keys:
        cells = []
        for s in sets.values():
            row = next((r for r in s["rows"] if r["key"] == key), None)
            cells.append(
                "-" if row is None else f"{_rate_cell(row['success'])} ({row['episodes']})"
            )
        lines.append(f"| {names[key]} | " + " | ".join(cells) + " |")
    for s in sets.values():
        lines += ["", markdown_set(s, level=2).rstrip("\n")]
    return "\n".join(lines) + "\n"


def latent_plan_data(env, nets: Networks, config, device, plan: SetPlan, k: int) -> dict:
    """The sampled latent plans of the set's first scene with ``k`` obstacles and its cloud in
    the world frame (numpy arrays), for ``draw_latent_plans``."""
    seed = plan.seeds(k, 0)[0]
    obs, info = reset_some(env, [seed])
    agent = Agent(nets, "hcg", config, env.num_envs, device, seed=config.eval.seed)
    world_from_ee = info["world_from_ee"][0]
    paths, goals, q, chosen = imagine_latent_plans(agent, obs, world_from_ee, 0)
    pts = obs["points"][0]
    xyz = pts[:, :3] @ world_from_ee[:3, :3].T + world_from_ee[:3, 3]
    return {
        "cloud": np.concatenate([xyz, pts[:, 3:]], axis=1),
        "world_from_ee": np.array(world_from_ee),
        "paths": paths,
        "goals": goals,
        "q": q,
        "chosen": chosen,
        "title": f"{plan.name} scene seed {seed} ({k} obstacles)",
    }


def draw_latent_plans(data: dict, out: Path) -> None:
    """``latent_plan_data``'s plans drawn over the scene's cloud into ``out/latent_plans.png``."""
    from hcg.train.plots import latent_plans

    latent_plans(
        data["cloud"],
        data["world_from_ee"],
        data["paths"],
        data["goals"],
        data["q"],
        data["chosen"],
        out / "latent_plans.png",
        title=data["title"],
    )
