"""Online training of the critic Q(s, z) and the option classifier G(s) against live actors.

The plan sampler and both policies stay frozen (from ``train offline``). Parallel actors (one
vector env on the server) act with the full hierarchy, exploring: the critic picks among
``num_latents`` sampled plans every ``replan_every`` steps, a random one with probability
``random_latent_prob``, and with probability ``SWITCH_PROB`` an episode switches to the
single-object policy at a random point of its option window (so G learns what switching there
leads to). Finished episodes go
into the replay buffer (with ``online.expert_fraction``, that share of every critic batch comes
from a demonstration replay of the run's expert and DAgger episodes: ``hcg.train.expert_replay``);
updates regress the twin critic on the mixed target
0.5 (r + gamma max_z' Q_target(s', z')) + 0.5 gamma^(T-t) r_T, over steps the plan policy acted,
and G on the episode's success, over steps at or after the switch. A checkpoint (critic, target,
classifier, optimisers, replay, counters, torch's random state) is written every
``checkpoint_every`` env steps. A resume starts fresh actors on new scenes (the episodes in flight
at the checkpoint are lost: their state lives in the server's envs and the agent); with
``online.exact_resume`` an uninterrupted run restarts its actors at every checkpoint alike, so a
killed and resumed run ends with the same tensors (docs/training.md#what-resumes-exactly).
"""

from __future__ import annotations

import sys
from collections import deque
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

import hcg
from hcg.agent.agent import Agent
from hcg.config import TrainConfig
from hcg.envs.groups import GroupSteps
from hcg.models.losses import critic_target, option_loss, soft_update
from hcg.models.networks import (
    Networks,
    load_checkpoint,
    load_networks,
    save_atomic,
    save_networks,
)
from hcg.models.observation import Observation
from hcg.models.pointnet2 import Groups, pack_groups, unpack_groups
from hcg.progress import progress_bar
from hcg.runtime import rng_state, set_rng_state, torch_threads
from hcg.train.expert_replay import build_expert_replay, expert_folders
from hcg.train.replay import Replay, episode_rows, stored_cloud
from hcg.train.runlog import RunLog

SWITCH_PROB = 0.3
TAG = "online"


class Learner:
    """The critic's and the classifier's optimisation (everything else frozen)."""

    def __init__(self, nets: Networks, config: TrainConfig, device: torch.device):
        self.nets, self.config, self.device = nets, config, device
        o = config.online
        nets.requires_grad_(False)
        nets.critic.requires_grad_(True)
        nets.classifier.requires_grad_(True)
        self.critic_opt = torch.optim.Adam(nets.critic.parameters(), lr=o.critic_lr)
        self.classifier_opt = torch.optim.Adam(nets.classifier.parameters(), lr=o.classifier_lr)
        if not 0.0 <= o.expert_fraction <= 1.0:
            raise ValueError(f"online.expert_fraction must be in [0, 1], got {o.expert_fraction}")
        # Rows of every critic batch from the demonstration replay (when one is given).
        self.expert_rows = int(round(o.expert_fraction * o.batch_size))

    def groups(self, b: dict, key: str, points: torch.Tensor) -> Groups:
        """The batch's groups of ``points`` (every state encoder of a preset samples alike):
        the replay's, sampled when the transition entered it, else sampled now."""
        encoder = self.nets.critic.encoder
        if key in b:
            return unpack_groups(encoder.config.encoder, b[key], points.shape[1])
        return encoder.groups(points)

    def batch(
        self, replay: Replay, rng: np.random.Generator, expert: Replay | None = None
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """A critic batch of ``online.batch_size`` rows, the last ``expert_rows`` of them from
        the demonstration replay ``expert`` (none without one), and which rows those are."""
        n_expert = self.expert_rows if expert is not None else 0
        size = self.config.online.batch_size
        b = replay.sample(size - n_expert, rng, self.device, where=None)
        if n_expert:
            e = expert.sample(n_expert, rng, self.device, where=None)
            b = {k: torch.cat([b[k], e[k]]) for k in b}
        is_expert = torch.arange(size, device=self.device) >= size - n_expert
        return b, is_expert

    def update(
        self, replay: Replay, rng: np.random.Generator, expert: Replay | None = None
    ) -> dict[str, float]:
        """One update of the critic (on a batch with ``expert_rows`` rows from ``expert``, the
        demonstration replay) and of the classifier (on the online replay alone)."""
        nets, o = self.nets, self.config.online
        out: dict[str, float] = {}
        b, is_expert = self.batch(replay, rng, expert)
        keep = ~b["switched"]
        if keep.any():
            with torch.no_grad():
                after = Observation(
                    b["next_points"],
                    b["next_joints"],
                    b["next_remaining"],
                    self.groups(b, "next_groups", b["next_points"]),
                )
                zs = nets.sampler.sample(after, o.num_latents)
                q1, q2 = nets.critic_target(after, zs)
                next_max = torch.minimum(q1, q2).amax(dim=1)
                y = critic_target(b["reward"], b["done"], next_max, b["mc_return"], o.gamma)
            q1, q2 = nets.critic(Observation.of(b, self.groups(b, "groups", b["points"])), b["z"])
            loss = (F.mse_loss(q1[keep], y[keep]) + F.mse_loss(q2[keep], y[keep])) / 2
            self.critic_opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(nets.critic.parameters(), 10.0)
            self.critic_opt.step()
            soft_update(nets.critic, nets.critic_target, o.tau)
            out.update(
                critic_loss=loss.item(),
                q_mean=q1[keep].mean().item(),
                target_mean=y[keep].mean().item(),
            )
            if expert is not None and self.expert_rows:
                out["expert_share"] = is_expert[keep].float().mean().item()
                for name, rows in (("q_expert", keep & is_expert), ("q_online", keep & ~is_expert)):
                    if rows.any():
                        out[name] = q1[rows].mean().item()
        g = replay.sample(o.batch_size, rng, self.device, where="option_mask")
        if g is not None:
            logits = nets.classifier(Observation.of(g, self.groups(g, "groups", g["points"])))
            loss = option_loss(logits, g["success"], g["option_mask"])
            self.classifier_opt.zero_grad(set_to_none=True)
            loss.backward()
            self.classifier_opt.step()
            out["option_loss"] = loss.item()
        return out

    def state_dict(self) -> dict:
        return {
            "critic_opt": self.critic_opt.state_dict(),
            "classifier_opt": self.classifier_opt.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.classifier_opt.load_state_dict(state["classifier_opt"])


def train_online(
    address: str,
    run_dir: str | Path,
    config: TrainConfig,
    device: torch.device,
    progress=True,
    expert_data: str | Path | None = None,
) -> Networks:
    """Trains the critic and the classifier until ``online.env_steps``; resumes from the last
    checkpoint. Needs ``models.pt`` from ``train offline``. ``expert_data``: the clutter
    expert dataset the demonstration replay reads (``online.expert_fraction``; by default
    ``RUN/data/clutter``), with the run's clutter DAgger rounds."""
    with torch_threads(config.online.threads):
        return _train_online(address, run_dir, config, device, progress, expert_data)


class OnlineLearning:
    """The learner's side of online training: the networks, the replay buffer, the updates,
    the log and the checkpoints, fed finished episodes by whoever acts (one local vector env
    here, or actors on a cluster: ``hcg.distributed.online``). Resumes from the checkpoint.
    With ``online.expert_fraction`` its critic batches draw that share from a demonstration
    replay of ``expert_data`` (the clutter expert dataset, by default ``RUN/data/clutter``) and
    the run's clutter DAgger rounds (``hcg.train.expert_replay``)."""

    def __init__(self, run_dir, config: TrainConfig, device, progress: bool, expert_data=None):
        self.run_dir = run_dir = Path(run_dir)
        models_path = run_dir / "models.pt"
        if not models_path.exists():
            raise ValueError(f"{models_path} not found: run `train offline` first")
        self.config, self.device = config, device
        model_config = config.model_config()
        self.nets, self.trained = load_networks(model_config, models_path, device)
        self.complete = bool(self.trained.get("critic") and self.trained.get("classifier"))
        if self.complete:
            return
        o = config.online
        self.learner = Learner(self.nets, config, device)
        self.group_size = 0
        if o.cache_groups:  # the packed groups' length for the preset's clouds
            probe = np.zeros((1, config.collect.num_points, 3), np.float32)
            self.group_size = replay_groups(self.nets, probe, device).shape[1]
        self.replay = Replay(
            o.replay_size, config.collect.num_points, model_config.z_dim, self.group_size
        )
        # The demonstration replay (``online.expert_fraction``), rebuilt alike on a resume.
        self.expert_replay: Replay | None = None
        if self.learner.expert_rows:
            self.expert_replay = build_expert_replay(
                self.nets,
                expert_folders(run_dir, config, expert_data),
                config,
                device,
                self.group_size,
                self.cloud_groups,
            )
        self.rng = np.random.default_rng(config.seed + 11)
        self.ckpt_path = run_dir / "checkpoints" / "online.pt"
        self.env_steps, self.updates, self.episodes, self.credit = 0, 0, 0, 0.0
        self.checkpointed = False  # set when ``advance`` wrote a checkpoint
        self.resumed_recent: list = []
        self.resumed_stats: dict[str, list[float]] = {}
        # The sampler's noise in the critic's targets comes from torch's global generator.
        torch.manual_seed(config.seed + 12)
        if self.ckpt_path.exists():
            ckpt = load_checkpoint(self.ckpt_path)
            nets = self.nets
            nets.critic.load_state_dict(ckpt["critic"])
            nets.critic_target.load_state_dict(ckpt["critic_target"])
            nets.classifier.load_state_dict(ckpt["classifier"])
            self.learner.load_state_dict(ckpt["learner"])
            self.replay.load_state_dict(ckpt["replay"])
            if self.replay.lacks_groups(ckpt["replay"]):  # a checkpoint from before 0.3.0
                self._regroup()
            self.rng.bit_generator.state = ckpt["rng"]
            self.env_steps, self.updates = ckpt["env_steps"], ckpt["updates"]
            self.episodes = ckpt["episodes"]
            self.credit = ckpt.get("credit", 0.0)
            if "torch_rng" in ckpt:  # older checkpoints lack these (a resume not exact)
                set_rng_state(ckpt["torch_rng"])
                self.resumed_recent = [tuple(r) for r in ckpt["recent"]]
                self.resumed_stats = ckpt["stats"]
            print(
                f"{TAG}: resuming at env step {self.env_steps} of {o.env_steps}",
                file=sys.stderr,
                flush=True,
            )
        self.log = RunLog(run_dir)
        self.log.truncate(TAG, self.env_steps)
        self.recent = deque(self.resumed_recent, maxlen=50)
        self.stats: dict[str, list[float]] = self.resumed_stats
        self.bar = progress_bar(
            progress, total=o.env_steps, initial=self.env_steps, desc=TAG, unit="step"
        )

    @property
    def finished(self) -> bool:
        return self.env_steps >= self.config.online.env_steps

    def cloud_groups(self, points: np.ndarray) -> np.ndarray:
        return replay_groups(self.nets, points, self.device)

    def _regroup(self) -> None:
        """The groups of every transition already in the replay (a checkpoint without them)."""
        data = self.replay.data
        for at in range(0, self.replay.size, 256):
            rows = slice(at, min(at + 256, self.replay.size))
            data["groups"][rows] = self.cloud_groups(data["points"][rows])
            data["next_groups"][rows] = self.cloud_groups(data["next_points"][rows])

    def add_episode(self, rows: dict[str, np.ndarray], success: bool, collision: bool) -> None:
        """One finished episode (``finish_episode``'s rows) into the replay buffer."""
        if self.group_size:
            rows = dict(rows)
            rows["groups"] = self.cloud_groups(rows["points"])
            rows["next_groups"] = self.cloud_groups(rows["next_points"])
        self.replay.add_episode(rows)
        self.recent.append((bool(success), bool(collision)))
        self.episodes += 1

    def advance(self, n: int) -> None:
        """``n`` more env steps acted: the updates they earn, then logs and checkpoints at
        their boundaries."""
        o = self.config.online
        self.env_steps += n
        self.bar.update(n)
        self.credit += n * o.updates_per_step
        while self.credit >= 1.0:
            self.credit -= 1.0
            if self.replay.size < o.warmup_steps:
                continue
            for k, v in self.learner.update(self.replay, self.rng, self.expert_replay).items():
                self.stats.setdefault(k, []).append(v)
            self.updates += 1
        env_steps = self.env_steps
        boundary = env_steps // o.log_every != (env_steps - n) // o.log_every
        if (boundary or self.finished) and (self.stats or self.recent):
            # Rates only once an episode has ended: long first episodes leave none yet.
            record = {k: float(np.mean(v)) for k, v in self.stats.items()}
            if self.recent:
                record.update(
                    success_rate=float(np.mean([s for s, _ in self.recent])),
                    collision_rate=float(np.mean([c for _, c in self.recent])),
                )
            self.log.log(TAG, env_steps, **record)
            self.bar.set_postfix(
                success=f"{record.get('success_rate', float('nan')):.2f}",
                episodes=self.episodes,
                updates=self.updates,
            )
            self.stats = {}
        if env_steps // o.checkpoint_every != (env_steps - n) // o.checkpoint_every:
            nets = self.nets
            save_atomic(
                {
                    "critic": nets.critic.state_dict(),
                    "critic_target": nets.critic_target.state_dict(),
                    "classifier": nets.classifier.state_dict(),
                    "learner": self.learner.state_dict(),
                    "replay": self.replay.state_dict(),
                    "rng": self.rng.bit_generator.state,
                    "env_steps": env_steps,
                    "updates": self.updates,
                    "episodes": self.episodes,
                    "credit": self.credit,
                    "torch_rng": rng_state(),
                    "recent": [list(r) for r in self.recent],
                    "stats": self.stats,
                },
                self.ckpt_path,
                site="online",
            )
            self.checkpointed = True

    def close(self) -> None:
        self.bar.close()
        self.log.close()

    def save(self) -> Networks:
        """Marks the critic and the classifier trained in ``models.pt``."""
        self.trained.update(critic=True, classifier=True)
        save_networks(self.nets, self.run_dir / "models.pt", self.trained)
        return self.nets


class Acting:
    """One vector env acted by the exploring hierarchy, its steps kept per env until their
    episode ends (the local loop and each actor of ``hcg.distributed.online``). ``overlap``:
    steps go out over a stream (``GroupSteps``) so that ``step``'s ``meanwhile`` runs while
    the server simulates."""

    def __init__(self, env, agent: Agent, gamma: float, overlap: bool = False):
        self.env, self.agent, self.gamma = env, agent, gamma
        self.pending: list[list[dict]] = [[] for _ in range(env.num_envs)]
        self.obs, self.info = env.reset()
        agent.reset(np.ones(env.num_envs, bool))
        self.stepper = GroupSteps(env, 1) if overlap else None

    def step(self, meanwhile: Callable[[], None] | None = None):
        """One step of every env: (env steps acted, finished episodes as (rows, success,
        collision)). ``meanwhile`` runs after the actions went out and before their
        outcomes come back (with ``overlap``, while the server simulates)."""
        env, agent, obs = self.env, self.agent, self.obs
        actions, grasp = agent.act(obs, self.info, env)
        z = agent.z.cpu().numpy().copy()
        switched = agent.switched.copy()
        if self.stepper is None:
            if meanwhile is not None:
                meanwhile()
            next_obs, reward, term, trunc, next_info = env.step(actions, grasp=grasp)
        else:
            self.stepper.send(self.stepper.ids[0], actions, grasp)
            if meanwhile is not None:
                meanwhile()
            next_obs, reward, term, trunc, next_info = self.stepper.recv()
        done = term | trunc
        acted = ~next_info["was_reset"]
        finished = []
        for i in np.flatnonzero(acted):
            self.pending[i].append(
                {
                    "points": obs["points"][i],
                    "joints": obs["joints"][i],
                    "remaining": int(obs["remaining"][i, 0]),
                    "z": z[i],
                    "reward": float(reward[i]),
                    "done": float(done[i]),
                    "next_points": next_obs["points"][i],
                    "next_joints": next_obs["joints"][i],
                    "next_remaining": int(next_obs["remaining"][i, 0]),
                    "switched": bool(switched[i]),
                }
            )
            if done[i]:
                success = bool(next_info["success"][i])
                rows = finish_episode(self.pending[i], success, self.gamma)
                finished.append((rows, success, bool(next_info["collision"][i])))
                self.pending[i] = []
        agent.reset(next_info["was_reset"])
        self.obs, self.info = next_obs, next_info
        return int(acted.sum()), finished

    def close(self) -> None:
        if self.stepper is not None:
            self.stepper.close()


def replay_groups(nets: Networks, points: np.ndarray, device: torch.device) -> np.ndarray:
    """Packed groups (N, G) of clouds (N, P, 4 or 3) as an update samples them: from the
    float16 clouds the replay gives back."""
    xyz = torch.as_tensor(stored_cloud(points[..., :3]), device=device)
    with torch.no_grad():
        return pack_groups(nets.critic.encoder.groups(xyz)).cpu().numpy()


def exploring_agent(nets, config: TrainConfig, num_envs: int, device, seed: int) -> Agent:
    return Agent(
        nets, "hcg", config, num_envs, device, seed=seed, explore=True, switch_prob=SWITCH_PROB
    )


def _train_online(address, run_dir, config: TrainConfig, device, progress, expert_data) -> Networks:
    learning = OnlineLearning(run_dir, config, device, progress, expert_data)
    if learning.complete:
        return learning.nets
    o = config.online
    env = acting = None

    def start_actors() -> Acting:
        """Fresh actors as a resume from the last checkpoint starts them: scenes continue
        where it stopped (a resumed run meets new ones), the agent seeded by the episodes."""
        nonlocal env
        seed = config.seed + 1 + learning.env_steps
        env = hcg.make_vec(address, o.envs, seed=seed, **config.scene_options(grouping=True))
        agent = exploring_agent(
            learning.nets, config, env.num_envs, device, config.seed + learning.episodes
        )
        return Acting(env, agent, o.gamma, overlap=o.overlap)

    def restart_if_checkpointed() -> bool:
        """With ``online.exact_resume``, after a checkpoint the actors start again as a resume
        from it would (their episodes in flight dropped): the run goes on as a killed and
        resumed one does, so the two end alike."""
        nonlocal acting
        wrote, learning.checkpointed = learning.checkpointed, False
        if not (wrote and o.exact_resume) or learning.finished:
            return False
        acting.close()
        env.close()
        acting = start_actors()
        return True

    try:
        acting = start_actors()
        if not o.overlap:
            while not learning.finished:
                n, finished = acting.step()
                for rows, success, collision in finished:
                    learning.add_episode(rows, success, collision)
                learning.advance(n)
                restart_if_checkpointed()
        else:
            # The updates a step earned run during the next step's simulation.
            earned = 0
            while learning.env_steps + earned < o.env_steps:
                n, finished = acting.step(partial(learning.advance, earned) if earned else None)
                if restart_if_checkpointed():
                    earned = 0  # the step in flight is dropped with its actors
                    continue
                for rows, success, collision in finished:
                    learning.add_episode(rows, success, collision)
                earned = n
            learning.advance(earned)
    finally:
        learning.close()
        if acting is not None:
            acting.close()
        if env is not None:
            env.close()
    return learning.save()


def finish_episode(steps: list[dict], success: bool, gamma: float) -> dict[str, np.ndarray]:
    """One finished episode's rows for the replay buffer, with returns and option labels."""
    rows = episode_rows(steps, success, gamma)
    switched = rows["switched"]
    # G(s) learns from the steps the single-object policy took over (from the switch on).
    rows["option_mask"] = switched.copy()
    return rows
