"""The HCG agent: acts a batch of envs in any mode of the table ``hcg.agent.modes.MODES``
(what each evaluation row and DAgger wave runs); the table says where each mode's latent comes
from, when it replans, whether the option may switch and which network acts, and this class
reads it. In the full hierarchy (``hcg``) every ``replan_every`` steps the plan sampler proposes
``num_latents`` latent plans, the critic picks the one with the highest min(Q1, Q2) (with
``random_latent_prob`` a random one while exploring), the plan-conditioned policy follows it;
when the option classifier's G(s) passes ``option_threshold`` the single-object policy takes
over for the rest of the episode (``hcg_paper_rule``: the original's test rule, by the env's
steps left, ``hcg.agent.modes``). ``open_loop_expert`` plans once from the first step's state,
then its poses are tracked (each step aims at the next plan pose from where the hand is) and it
grasps at the end. ``untrained`` is ``hcg`` on freshly initialised networks (same seed).

Every learned mode decides the grasp itself (its grasp logit past ``grasp_threshold``, the rule
its expert's labels teach, or its predicted grasp pose within ``grasp_goal_m`` of the hand;
within ``goal_reach_m`` of that pose it moves straight onto it; both off by default); the env's
automatic trigger stays on for every row alike.

The agent is a policy of ``hcg.eval.policy.Policy``: ``act(obs, info, env, active)`` for a
batch, ``reset(mask)`` when episodes start. Network time (forward passes only, not env or
planner calls) accumulates in ``network_s``.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from hcg.agent.modes import mode
from hcg.config import TrainConfig
from hcg.models.losses import pose6_to_matrix
from hcg.models.networks import Networks
from hcg.models.observation import Observation
from hcg.models.plan_encoder import resample_plan
from hcg.models.pointnet2 import unpack_groups
from hcg.models.policies import PolicyOutput
from hcg.poses import delta_between


def observation_tensors(obs: dict, device: torch.device, rows=None) -> tuple[torch.Tensor, ...]:
    sel = slice(None) if rows is None else rows
    points = torch.as_tensor(np.asarray(obs["points"][sel]), dtype=torch.float32, device=device)
    joints = torch.as_tensor(np.asarray(obs["joints"][sel]), dtype=torch.float32, device=device)
    return points, joints, torch.as_tensor(remaining_steps(obs, sel), device=device)


def remaining_steps(obs: dict, rows) -> np.ndarray:
    """The env's steps left in each episode of ``rows`` (``obs["remaining"]``), as int64 (B,):
    the env's (B, 1), or a (B,) as datasets and replays from before 0.4.0 hold it."""
    return np.asarray(obs["remaining"]).reshape(-1)[rows].astype(np.int64)


def observe(nets: Networks, obs: dict, device: torch.device, rows=None) -> Observation:
    """The observation of ``rows`` as the networks read it, with the PointNet++ groups every
    state encoder of the preset samples alike: the server's (``obs["groups"]``, a pool asked
    for the encoder's grouping) when it sent them, else sampled here once for all networks."""
    seen = Observation(*observation_tensors(obs, device, rows))
    encoder = nets.policy.encoder
    packed = obs.get("groups")
    if packed is not None:
        sel = slice(None) if rows is None else rows
        packed = torch.as_tensor(np.asarray(packed[sel]), device=device)
        groups = server_groups(encoder.config.encoder, packed, seen.points.shape[1])
        if groups is not None:
            return seen.with_groups(groups)
    return seen.with_groups(encoder.groups(seen.points))


def server_groups(config, packed: torch.Tensor, num_points: int):
    """The server's packed groups as the encoder's, or None when they were sampled for
    other levels than ``config``'s (a pool asked for another grouping)."""
    try:
        return unpack_groups(config, packed, num_points)
    except ValueError:
        return None


class Agent:
    def __init__(
        self,
        nets: Networks | None,
        name: str,
        config: TrainConfig,
        num_envs: int,
        device: torch.device,
        seed: int = 0,
        explore: bool = False,
        switch_prob: float = 0.0,
    ):
        spec = mode(name)  # raises for unknown modes
        if nets is None and spec.networks != "none":
            raise ValueError(f"mode {name!r} needs networks")
        for key in ("latent_scale", "grasp_goal_m", "goal_reach_m"):
            value = getattr(config.online, key)
            if not (isinstance(value, int | float) and 0.0 <= value < float("inf")):
                raise ValueError(f"online.{key} must be a finite number >= 0, got {value!r}")
        self.nets, self.mode, self.spec, self.device = nets, name, spec, device
        self.online = config.online
        self.plan_steps = config.offline.plan_steps
        self.explore = explore
        self.switch_prob = switch_prob  # online: chance an episode tries the option at random
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.num_envs = num_envs
        z_dim = nets.config.z_dim if nets is not None else 1
        self.z = torch.zeros(num_envs, z_dim, device=device)
        # The hand's pose in the hand frame of the step each env's latent was chosen at: its
        # commanded actions since then composed (what ``policy_odometry`` reads).
        self.latent_from_ee = np.tile(np.eye(4, dtype=np.float32), (num_envs, 1, 1))
        self.t = np.zeros(num_envs, np.int64)  # steps acted in the current episode
        self.remaining = np.zeros(num_envs, np.int64)  # the env's steps left, this step's obs
        self.switched = np.zeros(num_envs, bool)
        # Online exploration: an episode may switch at a random point of the option window,
        # when the plan steps to go first fall to switch_at (-1: only G decides).
        self.switch_at = np.full(num_envs, -1.0)
        self.plans: list[dict | None] = [None] * num_envs
        # Keywords of the open-loop expert's Plan calls (``time_budget_s``,
        # ``planning_iterations``); none: the server's default, load-independent budget.
        self.plan_budget: dict = {}
        self.network_s = 0.0
        self.network_calls = 0

    @property
    def privileged(self) -> bool:
        """Whether this mode reads the simulator's true state (the server expert's plans)."""
        return self.spec.plans

    def reset(self, mask: np.ndarray) -> None:
        """Envs in ``mask`` start a new episode with their next observation."""
        mask = np.asarray(mask, bool)
        self.t[mask] = 0
        self.switched[mask] = False
        self.z[torch.as_tensor(mask.copy(), device=self.device)] = 0.0
        self.latent_from_ee[mask] = np.eye(4, dtype=np.float32)
        for i in np.flatnonzero(mask):
            self.plans[i] = None
            window = self.online.option_window
            self.switch_at[i] = (
                self.rng.uniform(0.5, window + 0.5) if self.rng.random() < self.switch_prob else -1
            )

    @torch.inference_mode()
    def act(self, obs: dict, info: dict, env, active: np.ndarray | None = None, plans=None):
        """Actions (B, 6) float32 and grasp requests (B,) bool for the envs' current
        observations; envs outside ``active`` get zeros. ``plans`` (env index -> the expert's
        plan from this state), when the caller has them, spare the ``expert_plan`` mode its
        own planner call."""
        b = self.num_envs
        active = np.ones(b, bool) if active is None else np.asarray(active, bool)
        actions = np.zeros((b, 6), np.float32)
        grasp = np.zeros(b, bool)
        rows = np.flatnonzero(active)
        if len(rows) == 0:
            return actions, grasp
        if "remaining" in obs:  # the expert's rows act without the observation
            self.remaining[rows] = remaining_steps(obs, rows)
        if self.spec.actor == "expert":
            self._open_loop(rows, info, env, actions, grasp)
        else:
            started = time.perf_counter()
            seen = observe(self.nets, obs, self.device, rows)  # one sampling for every network
            self.network_s += time.perf_counter() - started
            self._replan(rows, seen, obs, info, env, plans)
            started = time.perf_counter()
            actions[rows], grasp[rows] = self._policy_actions(rows, seen)
            self.network_s += time.perf_counter() - started
            self.network_calls += 1
            moves = pose6_to_matrix(torch.as_tensor(actions[rows], dtype=torch.float64))
            self.latent_from_ee[rows] = (self.latent_from_ee[rows] @ moves.numpy()).astype(
                np.float32
            )
        self.t[rows] += 1
        return actions, grasp

    def wants_plans(self, active: np.ndarray | None = None, obs: dict | None = None) -> bool:
        """Will ``act`` on ``active`` read the expert's plans (a latent from the expert's plan
        is due now)? Otherwise a caller that plans anyway (DAgger's labels) can let the
        server plan while the agent acts. ``obs``: the observation ``act`` will see (a mode
        that replans by the env's steps left reads them there)."""
        if self.spec.latent not in ("expert", "oracle"):
            return False
        rows = np.flatnonzero(np.ones(self.num_envs, bool) if active is None else active)
        left = None if obs is None else remaining_steps(obs, rows)
        return len(self._needs_plan(rows, left)) > 0

    # -- latent plans --------------------------------------------------------------------------

    def _needs_plan(self, rows: np.ndarray, remaining: np.ndarray | None = None) -> np.ndarray:
        """The envs of ``rows`` whose latent is due; ``remaining``: their steps left (default
        those of the observation ``act`` last read)."""
        every = self.online.replan_every
        left = self.remaining[rows] if remaining is None else remaining
        due = np.array(
            [
                self.spec.replans_at(int(t), every, int(r))
                for t, r in zip(self.t[rows], left, strict=True)
            ],
            bool,
        )
        return rows[due & ~self.switched[rows]]

    def _replan(self, rows, seen: Observation, obs, info, env, plans=None) -> None:
        need = self._needs_plan(rows)
        if len(need) == 0:
            return
        seen = seen[torch.as_tensor(np.isin(rows, need), device=self.device)]
        latent = self.spec.latent
        if latent in ("expert", "oracle"):
            self._expert_latents(need, seen, obs, info, env, plans)
            return
        started = time.perf_counter()
        if latent == "sampled":
            z = self.draw_latents(obs, need, seen)
        elif latent == "prior_mean":
            z = self.prior_mean_latents(obs, need, seen)
        else:
            z = self.choose_latents(obs, need, seen)[0]
        self.z[torch.as_tensor(need, device=self.device)] = z
        self.latent_from_ee[need] = np.eye(4, dtype=np.float32)
        self.network_s += time.perf_counter() - started

    @property
    def latent_scale(self) -> float:
        """The scale of the prior draws this agent picks among. Exploring (the online phase)
        draws from the sampler's whole prior, so the critic learns about everything it
        proposes; acting greedily draws nearer its mean (``online.latent_scale``)."""
        return 1.0 if self.explore else float(self.online.latent_scale)

    def _seen(self, obs: dict, rows: np.ndarray, seen: Observation | None) -> Observation:
        return observe(self.nets, obs, self.device, rows) if seen is None else seen

    def choose_latents(self, obs: dict, rows: np.ndarray, seen: Observation | None = None):
        """Samples latent plans for ``rows`` and picks one each by the critic:
        (chosen z (R, z_dim), all z (R, n, z_dim), min-Q (R, n), chosen index (R,)).
        ``seen``: the rows' observation with its groups, when the caller has it."""
        nets = self.nets
        seen = self._seen(obs, rows, seen)
        state = nets.sampler.encode_state(seen)
        zs = nets.sampler.sample_from_state(
            state, self.online.num_latents, self.generator, self.latent_scale
        )
        q1, q2 = nets.critic(seen, zs)
        q = torch.minimum(q1, q2)
        pick = q.argmax(dim=1)
        if self.explore:
            rand = torch.as_tensor(self.rng.random(len(rows)) < self.online.random_latent_prob)
            other = torch.as_tensor(self.rng.integers(0, zs.shape[1], len(rows)))
            pick = torch.where(rand.to(self.device), other.to(self.device), pick)
        chosen = zs[torch.arange(len(rows), device=self.device), pick]
        return chosen, zs, q, pick

    def draw_latents(self, obs: dict, rows: np.ndarray, seen=None) -> torch.Tensor:
        """One latent plan per row drawn from the sampler at ``latent_scale``: (R, z_dim)."""
        seen = self._seen(obs, rows, seen)
        state = self.nets.sampler.encode_state(seen)
        z = self.nets.sampler.sample_from_state(state, 1, self.generator, self.latent_scale)
        return z[:, 0]

    def prior_mean_latents(self, obs: dict, rows: np.ndarray, seen=None) -> torch.Tensor:
        """The sampler's plan at its prior's mean m(s) for each row: (R, z_dim)."""
        seen = self._seen(obs, rows, seen)
        state = self.nets.sampler.encode_state(seen)
        return self.nets.sampler.decode_prior_mean(state)

    def oracle_latents(
        self, obs: dict, rows: np.ndarray, z_expert: torch.Tensor, seen=None
    ) -> torch.Tensor:
        """Of ``online.num_latents`` draws of the sampler at its prior's own spread (scale 1),
        the one nearest the expert's embedding ``z_expert`` (R, z_dim), per row."""
        seen = self._seen(obs, rows, seen)
        state = self.nets.sampler.encode_state(seen)
        zs = self.nets.sampler.sample_from_state(state, self.online.num_latents, self.generator)
        nearest = (zs - z_expert[:, None]).norm(dim=-1).argmin(dim=1)
        return zs[torch.arange(len(rows), device=self.device), nearest]

    def _expert_latents(self, need, seen: Observation, obs, info, env, known=None) -> None:
        if known is not None and all(int(i) in known for i in need):
            plans = [known[int(i)] for i in need]
        else:
            plans = env.expert_plan(env_ids=[int(i) for i in need])
        found = [(i, p) for i, p in zip(need, plans, strict=True) if p["found"]]
        if not found:
            return
        frames, lengths = [], []
        for i, p in found:
            ee_from_world = np.linalg.inv(info["world_from_ee"][i])
            ee_from_plan = (ee_from_world @ p["world_from_hand"]).astype(np.float32)
            frame, length = resample_plan(ee_from_plan, len(ee_from_plan), self.plan_steps)
            frames.append(frame)
            lengths.append(length)
        started = time.perf_counter()
        idx = np.array([i for i, _ in found])
        points = torch.as_tensor(np.asarray(obs["points"][idx]), device=self.device)
        z = self.nets.plan_encoder(
            points,
            torch.as_tensor(np.stack(frames), device=self.device),
            torch.as_tensor(lengths, device=self.device),
        )
        if self.spec.latent == "oracle":  # rows without an expert plan keep their latent
            z = self.oracle_latents(obs, idx, z, seen[torch.as_tensor(np.isin(need, idx))])
        self.z[torch.as_tensor(idx, device=self.device)] = z
        self.latent_from_ee[idx] = np.eye(4, dtype=np.float32)
        self.network_s += time.perf_counter() - started

    # -- actions -------------------------------------------------------------------------------

    def _policy_actions(self, rows, seen: Observation) -> tuple[np.ndarray, np.ndarray]:
        nets = self.nets
        actor = self.spec.actor
        if actor == "bc_policy":
            out = nets.bc_policy(seen, nets.zero_z(len(rows), self.device))
            return self._decide(out)
        if actor == "single":  # samples its own groups, of the target's points
            return self._decide(nets.single(seen))
        z = self.z[torch.as_tensor(rows, device=self.device)]
        if self.spec.latent == "zero":
            z = torch.zeros_like(z)
        motion = torch.as_tensor(self.latent_from_ee[rows], device=self.device)
        out = nets.policy(seen, z, motion)
        if self.spec.option:
            self._update_switch(rows, seen, out.steps_to_go)
            sw = torch.as_tensor(self.switched[rows], device=self.device)
            if sw.any():
                single = nets.single(seen[sw])  # its own groups: of the target's points
                out = out._replace(**{k: getattr(out, k).clone() for k in out._fields})
                for k in out._fields:
                    getattr(out, k)[sw] = getattr(single, k)
        return self._decide(out)

    def _decide(self, out: PolicyOutput) -> tuple[np.ndarray, np.ndarray]:
        """The policy's action, or (within ``goal_reach_m`` of its predicted grasp pose) the
        move onto that pose; and its grasp request: its grasp logit past ``grasp_threshold``,
        or its predicted grasp pose within ``grasp_goal_m`` of the hand."""
        o, reach = self.online, out.goal[:, :3].norm(dim=1)
        action = out.action
        if o.goal_reach_m > 0:
            action = torch.where((reach <= o.goal_reach_m)[:, None], out.goal, action)
        grasp = torch.sigmoid(out.grasp_logit) > o.grasp_threshold
        if o.grasp_goal_m > 0:
            grasp |= reach <= o.grasp_goal_m
        return action.cpu().numpy(), grasp.cpu().numpy()

    def _update_switch(self, rows, seen: Observation, steps_to_go) -> None:
        """The option may fire only inside its window: the last ``option_window`` plan steps
        (the policy's predicted steps to go), or, in a mode with ``switch_remaining``, with
        fewer env steps left than that, and is forced with fewer than
        ``force_switch_remaining`` left, whatever G(s) says."""
        to_go = steps_to_go.cpu().numpy()
        spec, left = self.spec, self.remaining[rows]
        if spec.switch_remaining:
            in_window = left < spec.switch_remaining
        else:
            in_window = to_go <= self.online.option_window
        forced = (self.switch_at[rows] >= 0) & (to_go <= self.switch_at[rows])
        forced |= left < spec.force_switch_remaining
        if self.online.option_threshold <= 1.0 and in_window.any():
            g = self.nets.classifier(seen)
            g = torch.sigmoid(g).cpu().numpy()
            forced |= in_window & (g > self.online.option_threshold)
        self.switched[rows] |= forced

    def _open_loop(self, rows, info, env, actions, grasp) -> None:
        first = [int(i) for i in rows if self.plans[i] is None]
        if first:
            for i, p in zip(first, env.expert_plan(env_ids=first, **self.plan_budget), strict=True):
                self.plans[i] = p
        for i in rows:
            p = self.plans[i]
            if not p["found"]:
                continue
            k, t = len(p["world_from_hand"]), self.t[i]
            if t < k:
                actions[i] = delta_between(info["world_from_ee"][i], p["world_from_hand"][t])
            elif t == k:
                grasp[i] = True


def agent_rows(nets: Networks, untrained: Networks, config: TrainConfig, device: torch.device):
    """A ``hcg.eval.policy.PolicyFactory`` for the table's modes: ``(row, num_envs, seed)`` ->
    the row's agent, on the run's networks, the untrained ones or none, as its mode says."""
    pick = {"trained": nets, "untrained": untrained, "none": None}

    def make(row: str, num_envs: int, seed: int) -> Agent:
        return Agent(pick[mode(row).networks], row, config, num_envs, device, seed)

    return make
