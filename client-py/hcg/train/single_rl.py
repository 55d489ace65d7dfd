"""An RL fine-tune of the single-object policy: TD3 with a behaviour-cloning term, as GA-DDPG
trains its grasping policy (issue 33, item 4; ``python -m hcg train single-rl``).

Acting: the run's trained single-object policy (``nets.single``, which sees only the target's
points) plays obstacle-free scenes of the run's training objects (``config.scene_options(
single=True)``, the single-object DAgger rounds' scenes) through the agent's own decision rule
(``hcg.agent.agent.Agent``, mode ``single``: it may replace the action by the predicted goal
near the grasp pose and decides the grasp), plus Gaussian exploration noise on the action it
sends: per component a standard deviation of ``noise`` times the server's clip bound (0.1 m
for a translation, pi/6 rad for a rotation by default: ``env.single_action_space``), then
clipped to those bounds, as the server clips. The action stored is the one sent, so the one
executed. Scenes come in waves of ``envs`` from ``seeds.SINGLE_RL`` (wave w's env i plays
``SINGLE_RL + w * envs + i``); a wave's episodes enter the replay whole when they end (so each
step knows its Monte-Carlo return), and waves follow until ``env_steps`` steps were acted (the
last wave is played out).

Critic: a fresh twin Q(s, a) (``hcg.models.critic.ActionCritic``, seeded by the run's seed),
on the env's sparse reward (on an episode's last step: +1 success, -1 collision, else 0). The
action it scores is the arm's; the grasp decision is the policy's own and learns from the BC
term alone. Its target is TD3's, min over the target twins at the
target actor's action with clipped smoothing noise (``TARGET_NOISE`` of the bound, clipped at
``TARGET_NOISE_CLIP``), mixed half and half with the Monte-Carlo return as the online stage's
(``hcg.models.losses.critic_target``, ``hcg.train.replay.episode_targets``).

Actor: every ``POLICY_DELAY``-th critic update, ``bc_weight`` times the offline single-object
loss (``hcg.train.offline.single_loss``) on a batch of the run's single-object demonstrations
and single DAgger rounds (``RUN/data/single``, ``RUN/data/dagger_single_r*``; the training
part of the offline split) plus ``rl_weight`` times -Q1(s, pi(s)) / mean |Q1| (detached) on a
replay batch, over the steps where the agent moved the arm (not those where it grasped: there
the arm action is not executed). The actor's learning rates are the offline ones at the end of
their cosine decay (``offline.lr`` and ``offline.encoder_lr`` times ``lr_final_fraction``), the
critic's ``online.critic_lr``; target networks follow by ``online.tau`` after each actor
update. Updates: ``updates_per_step`` per env step (credited as the online stage does), none
until the replay holds ``WARMUP_EPISODES`` episodes.

Every call starts from the networks before the first call (``RUN/checkpoints/
before_single_rl.pt``, kept then), so a second call with the same settings gives the same
tensors; a call is not resumed (a killed one is simply run again). The result: the single
policy in ``models.pt`` (trained flag ``single_rl``), the critic, its target and the target
actor in ``RUN/checkpoints/single_rl.pt`` with the settings, metrics of phase ``single_rl``
(the exploring actor's success rate over the episodes that ended in each log interval,
``--log-every`` env steps, by default ``online.log_every``; the critic's loss and Q, the actor's
terms)."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

import hcg
from hcg import seeds as seed_map
from hcg.agent.agent import Agent
from hcg.config import TrainConfig
from hcg.models.critic import ActionCritic
from hcg.models.losses import critic_target, soft_update
from hcg.models.networks import Networks, load_networks, save_atomic, save_networks
from hcg.models.observation import Observation
from hcg.models.pointnet2 import pack_groups, unpack_groups
from hcg.models.policies import target_only_points
from hcg.progress import progress_bar
from hcg.runtime import torch_threads
from hcg.train.batches import ExpertSteps, load_expert_steps, split_episodes, with_groups
from hcg.train.offline import make_optimizer, single_loss
from hcg.train.replay import FIELDS as REPLAY_FIELDS
from hcg.train.replay import Replay, episode_rows, stored_cloud
from hcg.train.runlog import RunLog

TAG = "single_rl"
POLICY_DELAY = 2  # critic updates per actor update
TARGET_NOISE = 0.2  # the target action's smoothing noise, a fraction of the clip bound
TARGET_NOISE_CLIP = 0.5
WARMUP_EPISODES = 4  # no updates until the replay holds this many episodes
MAX_UPDATES_PER_STEP = 16.0
MAX_ENVS = 64

# The replay's rows: the clutter replay's fields (``hcg.train.replay.FIELDS``) less the plan's
# and the option's, plus the action sent and whether the agent grasped.
_STATE = ("points", "joints", "remaining")
_OUTCOME = (
    "reward",
    "done",
    "mc_return",
    "next_points",
    "next_joints",
    "next_remaining",
    "success",
)
FIELDS = {
    **{k: REPLAY_FIELDS[k] for k in _STATE},
    "action": (lambda p, z: (6,), np.float32),  # the action sent (executed unless grasping)
    "grasp": (lambda p, z: (), bool),  # the agent asked to grasp (the arm did not move)
    **{k: REPLAY_FIELDS[k] for k in _OUTCOME},
}


@dataclass(frozen=True)
class Settings:
    """The command's own settings (the rest is the run's config)."""

    env_steps: int = 2000
    updates_per_step: float = 0.25
    bc_weight: float = 1.0
    rl_weight: float = 0.1
    noise: float = 0.1
    envs: int = 8
    log_every: int = 0  # env steps per log record; 0: online.log_every

    def check(self) -> None:
        """A ValueError naming the first setting out of range."""

        def number(name: str, lo: float, hi: float) -> float:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {value!r}")
            return value

        most = seed_map.SINGLE_RL_SPAN - MAX_ENVS
        if not (isinstance(self.env_steps, int) and 1 <= self.env_steps <= most):
            raise ValueError(f"env_steps must be an integer in 1..{most}, got {self.env_steps!r}")
        if not (isinstance(self.envs, int) and 1 <= self.envs <= MAX_ENVS):
            raise ValueError(f"envs must be an integer in 1..{MAX_ENVS}, got {self.envs!r}")
        if not (isinstance(self.log_every, int) and self.log_every >= 0):
            raise ValueError(f"log_every must be an integer >= 0, got {self.log_every!r}")
        if number("updates_per_step", 0.0, MAX_UPDATES_PER_STEP) <= 0:
            raise ValueError("updates_per_step must be > 0")
        number("bc_weight", 0.0, 1e6)
        number("rl_weight", 0.0, 1e6)
        number("noise", 0.0, 1.0)
        if self.bc_weight == 0 and self.rl_weight == 0:
            raise ValueError("bc_weight and rl_weight are both 0: the actor would not train")


def wave_seeds(wave: int, envs: int) -> list[int]:
    """The scene seeds of wave ``wave`` (0-based) of ``envs`` scenes."""
    first = seed_map.SINGLE_RL + wave * envs
    if first + envs > seed_map.SINGLE_RL + seed_map.SINGLE_RL_SPAN:
        raise ValueError(f"wave {wave} of {envs} scenes runs past the single-RL seed range")
    return list(range(first, first + envs))


def demonstration_folders(run: Path, config: TrainConfig) -> list[Path]:
    """The run's single-object expert data (``RUN/data/single``) and its single DAgger rounds
    up to ``dagger.single_rounds`` (those that exist); a ValueError without the expert data."""
    expert = run / "data" / "single"
    if not (expert / "meta.json").exists():
        raise ValueError(f"{run}: no single-object expert dataset at {expert} (the BC term's data)")
    rounds = [
        run / "data" / f"dagger_single_r{r}" for r in range(1, config.dagger.single_rounds + 1)
    ]
    return [expert, *(f for f in rounds if (f / "meta.json").exists())]


def load_demonstrations(run: Path, config: TrainConfig) -> ExpertSteps:
    """The BC term's steps: the single-object demonstrations and rounds, with the groups of
    their target-only clouds, the training part of the offline stage's split."""
    o = config.offline
    steps = load_expert_steps(demonstration_folders(run, config), o.plan_steps, o.grasp_labels)
    steps = with_groups(
        steps, config.model_config().encoder, target_only=True, cache=run / "cache" / "groups"
    )
    return split_episodes(steps, o.val_fraction, config.seed)[0]


def target_groups(nets: Networks, points: np.ndarray) -> np.ndarray:
    """Packed groups (N, G) of the target-only clouds of ``points`` (N, P, 4), sampled from
    the float16 clouds the replay gives back (what the actor and the critic encode)."""
    cloud = torch.as_tensor(stored_cloud(points))
    with torch.no_grad():
        return pack_groups(nets.single.encoder.groups(target_only_points(cloud))).numpy()


def play_wave(
    env,
    agent: Agent,
    seeds: list[int],
    noise: float,
    rng: np.random.Generator,
    gamma: float,
    on_step: Callable[[int], None] | None = None,
    on_episode: Callable[[dict[str, np.ndarray], bool], None] | None = None,
) -> list[tuple[dict[str, np.ndarray], bool]]:
    """One episode per env of ``env`` on ``seeds``, acted by ``agent`` with Gaussian noise of
    ``noise`` times the clip bound on every action sent, clipped to the bounds; returns each
    episode's replay rows (with returns) and its success. ``on_step(n)`` after each step, with
    the envs that acted; ``on_episode(rows, success)`` as each episode ends, before it."""
    b = env.num_envs
    bound = np.asarray(env.single_action_space.high, np.float32)
    obs, info = env.reset(seed=list(seeds))
    agent.reset(np.ones(b, bool))
    active = np.ones(b, bool)
    steps: list[list[dict]] = [[] for _ in range(b)]
    ended: list[tuple[dict, bool] | None] = [None] * b
    for _ in range(int(env.pool_options.horizon) + 2):
        rows = np.flatnonzero(active)
        if len(rows) == 0:
            break
        actions, grasp = agent.act(obs, info, env, active)
        if noise > 0:
            actions[rows] += rng.normal(size=(len(rows), 6)).astype(np.float32) * noise * bound
        actions = np.clip(actions, -bound, bound).astype(np.float32)
        next_obs, reward, term, trunc, next_info = env.step(actions, grasp=grasp)
        done = term | trunc
        for i in rows:
            steps[i].append(
                {
                    "points": obs["points"][i],
                    "joints": obs["joints"][i],
                    "remaining": int(obs["remaining"][i, 0]),
                    "action": actions[i].copy(),
                    "grasp": bool(grasp[i]),
                    "reward": float(reward[i]),
                    "done": float(done[i]),
                    "next_points": next_obs["points"][i],
                    "next_joints": next_obs["joints"][i],
                    "next_remaining": int(next_obs["remaining"][i, 0]),
                }
            )
            if done[i]:
                success = bool(next_info["success"][i])
                episode = episode_rows(steps[i], success, gamma)
                ended[i] = (episode, success)
                active[i] = False
                if on_episode is not None:
                    on_episode(episode, success)
        if on_step is not None:
            on_step(len(rows))
        obs, info = next_obs, next_info
    if active.any():
        raise RuntimeError(f"episodes of seeds {np.asarray(seeds)[active]} did not end")
    return [e for e in ended if e is not None]


class SingleRL:
    """The updates: the twin action critic (TD3's target mixed with the Monte-Carlo return)
    and, delayed, the actor (BC term + normalised Q term), with their target copies."""

    def __init__(
        self,
        nets: Networks,
        config: TrainConfig,
        settings: Settings,
        demos: ExpertSteps,
        bound: np.ndarray,
    ):
        self.nets, self.config, self.settings, self.demos = nets, config, settings, demos
        self.bound = torch.as_tensor(bound, dtype=torch.float32)
        nets.requires_grad_(False)
        self.actor = nets.single.requires_grad_(True)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed + 21)
            self.critic = ActionCritic(config.model_config())
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.online.critic_lr)
        self.actor_opt = make_optimizer([self.actor], config)
        for group in self.actor_opt.param_groups:  # where the offline fine-tunes' decay ended
            group["lr"] *= config.offline.lr_final_fraction
        self.generator = torch.Generator().manual_seed(config.seed * 1000 + 23)
        self.critic_updates = 0
        self.actor_updates = 0

    def _groups(self, b: dict, key: str, points: torch.Tensor):
        return unpack_groups(self.nets.config.encoder, b[key], points.shape[1])

    def update(self, replay: Replay, rng: np.random.Generator) -> dict[str, float]:
        o = self.config.online
        b = replay.sample(o.batch_size, rng, torch.device("cpu"))
        seen = Observation(b["points"], b["joints"], b["remaining"])
        groups = self._groups(b, "groups", b["points"])
        with torch.no_grad():
            after = Observation(b["next_points"], b["next_joints"], b["next_remaining"])
            next_groups = self._groups(b, "next_groups", b["next_points"])
            a2 = self.actor_target(after, next_groups).action
            smooth = torch.randn(a2.shape, generator=self.generator) * TARGET_NOISE
            a2 = a2 + smooth.clamp(-TARGET_NOISE_CLIP, TARGET_NOISE_CLIP) * self.bound
            a2 = torch.maximum(torch.minimum(a2, self.bound), -self.bound)
            q1t, q2t = self.critic_target(after, a2, next_groups)
            y = critic_target(
                b["reward"], b["done"], torch.minimum(q1t, q2t), b["mc_return"], o.gamma
            )
        q1, q2 = self.critic(seen, b["action"], groups)
        loss = (F.mse_loss(q1, y) + F.mse_loss(q2, y)) / 2
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.critic.parameters(), 10.0)
        self.critic_opt.step()
        self.critic_updates += 1
        out = {
            "critic_loss": loss.item(),
            "q_mean": q1.mean().item(),
            "target_mean": y.mean().item(),
        }
        if self.critic_updates % POLICY_DELAY == 0:
            out.update(self._actor_step(seen, groups, b["grasp"]))
        return out

    def _actor_step(self, seen: Observation, groups, grasped: torch.Tensor) -> dict[str, float]:
        s, o = self.settings, self.config.online
        total = torch.zeros(())
        out = {}
        if s.bc_weight > 0:
            idx = torch.randint(len(self.demos), (o.batch_size,), generator=self.generator)
            bc, _ = single_loss(self.nets, self.demos.batch(idx, torch.device("cpu")), self.config)
            total = total + s.bc_weight * bc
            out["bc_loss"] = bc.item()
        moved = ~grasped
        if s.rl_weight > 0 and moved.any():
            self.critic.requires_grad_(False)
            a = self.actor(seen[moved], tuple((c[moved], g[moved]) for c, g in groups)).action
            a = torch.maximum(torch.minimum(a, self.bound), -self.bound)
            q, _ = self.critic(seen[moved], a, tuple((c[moved], g[moved]) for c, g in groups))
            self.critic.requires_grad_(True)
            rl = -q.mean() / q.abs().mean().detach().clamp_min(1e-6)
            total = total + s.rl_weight * rl
            out.update(rl_loss=rl.item(), q_policy=q.mean().item())
        if total.requires_grad:
            self.actor_opt.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(self.actor.parameters(), 10.0)
            self.actor_opt.step()
            self.actor_updates += 1
        soft_update(self.critic, self.critic_target, o.tau)
        soft_update(self.actor, self.actor_target, o.tau)
        return out

    def state_dict(self) -> dict:
        return {
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_updates": self.critic_updates,
            "actor_updates": self.actor_updates,
        }


def check_run(run: Path, trained: dict) -> None:
    if not trained.get("single"):
        raise ValueError(
            f"{run}: the single-object policy is not trained yet (train offline first)"
        )


def train_single_rl(
    address: str,
    run: str | Path,
    config: TrainConfig,
    settings: Settings,
    progress: bool = True,
) -> dict:
    """The whole command on run folder ``run`` (its single-object policy trained): see the
    module's docstring. Returns the last log record with the totals."""
    settings.check()
    run = Path(run)
    if not (run / "models.pt").exists():
        raise ValueError(f"{run}: no models.pt (a trained run folder, its single policy trained)")
    before = run / "checkpoints" / "before_single_rl.pt"
    source = before if before.exists() else run / "models.pt"
    nets, trained = load_networks(config.model_config(), source, torch.device("cpu"))
    check_run(run, trained)
    demos = load_demonstrations(run, config)
    if not before.exists():
        save_networks(nets, before, trained)
    with torch_threads(config.online.threads):
        record = _train(address, run, config, settings, nets, demos, progress)
    save_networks(nets, run / "models.pt", dict(trained, single_rl=True))
    return record


def _train(address, run, config, settings, nets, demos, progress) -> dict:
    o = config.online
    log_every = settings.log_every or o.log_every
    torch.manual_seed(config.seed + 22)
    env = hcg.make_vec(
        address, settings.envs, seed=seed_map.SINGLE_RL, **config.scene_options(single=True)
    )
    bar = progress_bar(progress, total=settings.env_steps, desc="single-rl", unit="step")
    runlog = RunLog(run)
    runlog.truncate(TAG, -1)
    try:
        bound = np.asarray(env.single_action_space.high, np.float32)
        learner = SingleRL(nets, config, settings, demos, bound)
        probe = target_groups(nets, np.zeros((1, config.collect.num_points, 4), np.float32))
        replay = Replay(o.replay_size, config.collect.num_points, 0, probe.shape[1], fields=FIELDS)
        rng = np.random.default_rng([config.seed, 24])
        agent = Agent(nets, "single", config, env.num_envs, torch.device("cpu"), config.seed)
        state = {"env_steps": 0, "episodes": 0, "successes": 0, "credit": 0.0}
        stats: dict[str, list[float]] = {}
        ends: list[bool] = []
        record: dict = {}

        def on_step(n: int) -> None:
            nonlocal record
            at = state["env_steps"]
            state["env_steps"] += n
            bar.update(n)
            state["credit"] += n * settings.updates_per_step
            while state["credit"] >= 1.0:
                state["credit"] -= 1.0
                if state["episodes"] < WARMUP_EPISODES:
                    continue
                for k, v in learner.update(replay, rng).items():
                    stats.setdefault(k, []).append(v)
            if state["env_steps"] // log_every != at // log_every:
                record = log_record(stats, ends, learner, state)
                runlog.log(TAG, state["env_steps"], **record)
                bar.set_postfix(success=f"{record.get('success_rate', float('nan')):.2f}")
                stats.clear()
                ends.clear()

        def on_episode(rows: dict, success: bool) -> None:
            rows = dict(rows)
            rows["groups"] = target_groups(nets, rows["points"])
            rows["next_groups"] = target_groups(nets, rows["next_points"])
            replay.add_episode(rows)
            state["episodes"] += 1
            state["successes"] += success
            ends.append(success)

        wave = 0
        while state["env_steps"] < settings.env_steps:
            noise_rng = np.random.default_rng([config.seed, 25, wave])
            seeds = wave_seeds(wave, settings.envs)
            play_wave(env, agent, seeds, settings.noise, noise_rng, o.gamma, on_step, on_episode)
            wave += 1
        if stats or ends:
            record = log_record(stats, ends, learner, state)
            runlog.log(TAG, state["env_steps"], **record)
        save_atomic(
            {**learner.state_dict(), "settings": asdict(settings), **state},
            run / "checkpoints" / "single_rl.pt",
        )
    finally:
        runlog.close()
        bar.close()
        env.close()
    return {
        **record,
        "env_steps": state["env_steps"],
        "episodes": state["episodes"],
        "waves": wave,
        "success_rate_all": state["successes"] / max(state["episodes"], 1),
        "critic_updates": learner.critic_updates,
        "actor_updates": learner.actor_updates,
    }


def log_record(stats: dict, ends: list[bool], learner: SingleRL, state: dict) -> dict:
    record = {k: float(np.mean(v)) for k, v in stats.items()}
    if ends:
        record.update(success_rate=float(np.mean(ends)), episodes_ended=len(ends))
    record.update(
        episodes=state["episodes"],
        critic_updates=learner.critic_updates,
        actor_updates=learner.actor_updates,
    )
    return record
