"""A policy written outside the ``hcg`` package, scored on the protocol with

    python -m hcg eval-policy ADDRESS --policy examples/descend_policy.py:make --out scored

A scripted baseline: each step it moves the hand a bounded step toward a point 10 cm above the
target points' centroid along the hand's approach axis (the observed cloud is in the hand
frame ``ee``, mask 0 the target), and leaves the grasp to the env's automatic trigger. It reads
only the observation, so it is not privileged."""

import numpy as np


class Descend:
    name = "descend"

    def __init__(self, num_envs: int, step_m: float):
        self.num_envs, self.step_m = num_envs, step_m

    def act(self, obs: dict) -> np.ndarray:
        points = obs["points"]
        actions = np.zeros((self.num_envs, 6), np.float32)
        for i in range(self.num_envs):
            target = points[i][points[i][:, 3] < 0.5, :3]
            if len(target):
                goal = target.mean(axis=0) - np.array([0.0, 0.0, 0.1])
                actions[i, :3] = np.clip(goal, -self.step_m, self.step_m)
        return actions


def make(num_envs, observation_space, action_space, step_m: float = 0.05) -> Descend:
    return Descend(num_envs, min(step_m, float(action_space.high[0])))
