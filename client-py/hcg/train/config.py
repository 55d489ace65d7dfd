"""Training configuration: one JSON file per run, made from a preset (``cpu-small`` or ``paper``)
with optional overrides. Every run folder keeps the exact ``config.json`` it was trained with,
so a resumed run or an evaluation reads the same settings back.

Sections: ``collect`` (the expert datasets), ``offline`` (plan encoder + policy, BC, sampler,
single-object policy), ``online`` (critic and option classifier against live actors) and
``eval`` (the fixed test protocol). ``model`` names an ``HCGConfig`` preset.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

PRESET_DIR = Path(__file__).with_name("configs")


@dataclass
class CollectConfig:
    """Expert demonstrations: cluttered scenes for the hierarchy, single-object scenes for the
    single-object policy. Seeds are 0.. for clutter and 1_000_000.. for single objects."""

    clutter_scenes: int = 200
    single_scenes: int = 40
    obstacles: tuple[int, int] = (3, 7)
    object_set: str = "procedural"
    split: str = "train"
    num_points: int = 512
    max_target_points: int = 128
    perturb: float = 0.2
    envs: int = 2


@dataclass
class OfflineConfig:
    batch_size: int = 32
    policy_steps: int = 1500  # plan encoder + plan-conditioned policy, jointly
    bc_steps: int = 600  # the policy without a latent (a baseline row)
    sampler_steps: int = 800  # the plan VAE on frozen plan embeddings
    single_steps: int = 400  # the single-object policy
    lr: float = 3e-4
    encoder_lr: float = 1e-3  # the PointNet++ state encoders
    lr_final_fraction: float = 0.1  # cosine decay of both rates to this fraction at the end
    kl_weight: float = 0.02
    goal_weight: float = 0.5  # weight of the auxiliary goal-pose loss
    plan_steps: int = 12  # plan poses fed to the plan encoder (evenly spaced, the grasp kept)
    val_fraction: float = 0.1  # episodes held out for the validation loss
    log_every: int = 25
    checkpoint_every: int = 200


@dataclass
class OnlineConfig:
    envs: int = 8
    env_steps: int = 4000  # env steps over all actors
    updates_per_step: float = 0.125  # gradient updates per env step (0.125: one per batch of 8)
    warmup_steps: int = 400  # env steps before the first update
    batch_size: int = 32
    replay_size: int = 20_000
    critic_lr: float = 3e-4
    classifier_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.01  # Polyak rate of the target critic
    replan_every: int = 12
    num_latents: int = 8
    random_latent_prob: float = 0.1
    option_threshold: float = 0.7
    option_window: int = 10  # G(s) learns from, and may switch in, the last steps of a plan
    log_every: int = 200  # env steps
    checkpoint_every: int = 1000  # env steps


@dataclass
class EvalConfig:
    """The fixed test protocol: for each obstacle count, ``scenes_per_count`` seeded scenes of
    held-out objects (the procedural test split: the training set's kind; ``household`` for the
    real-object meshes); run r uses seeds ``seed + 1000 * r + ...``, identical for every row."""

    object_set: str = "procedural"
    split: str = "test"
    obstacle_counts: tuple[int, ...] = (3, 4, 5, 6, 7)
    scenes_per_count: int = 4
    runs: int = 2
    envs: int = 8
    seed: int = 500_000
    rows: tuple[str, ...] = (
        "hcg",
        "expert_plan",
        "bc",
        "zero_latent",
        "no_replan",
        "open_loop_expert",
        "untrained",
    )


@dataclass
class TrainConfig:
    preset: str = "cpu-small"
    model: str = "cpu_small"  # an HCGConfig preset
    device: str = "auto"  # "auto": cuda when available, else cpu
    seed: int = 0
    threads: int = 0  # torch CPU threads; 0 leaves torch's default
    collect: CollectConfig = field(default_factory=CollectConfig)
    offline: OfflineConfig = field(default_factory=OfflineConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    def model_config(self):
        from hcg.models import HCGConfig

        return HCGConfig.preset(self.model)


SECTIONS = {
    "collect": CollectConfig,
    "offline": OfflineConfig,
    "online": OnlineConfig,
    "eval": EvalConfig,
}


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.json"))


def from_dict(data: dict[str, Any], base: TrainConfig | None = None) -> TrainConfig:
    """A config from ``data`` laid over ``base`` (default: the dataclass defaults). Unknown
    keys are errors, so a typo cannot silently train with a default."""
    config = base or TrainConfig()
    top = {f.name for f in dataclasses.fields(TrainConfig)}
    for key, value in data.items():
        if key not in top:
            raise ValueError(f"unknown config key {key!r}; known: {sorted(top)}")
        if key in SECTIONS:
            section = getattr(config, key)
            names = {f.name: f for f in dataclasses.fields(section)}
            for k, v in value.items():
                if k not in names:
                    raise ValueError(f"unknown config key {key}.{k}; known: {sorted(names)}")
                default = getattr(section, k)
                setattr(section, k, tuple(v) if isinstance(default, tuple) else v)
        else:
            setattr(config, key, value)
    return config


def load(name_or_path: str | Path, overrides: list[str] | None = None) -> TrainConfig:
    """A preset name (``cpu-small``, ``paper``) or a JSON file, then ``section.key=value``
    overrides (values parsed as JSON, else taken as strings)."""
    path = Path(name_or_path)
    if not path.suffix:
        path = PRESET_DIR / f"{name_or_path}.json"
        if not path.exists():
            raise ValueError(f"unknown preset {name_or_path!r}; choose from {preset_names()}")
    if not path.exists():
        raise ValueError(f"no config file {path}")
    config = from_dict(json.loads(path.read_text()))
    for item in overrides or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r} is not section.key=value")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        section, _, name = key.partition(".")
        from_dict({section: {name: value}} if name else {section: value}, config)
    return config


def pick_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
