"""The evaluation: policies on the protocol's scene sets (``hcg.eval.sets``; versioned by
``hcg.eval.protocol``) through one runner, ``evaluate_rows``: a run's networks (``evaluate``,
``python -m hcg eval``) or any policy (``hcg.eval.api.evaluate_policy``), into
``OUT/`` (``hcg.eval.report``): per set ``OUT/<set>/`` with ``results.json``, ``results.md``
(success and collision rates with 95% Wilson score intervals over the row's episodes, mean ±
std over runs, reward ± standard error, the episode endings, success by obstacle count, paired
comparisons with the other rows on the same scenes), ``episodes.jsonl`` (one line per episode:
a rerun skips what is there) and ``eval_bars.png``. ``OUT/results.json`` and ``OUT/results.md`` hold
every set, ``OUT/eval_bars.png`` compares them, ``OUT/latent_plans.png`` draws the sampled plans
of the first test scene, the ``hcg`` row of the test set carries the measured spread of its
sampled plans (``latent_spread``), and ``OUT/<set>/videos/<row>.mp4`` shows a few episodes of
each row (``hcg.eval.videos``)."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from hcg.agent.agent import agent_rows
from hcg.agent.modes import row_name
from hcg.client.connection import Client
from hcg.config import TrainConfig
from hcg.data.files import complete_lines, drop_torn_line
from hcg.eval import protocol
from hcg.eval.policy import PolicyFactory
from hcg.eval.provenance import provenance
from hcg.eval.report import EpisodeLogs, read_episodes, write_results, write_set
from hcg.eval.runner import eval_env
from hcg.eval.sets import SetPlan, set_plan
from hcg.eval.spread import draw_latent_plans, latent_spread_summary
from hcg.eval.summary import paired_across, summarise_set
from hcg.eval.units import EvalUnit, UnitRunner, diversity_quota, local_runner, policy_runner
from hcg.eval.videos import record_row_videos
from hcg.models.networks import Networks, acting_networks
from hcg.progress import progress_bar
from hcg.runtime import torch_threads


@dataclass
class HcgParts:
    """The HCG run's networks for the evaluation's extras: the latent-plan picture, the plan
    spread, and the record of which phases trained them."""

    nets: Networks
    untrained: Networks
    trained: dict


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
    ``UnitRunner`` (default: every unit here, against the server at ``address``). The rows go
    through ``evaluate_rows``, the one runner any policy is scored with."""
    with torch_threads(config.eval.threads):
        run_dir = Path(run_dir)
        nets, untrained, trained = acting_networks(
            config.model_config(), config.seed, run_dir / "models.pt", device
        )
        make_runner = runner or (lambda *a: local_runner(address, *a))
        return evaluate_rows(
            address,
            config,
            agent_rows(nets, untrained, config, device),
            out_dir or run_dir / "eval",
            sets=sets,
            rows=rows,
            progress=progress,
            runner=make_runner(config, nets, untrained, device),
            device=str(device),
            hcg_parts=HcgParts(nets, untrained, trained),
        )


def evaluate_rows(
    address: str | None,
    config: TrainConfig,
    policy_for: PolicyFactory,
    out_dir: str | Path,
    sets: Sequence[str] | None = None,
    rows: Sequence[str] | None = None,
    own: Sequence[str] = (),
    progress: bool = True,
    runner: UnitRunner | None = None,
    device: str = "cpu",
    hcg_parts: HcgParts | None = None,
    title: str = "HCG evaluation",
) -> dict:
    """The protocol's sets ``sets`` (default ``eval.sets``), every row of ``own`` (policies of
    one's own) and ``rows`` (agent modes; default the sets' configured rows when ``own`` is
    empty) acted by ``policy_for(row, num_envs, seed)``, into ``out_dir``: per set its
    episodes (resumed), results and pictures, and the combined results with the protocol's
    conformance and the run's provenance. ``runner`` runs the units (default: one after
    another against ``address``); ``hcg_parts`` adds the HCG networks' extras."""
    out = Path(out_dir)
    names = list(sets or config.eval.sets)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"eval sets must be distinct and not empty: {names}")
    plans = [set_plan(config, name, rows, own) for name in names]
    out.mkdir(parents=True, exist_ok=True)
    server_info = server_facts(address)
    e = config.eval
    with_hcg = [p for p in plans if "hcg" in p.rows] if hcg_parts else []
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
                    quota[k] if plan.name == "test" and plan in with_hcg else 0,
                    plan is picture_set and k == plan.obstacle_counts[0],
                )
            )
    logs = EpisodeLogs(out, [plan.name for plan in plans])
    unit_results: dict[tuple[str, int], dict] = {}
    per_set = {}

    played: dict[str, int] = {}  # row -> episodes this call played

    def on_episode(unit: EvalUnit, ep: dict) -> None:
        played[ep["mode"]] = played.get(ep["mode"], 0) + 1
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

    if runner is None:
        runner = policy_runner(address, config, policy_for, grouping=hcg_parts is not None)
    try:
        runner(units, on_episode, on_unit)
        if address and e.video_episodes:
            eval_videos(address, config, video_set, policy_for, out, hcg_parts is not None)
    finally:
        bar.close()
        logs.close()
    per_set = {plan.name: per_set[plan.name] for plan in plans}
    for plan in plans:  # a set on another's scenes, paired with its rows scene by scene
        of = plan.spec.scenes_of
        if of is None:
            continue
        # That set's episodes: this call's, else those an earlier call left in the folder.
        of_done = done.get(of) or read_episodes(out / of / "episodes.jsonl")
        if of_done:
            per_set[plan.name]["paired_across"] = paired_across(
                plan,
                done[plan.name],
                set_plan(config, of, rows, own),
                of_done,
                protocol.expert_solved(plan.name),
            )
            write_set(per_set[plan.name], out / plan.name)
    options = None
    if server_info is not None:
        # The pools' horizon and grasp trigger: the server's defaults unless the config sets
        # the trigger (which conformance checks on its own).
        d = server_info.default_options
        options = {"horizon": d.horizon}
        if config.collect.grasp_trigger_points is None and d.HasField("grasp_trigger_points"):
            options["grasp_trigger_points"] = d.grasp_trigger_points
    # Each set's episode length as its pools echoed it (a set may declare its own).
    horizons = {
        name: sorted(
            {r["horizon"] for (n, _), r in unit_results.items() if n == name and "horizon" in r}
        )
        for name in names
    }
    if any(horizons.values()):
        options = {**(options or {}), "horizons": horizons}
    combined = {
        "title": f"{title}: " + ", ".join(per_set),
        "preset": config.preset,
        "device": device,
        "trained": hcg_parts.trained if hcg_parts else None,
        "protocol": {
            "sets": names,
            "seed": e.seed,
            "interval": "95% Wilson score interval over the row's episodes",
            **protocol.conformance(config, names, options, server_info),
        },
        "provenance": provenance(config, device, server_info),
        "sets": per_set,
    }
    combined["provenance_history"] = log_provenance(out, combined["provenance"], names, played)
    write_results(combined, out)
    return combined


def log_provenance(out: Path, facts: dict, sets: list[str], played: dict[str, int]) -> list:
    """Appends this call's provenance, with the episodes it played per row, to
    ``OUT/provenance.jsonl``; returns every call's (a folder's rows may come from several
    calls, each with its own code and machine)."""
    path = out / "provenance.jsonl"
    drop_torn_line(path)  # a kill mid-append
    with open(path, "a") as f:
        f.write(json.dumps({"sets": sets, "played": played, **facts}) + "\n")
    return [json.loads(line) for line in complete_lines(path) if line.strip()]


def server_facts(address: str | None):
    """The server's GetServerInfoResponse (None without a local server: a Ray evaluation)."""
    if not address:
        return None
    client = Client(address)
    try:
        return client.info()
    finally:
        client.close()


def finish_set(plan: SetPlan, done: dict, unit_results: dict, out: Path) -> dict:
    """A set's summary once all its units are in: the rows, the plan spread (the units' scenes
    in obstacle-count order), the seconds its units took; written to ``out/<set>/``."""
    results = summarise_set(plan, done, protocol.expert_solved(plan.name))
    spread = [s for k in plan.obstacle_counts for s in unit_results[(plan.name, k)]["spread"]]
    if spread:
        summary = latent_spread_summary(spread)
        for row in results["rows"]:
            if row["key"] == "hcg":
                row["latent_spread"] = summary
    results["wall_s"] = sum(unit_results[(plan.name, k)]["wall_s"] for k in plan.obstacle_counts)
    write_set(results, out / plan.name)
    return results


def eval_videos(address, config, plan: SetPlan, policy_for, out: Path, grouping: bool) -> None:
    """``eval.video_episodes`` episodes of every row of ``plan`` on its first scenes, as
    videos in ``OUT/<set>/videos`` (``hcg.eval.videos``), played on the driver's server apart
    from the counted episodes; with a distributed evaluation and no local server, none."""
    k = plan.obstacle_counts[0]
    env = eval_env(address, config, plan, k, grouping=grouping)
    try:
        record_row_videos(
            address,
            env,
            [(m, row_name(m)) for m in plan.rows],
            plan.seeds(k, 0)[: config.eval.video_episodes],
            lambda m, venv: policy_for(m, venv.num_envs, plan.seed + k),
            out / plan.name / "videos",
            plan.seed,
        )
    finally:
        env.close()
