"""What an evaluation writes: per set ``OUT/<set>/episodes.jsonl`` (one line per episode, read
back so a rerun skips what is there), ``results.json``, ``results.md`` and ``eval_bars.png``;
for every set together ``OUT/results.json``, ``OUT/results.md`` and ``OUT/eval_bars.png``. The
Markdown tables read the summaries in their ``results.json`` form (``hcg.eval.summary``)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

from hcg import killpoints
from hcg.agent.modes import MODES, row_name
from hcg.data.files import atomic_write, complete_lines, drop_torn_line
from hcg.eval.plots import eval_bars


def read_episodes(path: Path) -> dict[tuple[str, int], dict]:
    """``(row, seed)`` -> episode of an ``episodes.jsonl``. A last line without its newline
    (an evaluation killed while writing it) is left out: that episode is played again. Any
    other line that is not an episode is an error naming the file and the line."""
    done = {}
    if not path.exists():
        return done
    for i, line in enumerate(complete_lines(path), 1):
        if not line.strip():
            continue
        try:
            ep = json.loads(line)
            done[(ep["mode"], ep["seed"])] = ep
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}, line {i}, is not an episode ({e}): {line[:80]!r}") from None
    return done


class EpisodeLogs:
    """The sets' ``episodes.jsonl`` files open for appending, one line per episode as it ends
    (a line torn by a kill is cut off first)."""

    def __init__(self, out: Path, set_names: Sequence[str]):
        for name in set_names:
            drop_torn_line(out / name / "episodes.jsonl")
        self.files = {name: open(out / name / "episodes.jsonl", "ab") for name in set_names}

    def write(self, set_name: str, ep: dict) -> None:
        """Appends ``ep``'s line, flushed and fsynced (an episode costs far more than that)."""
        f = self.files[set_name]
        killpoints.write("eval", (json.dumps(ep) + "\n").encode(), f.write)
        f.flush()
        os.fsync(f.fileno())
        killpoints.written("eval")

    def close(self) -> None:
        for f in self.files.values():
            f.close()


def write_set(results: dict, set_out: Path) -> None:
    atomic_write(set_out / "results.json", json.dumps(results, indent=2) + "\n")
    atomic_write(set_out / "results.md", markdown_set(results, level=1))
    eval_bars(results, set_out / "eval_bars.png")


def write_results(combined: dict, out: Path) -> None:
    """Every set's results into ``out``: results.json, results.md, eval_bars.png."""
    atomic_write(out / "results.json", json.dumps(combined, indent=2) + "\n")
    atomic_write(out / "results.md", markdown(combined))
    eval_bars(combined, out / "eval_bars.png")


def _f(x, digits: int = 3) -> str:
    return (
        "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"
    )


def _rate_cell(r: dict | None, digits: int = 3) -> str:
    if not r or r.get("rate") is None:
        return "-"
    return f"{r['rate']:.{digits}f} [{r['lo']:.{digits}f}, {r['hi']:.{digits}f}]"


def label(row: dict) -> str:
    """A row's name in the tables, marked † when it read the simulator's true state."""
    return row["name"] + (" †" if row.get("privileged") else "")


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


def subset_lines(rows: list[dict], solved_n: int) -> list[str]:
    """The rows again on the set's expert-solved scenes (the paper's protocol): rates with
    Wilson intervals, episodes, failed grasps, and the paired test with HCG on the subset."""
    lines = [
        f"On the expert-solved subset ({solved_n} scenes of the set, those the protocol's expert "
        "solves; the paper's protocol): rate [95% CI] over the row's episodes on them; paired "
        "with HCG (full) on the same subset scenes, exact McNemar p.",
        "",
        "| policy | success [95% CI] | collision [95% CI] | failed grasps | episodes "
        "| only HCG / only this row | p |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        sub = r.get("expert_solved_subset")
        if sub is None:
            continue
        failed = sub["endings"].get("failed_grasp", {"count": 0, "fraction": None})
        failed_cell = (
            f"{failed['count']} ({_f(failed['fraction'], 2)})"
            if failed["fraction"] is not None
            else "-"
        )
        c = sub.get("paired_vs_hcg")
        pair = f"{c['only_reference']} / {c['only_this']} | {c['p_mcnemar']:.3g}" if c else "- | -"
        lines.append(
            f"| {label(r)} | {_rate_cell(sub['success'])} | {_rate_cell(sub['collision'])} "
            f"| {failed_cell} | {sub['episodes']} | {pair} |"
        )
    return lines


def markdown_set(results: dict, level: int = 2) -> str:
    """One set's tables; ``level`` is its heading's level."""
    h = "#" * level
    p = results["protocol"]
    rows = results["rows"]
    counts = p["obstacle_counts"]
    solved_n = p.get("expert_solved")
    # Results written before the subset had its own table show it as a column.
    subset_table = bool(solved_n) and any("expert_solved_subset" in r for r in rows)
    solved_head = (
        f" success on the {solved_n} expert-solved scenes |"
        if solved_n and not subset_table
        else ""
    )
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
        "| success per run, mean ± std | network ms / step |" + solved_head,
        "|---|---:|---:|---:|---:|---:|---:|" + ("---:|" if solved_head else ""),
    ]
    for r in rows:
        rw = r["reward"]
        reward = f"{_f(rw['mean'])} ± {_f(rw['se'])}" if rw["mean"] is not None else "-"
        solved = f" {_rate_cell(r.get('on_expert_solved'))} |" if solved_head else ""
        lines.append(
            f"| {label(r)} | {_rate_cell(r['success'])} | {_rate_cell(r['collision'])} "
            f"| {reward} | {r['episodes']} "
            f"| {_f(r['success_mean'])} ± {_f(r['success_std'])} "
            f"| {_f(r['network_ms_per_step'], 1)} |{solved}"
        )
    if subset_table:
        lines += ["", *subset_lines(rows, solved_n)]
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
        if r["key"] in MODES or not r.get("paired"):
            continue
        lines += [
            "",
            f"{r['name']} paired with each other row on the same scenes: scenes both solved, "
            "only the other row, only this one, neither; p: two-sided exact McNemar test.",
            "",
            "| other row | scenes | both | only the other | only " + r["name"] + " | neither | p |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for other, c in r["paired"].items():
            lines.append(
                f"| {row_name(other)} | {c['scenes']} | {c['both']} | {c['only_reference']} "
                f"| {c['only_this']} | {c['neither']} | {c['p_mcnemar']:.3g} |"
            )
    across = results.get("paired_across")
    if across and any(across["rows"].values()):
        of = across["set"]
        lines += [
            "",
            f"Paired with the {of} set's rows on the same scenes (the same seeds, the {of} "
            f"set's rule): scenes, solved by both, only the {of} row, only this row, neither, "
            "exact McNemar p; then only / only and p on the expert-solved subset.",
            "",
            f"| policy | {of} row | scenes | both | only the {of} row | only this row | neither "
            "| p | subset: only / only | subset p |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for key, refs in across["rows"].items():
            for ref, c in refs.items():
                a, sub = c["all"], c.get("expert_solved")
                subset = (
                    f"{sub['only_reference']} / {sub['only_this']} | {sub['p_mcnemar']:.3g}"
                    if sub
                    else "- | -"
                )
                lines.append(
                    f"| {row_name(key)} | {row_name(ref)} | {a['scenes']} | {a['both']} "
                    f"| {a['only_reference']} | {a['only_this']} | {a['neither']} "
                    f"| {a['p_mcnemar']:.3g} | {subset} |"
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
    if any(r.get("privileged") for r in rows):
        notes.append(
            "†: the row read the simulator's true state (the server's expert), which a "
            "policy on the observations alone cannot."
        )
    if solved_head or subset_table:
        notes.append(
            "Expert-solved scenes: the scenes of this set the protocol's expert "
            "(planned once from the true state) solves, frozen with the protocol's version; the "
            "subset the original paper reports on."
        )
    if p.get("horizon") is not None:
        of = p.get("scenes_of")
        notes.append(
            f"Episodes here run to {p['horizon']} steps"
            + (
                f" on the {of} set's scenes (the same seeds; its expert-solved subset is the "
                f"{of} set's)"
                if of
                else ""
            )
            + "; the protocol's other sets run to its horizon."
        )
    if results.get("wall_s") is not None:
        notes.append(f"This call took {results['wall_s']:.0f} s (episodes read back cost none).")
    lines += ["", " ".join(notes)]
    return "\n".join(lines) + "\n"


def provenance_lines(results: dict) -> list[str]:
    """The protocol run and what produced the results, as a paragraph (none for results
    written before either was recorded)."""
    p, v = results.get("protocol", {}), results.get("provenance")
    if "version" not in p or v is None:
        return []
    conforms = (
        "conforms to it"
        if p["conforms"]
        else "does not conform to it (" + "; ".join(p["differs"]) + ")"
    )
    commit = (v.get("commit") or "unknown")[:12] + (
        " (uncommitted changes)" if v.get("dirty") else ""
    )
    calls = results.get("provenance_history") or []
    others = sorted({(c.get("commit") or "unknown")[:12] for c in calls} - {commit[:12]})
    earlier = (
        f" Rows played by earlier calls into this folder ran on {', '.join(others)} "
        "(`provenance.jsonl`)."
        if others
        else ""
    )
    return [
        f"Protocol `{p['name']}` {p['version']} (digest `{p['digest'][:12]}`); this evaluation "
        f"{conforms}. Code {commit}, client {v['hcg_version']}, server "
        f"{v.get('server_version', '?')} (MuJoCo {v.get('mujoco_version', '?')}), torch "
        f"{v.get('torch')} on {v.get('torch_threads')} thread(s), eval.envs "
        f"{v['eval_envs']}, eval.groups {v['eval_groups']}, CPU {v['cpu_model']}, "
        f"{v['date_utc']}. Closed-loop outcomes reproduce bit for bit for the same code, "
        "server, envs, groups, threads and CPU (docs/evaluation.md#what-reproduces)." + earlier,
        "",
    ]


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
        + ". Tune on `validation` (held-out objects of the validation split, scenes no training "
        "data used); "
        "`test` and `household` are for reporting (`test_paper_rule`: the test scenes with "
        "the paper's 70-step episodes and test rule). Within a set every row runs on the same "
        "scenes. Rates carry 95% Wilson score intervals over the row's episodes.",
        "",
    ]
    lines += provenance_lines(results)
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
