"""The evaluation: a run's networks on the protocol's scene sets (``hcg.eval.sets``), into
``OUT/`` (``hcg.eval.report``): per set ``OUT/<set>/`` with ``results.json``, ``results.md``
(success and collision rates with 95% Wilson score intervals over the row's episodes, mean ± std
over runs, reward ± standard error, the episode endings, success by obstacle count, paired
comparisons with HCG on the same scenes), ``episodes.jsonl`` (one line per episode: a rerun
skips what is there) and ``eval_bars.png``. ``OUT/results.json`` and ``OUT/results.md`` hold
every set, ``OUT/eval_bars.png`` compares them, ``OUT/latent_plans.png`` draws the sampled plans
of the first test scene, the ``hcg`` row of the test set carries the measured spread of its
sampled plans (``latent_spread``), and ``OUT/<set>/videos/<row>.mp4`` shows a few episodes of
each row (``hcg.eval.videos``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from hcg.agent.agent import agent_rows
from hcg.agent.modes import row_name
from hcg.config import TrainConfig
from hcg.eval.report import EpisodeLogs, read_episodes, write_results, write_set
from hcg.eval.runner import eval_env
from hcg.eval.sets import SetPlan, set_plan
from hcg.eval.spread import draw_latent_plans, latent_spread_summary
from hcg.eval.summary import summarise_set
from hcg.eval.units import EvalUnit, UnitRunner, diversity_quota, local_runner
from hcg.eval.videos import record_row_videos
from hcg.models.networks import load_networks, seeded_networks
from hcg.runtime import torch_threads
from hcg.train.progress import progress_bar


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
    logs = EpisodeLogs(out, [plan.name for plan in plans])
    unit_results: dict[tuple[str, int], dict] = {}
    per_set = {}

    def on_episode(unit: EvalUnit, ep: dict) -> None:
        logs.write(unit.plan.name, ep)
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
        logs.close()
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
    write_results(combined, out)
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


def eval_videos(address, config, plan: SetPlan, nets, untrained, device, out: Path) -> None:
    """``eval.video_episodes`` episodes of every row of ``plan`` on its first scenes, as
    videos in ``OUT/<set>/videos`` (``hcg.eval.videos``), played on the driver's server apart
    from the counted episodes; with a distributed evaluation and no local server, none."""
    k = plan.obstacle_counts[0]
    policies = agent_rows(nets, untrained, config, device)
    env = eval_env(address, config, plan, k)
    try:
        record_row_videos(
            address,
            env,
            [(m, row_name(m)) for m in plan.rows],
            plan.seeds(k, 0)[: config.eval.video_episodes],
            lambda m, venv: policies(m, venv.num_envs, plan.seed + k),
            out / plan.name / "videos",
            plan.seed,
        )
    finally:
        env.close()
