"""Stepping a vector env's envs in fixed groups over one step stream, so that the server steps
one group while the caller computes the next group's actions: the overlap of the learner and
the simulator for loops whose results are reported (evaluation), where which envs share a
batch must be a function of the settings and not of timing. (For collection and training,
where only the data's distribution matters, ``HcgVectorEnv.send``/``recv`` hand back whichever
envs finish first.)

The groups are ``np.array_split(range(num_envs), groups)``: consecutive ids, sizes differing by
at most one. Replies come back in the order the groups were sent."""

from __future__ import annotations

from collections import deque

import numpy as np

from hcg.client.errors import HcgError
from hcg.envs.info import ends, vector_info

CAPABILITY = "step_env_subset"


class GroupSteps:
    """``send(ids, actions, grasp)`` queues a step of envs ``ids`` (one of ``self.ids``) and
    returns at once; ``recv()`` waits for the oldest one's reply: (obs, reward, terminated,
    truncated, info) over those envs, in the order of ``next_ids``."""

    def __init__(self, env, groups: int):
        if not 1 <= groups <= env.num_envs:
            raise ValueError(f"groups must be 1..{env.num_envs} (the envs), got {groups}")
        env.client.require(CAPABILITY)
        self.env = env
        split = np.array_split(np.arange(env.num_envs), groups)
        self.ids = [np.asarray(a, np.int64) for a in split]
        self._sent: deque[np.ndarray] = deque()
        self._stream = env.client.stream()

    @property
    def in_flight(self) -> int:
        return len(self._sent)

    @property
    def next_ids(self) -> np.ndarray:
        """The envs the next ``recv`` returns."""
        return self._sent[0]

    def send(self, ids: np.ndarray, actions: np.ndarray, grasp: np.ndarray | None = None) -> None:
        actions = np.asarray(actions, np.float32)
        if actions.shape != (len(ids), 6):
            raise ValueError(f"actions must have shape ({len(ids)}, 6), got {actions.shape}")
        self._stream.send(self.env.pool_id, actions, grasp, env_ids=[int(i) for i in ids])
        self._sent.append(np.asarray(ids, np.int64))

    def recv(self):
        ids = self._sent.popleft()
        batch = self._stream.recv()
        got = np.asarray(batch.env_ids, np.int64)
        if not np.array_equal(got, ids):
            raise RuntimeError(f"the server stepped envs {got.tolist()}, asked {ids.tolist()}")
        terminated, truncated = ends(batch)
        obs = self.env.observation(batch)
        return obs, batch.info["reward"], terminated, truncated, vector_info(batch)

    def close(self) -> None:
        """Waits for what is still in flight (the pool stays usable), then ends the stream."""
        try:
            while self._sent:
                self._sent.popleft()
                self._stream.recv()
        except HcgError:
            pass  # the stream broke: the error that ended the loop says why
        finally:
            self._stream.close()
