"""The env's id in gymnasium's registry, registered when ``hcg`` is imported:

    import gymnasium as gym, hcg
    env = gym.make("hcg/PandaClutter-v0", address="127.0.0.1:50051", max_obstacles=5)
    envs = gym.make_vec("hcg/PandaClutter-v0", num_envs=8, address=..., vectorization_mode=...)

``vectorization_mode`` ``"vector_entry_point"`` (the default) is ``HcgVectorEnv``: one pool, one
call per step for all envs; ``"sync"``/``"async"`` are gymnasium's vector envs over ``HcgEnv``
(a pool of one each). Keyword arguments are the pool options of ``hcg.make_vec``. The module
form ``gym.make("hcg:hcg/PandaClutter-v0")`` imports ``hcg`` itself.
"""

from __future__ import annotations

import gymnasium as gym

ENV_ID = "hcg/PandaClutter-v0"


def register_envs() -> None:
    if ENV_ID in gym.registry:
        return
    gym.register(
        id=ENV_ID,
        entry_point="hcg.envs.single:HcgEnv",
        vector_entry_point="hcg.envs.vector:HcgVectorEnv",
        # The env ends its episodes itself (the pool's horizon, a truncation).
        max_episode_steps=None,
        nondeterministic=False,
    )
