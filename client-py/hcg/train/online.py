"""Online training of the critic Q(s, z) and the option classifier G(s) against live actors.

The plan sampler and both policies stay frozen (from ``train offline``). Parallel actors (one
vector env on the server) act with the full hierarchy, exploring: the critic picks among
``num_latents`` sampled plans every ``replan_every`` steps, a random one with probability
``random_latent_prob``, and with probability ``SWITCH_PROB`` an episode switches to the
single-object policy at a random point of its option window (so G learns what switching there
leads to). Finished episodes go
into the replay buffer; updates regress the twin critic on the mixed target
0.5 (r + gamma max_z' Q_target(s', z')) + 0.5 gamma^(T-t) r_T, over steps the plan policy acted,
and G on the episode's success, over steps at or after the switch. A checkpoint (critic, target,
classifier, optimisers, replay, counters) is written every ``checkpoint_every`` env steps.
"""

from __future__ import annotations

import sys
from collections import deque
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

import hcg
from hcg.models import critic_target, option_loss
from hcg.train.agent import Agent
from hcg.train.config import TrainConfig
from hcg.train.dagger import torch_threads
from hcg.train.networks import (
    Networks,
    load_checkpoint,
    load_networks,
    save_atomic,
    save_networks,
)
from hcg.train.progress import progress_bar
from hcg.train.replay import Replay, episode_targets
from hcg.train.runlog import RunLog

SWITCH_PROB = 0.3
TAG = "online"


def env_options(config: TrainConfig) -> dict:
    c = config.collect
    return {
        "object_set": c.object_set,
        "split": c.split,
        "min_obstacles": c.obstacles[0],
        "max_obstacles": c.obstacles[1],
        "num_points": c.num_points,
        "max_target_points": c.max_target_points,
        "grasp_trigger_points": c.grasp_trigger_points,
    }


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

    def update(self, replay: Replay, rng: np.random.Generator) -> dict[str, float]:
        nets, o = self.nets, self.config.online
        out: dict[str, float] = {}
        b = replay.sample(o.batch_size, rng, self.device, where=None)
        keep = ~b["switched"]
        if keep.any():
            with torch.no_grad():
                zs = nets.sampler.sample(
                    b["next_points"], b["next_joints"], b["next_remaining"], o.num_latents
                )
                q1, q2 = nets.critic_target(
                    b["next_points"], b["next_joints"], b["next_remaining"], zs
                )
                next_max = torch.minimum(q1, q2).amax(dim=1)
                y = critic_target(b["reward"], b["done"], next_max, b["mc_return"], o.gamma)
            q1, q2 = nets.critic(b["points"], b["joints"], b["remaining"], b["z"])
            loss = (F.mse_loss(q1[keep], y[keep]) + F.mse_loss(q2[keep], y[keep])) / 2
            self.critic_opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(nets.critic.parameters(), 10.0)
            self.critic_opt.step()
            with torch.no_grad():
                for p, t in zip(
                    nets.critic.parameters(), nets.critic_target.parameters(), strict=True
                ):
                    t.lerp_(p, o.tau)
            out.update(
                critic_loss=loss.item(),
                q_mean=q1[keep].mean().item(),
                target_mean=y[keep].mean().item(),
            )
        g = replay.sample(o.batch_size, rng, self.device, where="option_mask")
        if g is not None:
            logits = nets.classifier(g["points"], g["joints"], g["remaining"])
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
    address: str, run_dir: str | Path, config: TrainConfig, device: torch.device, progress=True
) -> Networks:
    """Trains the critic and the classifier until ``online.env_steps``; resumes from the last
    checkpoint. Needs ``models.pt`` from ``train offline``."""
    with torch_threads(config.online.threads):
        return _train_online(address, run_dir, config, device, progress)


def _train_online(address, run_dir, config: TrainConfig, device, progress) -> Networks:
    run_dir = Path(run_dir)
    models_path = run_dir / "models.pt"
    if not models_path.exists():
        raise ValueError(f"{models_path} not found: run `train offline` first")
    model_config = config.model_config()
    nets, trained = load_networks(model_config, models_path, device)
    if trained.get("critic") and trained.get("classifier"):
        return nets
    o = config.online
    learner = Learner(nets, config, device)
    replay = Replay(o.replay_size, config.collect.num_points, model_config.z_dim)
    rng = np.random.default_rng(config.seed + 11)
    ckpt_path = run_dir / "checkpoints" / "online.pt"
    env_steps, updates, episodes, credit = 0, 0, 0, 0.0
    if ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        nets.critic.load_state_dict(ckpt["critic"])
        nets.critic_target.load_state_dict(ckpt["critic_target"])
        nets.classifier.load_state_dict(ckpt["classifier"])
        learner.load_state_dict(ckpt["learner"])
        replay.load_state_dict(ckpt["replay"])
        rng.bit_generator.state = ckpt["rng"]
        env_steps, updates, episodes = ckpt["env_steps"], ckpt["updates"], ckpt["episodes"]
        print(
            f"{TAG}: resuming at env step {env_steps} of {o.env_steps}", file=sys.stderr, flush=True
        )
    log = RunLog(run_dir)
    log.truncate(TAG, env_steps)
    # Scenes continue where the last checkpoint stopped, so a resumed run meets new ones.
    env = hcg.make_vec(address, o.envs, seed=config.seed + 1 + env_steps, **env_options(config))
    agent = Agent(
        nets,
        "hcg",
        config,
        env.num_envs,
        device,
        seed=config.seed + episodes,
        explore=True,
        switch_prob=SWITCH_PROB,
    )
    recent = deque(maxlen=50)
    pending: list[list[dict]] = [[] for _ in range(env.num_envs)]
    bar = progress_bar(progress, total=o.env_steps, initial=env_steps, desc=TAG, unit="step")
    stats: dict[str, list[float]] = {}
    try:
        obs, info = env.reset()
        agent.begin(np.ones(env.num_envs, bool))
        while env_steps < o.env_steps:
            actions, grasp = agent.act(obs, info, env)
            z = agent.z.cpu().numpy().copy()
            switched = agent.switched.copy()
            next_obs, reward, term, trunc, next_info = env.step(actions, grasp=grasp)
            done = term | trunc
            acted = ~next_info["was_reset"]
            for i in np.flatnonzero(acted):
                pending[i].append(
                    {
                        "points": obs["points"][i],
                        "joints": obs["joints"][i],
                        "remaining": int(obs["remaining"][i]),
                        "z": z[i],
                        "reward": float(reward[i]),
                        "done": float(done[i]),
                        "next_points": next_obs["points"][i],
                        "next_joints": next_obs["joints"][i],
                        "next_remaining": int(next_obs["remaining"][i]),
                        "switched": bool(switched[i]),
                    }
                )
                if done[i]:
                    success = bool(next_info["success"][i])
                    replay.add_episode(finish_episode(pending[i], success, o.gamma))
                    pending[i] = []
                    recent.append((success, bool(next_info["collision"][i])))
                    episodes += 1
            n = int(acted.sum())
            env_steps += n
            bar.update(n)
            agent.begin(next_info["was_reset"])
            obs, info = next_obs, next_info
            credit += n * o.updates_per_step
            while credit >= 1.0:
                credit -= 1.0
                if replay.size < o.warmup_steps:
                    continue
                for k, v in learner.update(replay, rng).items():
                    stats.setdefault(k, []).append(v)
                updates += 1
            boundary = env_steps // o.log_every != (env_steps - n) // o.log_every
            if (boundary or env_steps >= o.env_steps) and (stats or recent):
                # Rates only once an episode has ended: long first episodes leave none yet.
                record = {k: float(np.mean(v)) for k, v in stats.items()}
                if recent:
                    record.update(
                        success_rate=float(np.mean([s for s, _ in recent])),
                        collision_rate=float(np.mean([c for _, c in recent])),
                    )
                log.log(TAG, env_steps, **record)
                bar.set_postfix(
                    success=f"{record.get('success_rate', float('nan')):.2f}",
                    episodes=episodes,
                    updates=updates,
                )
                stats = {}
            if env_steps // o.checkpoint_every != (env_steps - n) // o.checkpoint_every:
                save_atomic(
                    {
                        "critic": nets.critic.state_dict(),
                        "critic_target": nets.critic_target.state_dict(),
                        "classifier": nets.classifier.state_dict(),
                        "learner": learner.state_dict(),
                        "replay": replay.state_dict(),
                        "rng": rng.bit_generator.state,
                        "env_steps": env_steps,
                        "updates": updates,
                        "episodes": episodes,
                    },
                    ckpt_path,
                )
    finally:
        bar.close()
        log.close()
        env.close()
    trained.update(critic=True, classifier=True)
    save_networks(nets, models_path, trained)
    return nets


def finish_episode(steps: list[dict], success: bool, gamma: float) -> dict[str, np.ndarray]:
    """One finished episode's rows for the replay buffer, with returns and option labels."""
    rows = {k: np.stack([np.asarray(s[k]) for s in steps]) for k in steps[0]}
    rows.update(episode_targets(rows["reward"], success, gamma))
    switched = rows["switched"]
    # G(s) learns from the steps the single-object policy took over (from the switch on).
    rows["option_mask"] = switched.copy()
    return rows
