"""The story's log lines, for a person reading a cluster job's log: each stage's start (with
the time and what the run folder already holds of it, which is what the stage resumes from),
and its end with the seconds it took. Reads the run folder only; needs torch for the trained
phases in ``models.pt``."""

from __future__ import annotations

import time
from pathlib import Path

from hcg.data.dataset import read_index


def clock() -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S")


def stage_started(name: str, resumes: str) -> str:
    return f"== {name}: started {clock()}; resumes from: {resumes}"


def stage_ended(name: str, seconds: float) -> str:
    return f"== {name}: done {clock()} in {seconds:.1f} s"


def dataset_note(root: Path, wanted: int | None = None) -> str | None:
    """``data/clutter 12/24 episodes`` (what a dataset folder holds), None for none."""
    if not (root / "meta.json").is_file():
        return None
    held = len({e["scene_seed"] for e in read_index(root)})
    of = f"/{wanted}" if wanted is not None else ""
    return f"{root.parent.name}/{root.name} {held}{of} episodes"


def trained_phases(run: Path) -> list[str]:
    """The phases ``models.pt`` records as trained (none without the file)."""
    path = run / "models.pt"
    if not path.is_file():
        return []
    import torch  # the train extra; the story has it

    data = torch.load(path, map_location="cpu", weights_only=True)
    return sorted(k for k, v in data.get("trained", {}).items() if v)


def checkpoint_phases(stem: str) -> tuple[str, ...]:
    """The phases a checkpoint file (by stem) is for: ``offline_policy_r1`` -> policy@r1,
    ``online`` -> critic and classifier."""
    if stem == "online":
        return ("critic", "classifier")
    if stem.startswith("offline_"):
        name = stem[len("offline_") :]
        head, sep, tail = name.rpartition("_r")
        return (f"{head}@r{tail}",) if sep and tail.isdigit() else (name,)
    return ()


def resume_note(run: str | Path, stage: str, wanted: dict[str, int] | None = None) -> str:
    """What the run folder holds of ``stage`` ("collect", "train offline", "dagger", "train
    bc", "train online", "eval"): datasets and their episodes, trained phases, checkpoints of
    unfinished phases, evaluated episodes; "nothing (a fresh start)" when it holds none.
    ``wanted`` is the episodes each collected dataset asks for, by folder name."""
    run = Path(run)
    facts: list[str] = []
    data = run / "data"
    if stage == "collect":
        for name in ("clutter", "single"):
            note = dataset_note(data / name, (wanted or {}).get(name))
            if note:
                facts.append(note)
    if stage in ("dagger", "train bc") and data.is_dir():
        bc = stage == "train bc"  # BC's own rounds are its stage's
        rounds = sorted(data.glob("dagger_*"))
        facts += [
            n for d in rounds if d.name.startswith("dagger_bc_") == bc and (n := dataset_note(d))
        ]
    phases = {
        "train offline": lambda p: p in ("policy", "single"),
        "dagger": lambda p: "@r" in p and not p.startswith("bc@"),
        "train bc": lambda p: p == "bc" or p.startswith("bc@"),
        "train online": lambda p: p in ("critic", "classifier"),
    }
    if stage in phases:
        trained = trained_phases(run)
        done = [p for p in trained if phases[stage](p)]
        if done:
            facts.append("trained " + ", ".join(done))
        # The checkpoints of this stage's phases not yet trained: where they go on from.
        for ckpt in sorted((run / "checkpoints").glob("*.pt")):
            of = checkpoint_phases(ckpt.stem)
            if any(phases[stage](p) for p in of) and not all(p in trained for p in of):
                facts.append(f"checkpoints/{ckpt.name}")
    if stage == "eval" and (run / "eval").is_dir():
        for log in sorted((run / "eval").glob("*/episodes.jsonl")):
            lines = sum(1 for line in log.read_bytes().splitlines() if line.strip())
            facts.append(f"eval/{log.parent.name} {lines} episodes")
    return "; ".join(facts) or "nothing (a fresh start)"
