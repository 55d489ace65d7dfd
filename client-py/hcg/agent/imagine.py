"""The sampler's latent plans of one scene imagined forward through the policy, without the
simulator: for the latent-plan picture and the measured plan spread. The grasp centre (TCP) the
paths follow is the server's (``Client.hand().tcp_in_hand_m``), passed in."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from hcg.agent.agent import Agent, observation_tensors
from hcg.models.losses import pose6_to_matrix
from hcg.models.observation import Observation


@torch.no_grad()
def imagine_latent_plans(
    agent: Agent,
    obs: dict,
    world_from_ee: np.ndarray,
    env_index: int,
    steps: int = 12,
    *,
    tcp_in_hand_m: Sequence[float],
):
    """For one env: the sampled latent plans, each rolled forward ``steps`` times through the
    policy with the cloud moved by each predicted action (joints held, no new observation),
    as world-frame grasp-centre paths (n, steps + 1, 3) of the TCP ``tcp_in_hand_m`` (hand
    frame, metres: the server's, ``Client.hand()``), predicted goal poses (n, 4, 4), the
    critic's min-Q (n,) and the index the critic picks."""
    nets = agent.nets
    rows = np.array([env_index])
    _, zs, q, pick = agent.choose_latents(obs, rows)
    n = zs.shape[1]
    points, joints, remaining = observation_tensors(obs, agent.device, rows)
    points, joints = points.expand(n, -1, -1).clone(), joints.expand(n, -1)
    remaining = remaining.expand(n).clone()
    z = zs[0]
    # torch.tensor copies (the pose may be a read-only view of a response buffer).
    world_from_ee0 = torch.tensor(world_from_ee, dtype=torch.float32, device=agent.device)
    pose = world_from_ee0.expand(n, 4, 4).clone()
    tcp = torch.tensor((*tcp_in_hand_m, 1.0), dtype=torch.float32, device=agent.device)
    paths = [(pose @ tcp)[:, :3]]
    goals = None
    for _ in range(steps):
        motion = torch.linalg.solve(world_from_ee0, pose)  # latent_from_ee: the plan's start
        action, goal = nets.policy(Observation(points, joints, remaining), z, motion)[:2]
        if goals is None:
            goals = pose @ pose6_to_matrix(goal)
        step = pose6_to_matrix(action)  # ee_from_next
        pose = pose @ step
        paths.append((pose @ tcp)[:, :3])
        # The cloud in the next ee frame: next_from_ee applied to each point.
        inv = torch.linalg.inv(step)
        xyz = points[..., :3] @ inv[:, :3, :3].transpose(1, 2) + inv[:, None, :3, 3]
        points = torch.cat([xyz, points[..., 3:]], dim=-1)
        remaining = (remaining - 1).clamp_min(0)
    return (
        torch.stack(paths, dim=1).cpu().numpy(),
        goals.cpu().numpy(),
        q[0].cpu().numpy(),
        int(pick[0]),
    )
