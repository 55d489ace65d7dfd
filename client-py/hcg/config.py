"""Training configuration: one JSON file per run, made from a preset (``cpu-small``,
``cpu-long`` or ``paper``) with optional overrides. Every run folder keeps the exact
``config.json`` it was trained with, so a resumed run or an evaluation reads the same settings
back.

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

from hcg.models.sizes import HCGConfig, grouping_levels

PRESET_DIR = Path(__file__).with_name("configs")
DEFAULT_PRESET = "cpu-small"


@dataclass
class CollectConfig:
    """Expert demonstrations: cluttered scenes for the hierarchy, single-object scenes for the
    single-object policy. Seeds are 0.. for clutter and 1_000_000.. for single objects."""

    clutter_scenes: int = 200
    single_scenes: int = 40
    obstacles: tuple[int, int] = (3, 7)
    object_set: str = "procedural"
    # The objects every stage trains on (collect, DAgger, online): protocol 2.0 trains on
    # "fit", the train objects less the validation ones, so that the validation set sees
    # objects no stage trained on; "train" (fit + validation) is protocol 1.0's.
    split: str = "fit"
    num_points: int = 512
    max_target_points: int = 128
    perturb: float = 0.2
    envs: int = 2
    # The env's automatic grasp trigger for every pool of the run (collect, DAgger, online,
    # eval); None keeps the server's (30 target points between the pads), 0 turns it off so
    # that every policy, the expert included, grasps only when it asks to.
    grasp_trigger_points: int | None = None
    # Probe every demonstration step with a grasp in the server (Rollout's probe_grasps) and
    # store whether closing there succeeds (closure_success): hindsight grasp labels.
    probe_grasps: bool = False


@dataclass
class OfflineConfig:
    batch_size: int = 32
    # torch threads for the offline phases (0: the run's ``threads``). Nothing simulates beside
    # them (the server waits), but two threads pay only on a machine with nothing else running
    # and collapse beside anything that is (docs/reports/performance.md#the-torch-side).
    threads: int = 0
    policy_steps: int = 1500  # plan encoder + plan-conditioned policy + sampler, jointly
    bc_steps: int = 600  # the policy without a latent (a baseline row)
    single_steps: int = 400  # the single-object policy
    lr: float = 3e-4
    encoder_lr: float = 1e-3  # the PointNet++ state encoders
    lr_final_fraction: float = 0.1  # cosine decay of both rates to this fraction at the end
    kl_weight: float = 0.02
    kl_free_nats: float = 0.5  # per sampler latent dimension, KL below this is not penalised
    goal_weight: float = 0.5  # weight of the auxiliary goal-pose loss
    grasp_weight: float = 0.05  # weight of the grasp decision's cross-entropy
    # What the grasp decision learns: "expert" (the expert grasps on this step: one positive
    # per demonstration) or "hindsight" (closing on this step succeeds, probed in the server:
    # collect.probe_grasps / dagger.probe_grasps; steps of data without probes keep "expert").
    grasp_labels: str = "expert"
    steps_weight: float = 0.02  # weight of the plan-steps-to-go error
    # Weight (metres per radian) of the action's rotation-vector L1 beside the point matching,
    # which alone under-weighs turns about the approach axis (``rotation_loss``); 0.1 makes a
    # turn about it cost about what one about x costs there.
    rotation_weight: float = 0.0
    plan_steps: int = 12  # plan poses fed to the plan encoder (evenly spaced, the grasp kept)
    val_fraction: float = 0.1  # episodes held out for the validation loss
    # Sample each stored cloud's PointNet++ centres and balls once, before training, instead of
    # in every batch: about a quarter of a cpu-small policy step. It holds (centres x balls)
    # int16 indices per step: 2.7 kB at cpu-small's sizes, 116 kB at the paper's (off there).
    cache_groups: bool = True
    log_every: int = 25
    checkpoint_every: int = 200


@dataclass
class DaggerConfig:
    """DAgger on the server's expert: each round runs the current policy on fresh training
    scenes, asks the expert for its plan from every state the policy visits, stores those
    labelled states as a dataset and fine-tunes on the expert data plus every round so far.
    The plan-conditioned policy acts with the expert's own plan as its latent (re-embedded
    every ``online.replan_every`` steps), or on ``sampled_fraction`` of a round's episodes
    with the plan sampler's draws (the ``sampled`` acting mode: the states the hierarchy's
    own latents lead to); the single-object policy acts alone on scenes without obstacles.
    BC (the latent-free baseline) has rounds of its own: BC acts (the ``bc`` mode) on its own
    fresh scenes, the same expert labels them, and BC is fine-tuned on the expert data plus
    its own rounds only (never the policy's); ``bc_rounds = 0`` leaves BC trained on the
    expert demonstrations alone. Seeds: 2_000_000 + 100_000 * round (clutter), + 25_000 (BC's),
    + 50_000 (single)."""

    rounds: int = 1
    episodes: int = 64  # cluttered-scene episodes per round
    single_rounds: int = 1
    single_episodes: int = 32
    bc_rounds: int = 1  # BC's own rounds (0: BC on the expert data alone)
    bc_episodes: int = 64  # cluttered-scene episodes per BC round
    envs: int = 8
    finetune_steps: int = 600  # policy steps after each round
    single_finetune_steps: int = 300
    bc_finetune_steps: int = 600  # BC steps after each of its rounds
    expert_action_prob: float = 0.0  # chance per step of executing the expert's action instead
    sampled_fraction: float = 0.0  # share of a round's clutter episodes acted with sampled latents
    # The labelling expert's approach corridor (None: the server's 0.25 rad, 0.025 m): from a
    # hand inside it the expert goes straight on to the grasp, from outside back to the
    # standoff. The learned policy's near-target states sit mostly outside the default one,
    # so their labels say "back off" where the demonstrations say "on"
    # (docs/experiments/cpu-small.md#run-p).
    approach_rad: float | None = None
    approach_lateral_m: float | None = None
    threads: int = 1  # torch threads while the server simulates and plans beside it
    # Probe every labelled state with a grasp in the server (ProbeGrasp) and store whether
    # closing there succeeds (closure_success), as collect.probe_grasps does for the expert.
    probe_grasps: bool = False


@dataclass
class OnlineConfig:
    envs: int = 8
    env_steps: int = 4000  # env steps over all actors
    updates_per_step: float = 0.125  # gradient updates per env step (0.125: one per batch of 8)
    warmup_steps: int = 400  # env steps before the first update
    batch_size: int = 32
    replay_size: int = 20_000
    # The share of every critic batch (round(expert_fraction * batch_size) rows) drawn from the
    # demonstration replay: the run's clutter expert and DAgger episodes, each step with the
    # frozen plan encoder's embedding of the expert's plan from it and the episode's return
    # (hcg.train.expert_replay; the original's is 0.5, from successful expert episodes). It
    # holds at most expert_replay_size steps (whole episodes, a seeded choice), each 2 clouds
    # of float16 plus their cached groups: 14.0 kB per step at cpu-small's sizes.
    expert_fraction: float = 0.0
    expert_replay_size: int = 10_000
    # Sample the PointNet++ groups of each transition's two clouds once, when its episode enters
    # the replay, instead of in every update that draws it (each is drawn ~8 times at cpu-small's
    # rates): the same indices, as the update samples them from the stored float16 clouds. Holds
    # 2 x 2.7 kB per transition at cpu-small's sizes, 2 x 116 kB at the paper's (off there).
    cache_groups: bool = True
    # Run the learner's updates while the server steps the actors (the step's send, the
    # updates, then its reply) instead of after the step: the actors then act on the critic
    # of one update before, in a fixed order (deterministic for fixed settings). It pays where
    # the server has cores of its own (another machine, or `serve --threads 1` beside one
    # learner thread); on 2 cores shared with a 2-thread server it bought nothing
    # (docs/reports/performance.md#the-torch-side).
    overlap: bool = False
    critic_lr: float = 3e-4
    classifier_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.01  # Polyak rate of the target critic
    replan_every: int = 12
    num_latents: int = 8
    # HCG acting greedily (evaluation) draws its latents at this scale about the prior's mean:
    # c ~ N(0, latent_scale^2 I), or m(s) + latent_scale s(s) eps with a learned prior (the
    # model option ``sampler_learned_prior``, on in cpu-small); the online phase's exploring
    # actors and the critic's target keep the prior's unit scale, so the critic learns about
    # all the sampler proposes (1.0: the paper's; docs/reports/diagnostics.md#the-draws).
    latent_scale: float = 1.0
    random_latent_prob: float = 0.1
    option_threshold: float = 0.7
    # The option may switch only in the last option_window steps of the plan (the policy's
    # predicted plan steps to go), and G(s) learns from the steps after a switch.
    option_window: int = 4
    grasp_threshold: float = 0.5  # the learned policies grasp when sigmoid(grasp logit) > this
    # ... or when their predicted grasp pose (the goal head, trained on every labelled step) is
    # within this many metres of the hand: the expert's own rule, closing at its grasp pose
    # (0: off; the grasp logit has at most one label per demonstration and rarely fires).
    grasp_goal_m: float = 0.0
    # Within this many metres of its predicted grasp pose the policy moves straight onto it
    # (the goal as the action) instead of its action head's step (0: off).
    goal_reach_m: float = 0.0
    log_every: int = 200  # env steps
    checkpoint_every: int = 1000  # env steps
    # Restart the actors (new scenes, episodes in flight dropped) at every checkpoint, as a
    # resume from it does, so a run killed and resumed ends with the same tensors as one
    # that was not; costs the dropped steps, up to envs x horizon per checkpoint.
    exact_resume: bool = False
    threads: int = 1  # torch threads while the server simulates beside it (0: unchanged)
    # On a Ray cluster (`train online --ray`): acting actors, each with its own `envs` envs on
    # its node's server (0: one per hcg_slot), and vector steps per actor call (each call
    # returns its finished episodes; the learner updates, then sends new weights).
    actors: int = 0
    steps_per_call: int = 16


@dataclass
class EvalConfig:
    """The evaluation protocol: named scene sets, each of seeded scenes per obstacle count,
    every row of a set on exactly the same scenes (``hcg.eval.sets.EVAL_SETS``):

    - ``validation``: held-out procedural objects of the validation split (no stage trains on
      them: ``collect.split`` is "fit"), seeds ``seed + 400_000 + ...`` (disjoint from the
      training data's 0.. and 1_000_000..); for every tuning decision, with its own sizes and
      rows (``validation_*``).
    - ``test``: procedural objects of the held-out test split, seeds ``seed + 300_000 + ...``
      (protocol 2.0's fresh range); ``scenes_per_count`` x ``runs`` per obstacle count.
    - ``household``: the held-out household meshes, seeds ``seed + 100_000 + ...``; its own
      sizes (``household_*``), and the test rows unless ``household_rows`` names others.
    - ``test_paper_rule``: the test set's scenes with 70-step episodes, rows
      ``paper_rule_rows`` (the paper's test rule, one row).

    Run r of a set uses seeds ``base + 1000 * r + 100 * obstacles + i``. ``diversity_scenes``
    test scenes measure how far apart the sampler's latent plans end (the ``hcg`` row)."""

    sets: tuple[str, ...] = ("validation", "test", "household", "test_paper_rule")
    obstacle_counts: tuple[int, ...] = (3, 4, 5, 6, 7)
    scenes_per_count: int = 4  # test
    runs: int = 2  # test
    validation_scenes_per_count: int = 4
    validation_runs: int = 1
    validation_rows: tuple[str, ...] = ("hcg", "expert_plan", "bc", "zero_latent", "prior_mean")
    household_scenes_per_count: int = 4
    household_runs: int = 1
    household_rows: tuple[str, ...] = ()  # empty: the test set's rows
    paper_rule_rows: tuple[str, ...] = ("hcg_paper_rule",)  # the test_paper_rule set's rows
    diversity_scenes: int = 10
    envs: int = 8
    # torch threads while the server simulates beside the agent (0: unchanged). Outcomes are
    # reproducible for a fixed envs and threads; float sums differ with either, and closed-loop
    # episodes amplify that into different endings on some scenes.
    threads: int = 1
    # Env groups stepped in turn, so that the server steps one while the agent acts for the
    # next (``hcg.eval.runner.run_episodes``). Outcomes are reproducible for a fixed envs,
    # threads and groups; 1 steps the whole pool at once.
    groups: int = 1
    seed: int = 500_000
    rows: tuple[str, ...] = (
        "hcg",
        "expert_plan",
        "bc",
        "zero_latent",
        "no_replan",
        "no_option",
        "prior_mean",
        "open_loop_expert",
        "untrained",
    )
    # Videos (hcg.eval.videos): this many episodes per row of the set ``video_set`` (or the
    # first set evaluated), on its first scenes, in OUT/<set>/videos/<row>.mp4; 0: no videos.
    video_episodes: int = 2
    video_set: str = "test"


@dataclass
class TrainConfig:
    preset: str = "cpu-small"
    model: str = "cpu_small"  # an HCGConfig preset
    # HCGConfig fields laid over that preset, e.g. {"plan_poses": false} for the layout before
    # the plan encoder read its poses (an ablation; a run keeps them in its config.json).
    model_options: dict = field(default_factory=dict)
    device: str = "auto"  # "auto": cuda when available, else cpu
    seed: int = 0
    threads: int = 0  # torch CPU threads; 0 leaves torch's default
    collect: CollectConfig = field(default_factory=CollectConfig)
    offline: OfflineConfig = field(default_factory=OfflineConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    def scene_options(
        self,
        obstacles: tuple[int, int] | None = None,
        object_set: str | None = None,
        split: str | None = None,
        *,
        single: bool = False,
        grouping: bool = False,
    ) -> dict[str, Any]:
        """The pool options of this run's scenes (``hcg.make_vec`` and ``collect`` keywords):
        the ``collect`` section's objects, split, obstacle range, points and grasp trigger.
        ``obstacles`` (min, max), ``object_set`` and ``split`` replace the section's (an
        evaluation set's own objects and a fixed count); ``single``: the single-object policy's
        scenes, without obstacles; ``grouping``: the server also sends, with every observation,
        the PointNet++ groups the model's state encoders sample (``grouping_levels``), so the
        agent acting on the pool does not sample them itself."""
        c = self.collect
        lo, hi = obstacles if obstacles is not None else (0, 0) if single else c.obstacles
        extra = {}
        if grouping:
            extra["grouping"] = grouping_levels(self.model_config().encoder, c.num_points)
        return extra | {
            "object_set": object_set or c.object_set,
            "split": split or c.split,
            "min_obstacles": lo,
            "max_obstacles": hi,
            "num_points": c.num_points,
            "max_target_points": c.max_target_points,
            "grasp_trigger_points": c.grasp_trigger_points,
        }

    def model_config(self) -> HCGConfig:
        """The networks' sizes: the ``model`` preset with ``model_options`` laid over it."""
        base = HCGConfig.preset(self.model)
        known = {f.name: f for f in dataclasses.fields(HCGConfig) if f.name != "encoder"}
        options = {}
        for key, value in self.model_options.items():
            if key not in known:
                raise ValueError(f"unknown model option {key!r}; known: {sorted(known)}")
            default = getattr(base, key)
            options[key] = tuple(value) if isinstance(default, tuple) else value
        return dataclasses.replace(base, **options)


SECTIONS = {
    "collect": CollectConfig,
    "offline": OfflineConfig,
    "dagger": DaggerConfig,
    "online": OnlineConfig,
    "eval": EvalConfig,
}


OBJECT_SETS = ("procedural", "household")
# The object splits a pool can ask for (proto Split); the household set has no validation one.
SPLITS = ("train", "test", "all", "validation", "fit")


def check_objects(object_set: str, split: str, where: str) -> None:
    """Raises ValueError naming ``where`` for an unknown object set or split, or a split the
    set does not have (the household set's validation)."""
    if object_set not in OBJECT_SETS:
        raise ValueError(f"{where}: object_set must be one of {OBJECT_SETS}, got {object_set!r}")
    if split not in SPLITS:
        raise ValueError(f"{where}: split must be one of {SPLITS}, got {split!r}")
    if object_set == "household" and split == "validation":
        raise ValueError(
            f"{where}: the household object set has no validation split (only procedural "
            "objects do); use fit, train or test"
        )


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
    """A preset name (``cpu-small``, ``cpu-long``, ``paper``) or a JSON file, then
    ``section.key=value`` overrides (values parsed as JSON, else taken as strings). A file's
    ``"base"`` names a preset (or file) it is laid over, so it holds only what differs."""
    path = Path(name_or_path)
    if not path.suffix:
        path = PRESET_DIR / f"{name_or_path}.json"
        if not path.exists():
            raise ValueError(f"unknown preset {name_or_path!r}; choose from {preset_names()}")
    if not path.exists():
        raise ValueError(f"no config file {path}")
    data = json.loads(path.read_text())
    base = data.pop("base", None)
    config = from_dict(data, load(base) if base else None)
    for item in overrides or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r} is not section.key=value")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        section, _, name = key.partition(".")
        if section == "model_options" and name:
            # One option laid over the preset's others (``model_options={...}`` replaces them).
            value = {**config.model_options, name: value}
            name = ""
        from_dict({section: {name: value}} if name else {section: value}, config)
    check_objects(config.collect.object_set, config.collect.split, "collect")
    return config


def for_run(
    run: str | Path,
    preset: str | None = None,
    overrides: list[str] | None = None,
    free: tuple[str, ...] = (),
) -> TrainConfig:
    """The run folder's config: read back from ``RUN/config.json``, or made from ``preset``
    (default ``DEFAULT_PRESET``) and ``overrides`` and saved there. Sections named in ``free``
    may differ from the saved config (``eval`` for an evaluation, which changes nothing
    trained); they apply to this command only and are not saved. A different config is
    refused rather than mixed into the same checkpoints."""
    run = Path(run)
    saved = run / "config.json"
    if not saved.exists():
        config = load(preset or DEFAULT_PRESET, overrides)
        run.mkdir(parents=True, exist_ok=True)
        config.save(saved)
        return config
    stored = load(saved)
    if not (preset or overrides):
        return stored
    wanted = load(preset or saved, overrides)
    fixed = {k: v for k, v in wanted.to_dict().items() if k not in free}
    if fixed != {k: v for k, v in stored.to_dict().items() if k not in free}:
        also = f" (only {', '.join(free)} may change here)" if free else ""
        raise ValueError(
            f"{run} was made with another config ({saved}){also}; use another "
            "folder, or drop --config/--set to continue this run"
        )
    return wanted
