"""The env as the field's RL libraries take it, on the real server: Stable-Baselines3's
``check_env`` passes on ``gym.make("hcg/PandaClutter-v0")``, gymnasium's own checker on the
single env and the same checks on the vector env's batched spaces pass on the bounded spaces,
and the Stable-Baselines3 block of docs/envs.md (PPO's ``MultiInputPolicy`` over
``make_vec_env``) runs as it is and learns for 256 steps."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from gymnasium.utils.env_checker import check_observation_space, check_space_limit

import hcg

ROOT = Path(__file__).resolve().parents[1]
OPTIONS = {"num_points": 64, "max_obstacles": 3, "horizon": 16}


def checker_said(caught) -> list[str]:
    """What a checker warned, less the ResourceWarnings the garbage collector may raise inside
    the block for files some earlier test left open."""
    return [str(w.message) for w in caught if not issubclass(w.category, ResourceWarning)]


def docs_block() -> str:
    """The Python block of docs/envs.md's Stable-Baselines3 section."""
    text = (ROOT / "docs" / "envs.md").read_text()
    section = text.split("## Stable-Baselines3", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "docs/envs.md's Stable-Baselines3 section has one Python block"
    return blocks[0]


@pytest.fixture(autouse=True)
def one_torch_thread():
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_sb3_check_env_passes_on_the_registered_env(server):
    from stable_baselines3.common.env_checker import check_env

    env = gym.make(hcg.ENV_ID, address=server.address, **OPTIONS)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env)
        # What SB3 only advises: points is (P, 4), not a flat vector or an image, and the
        # action bounds are the server's metres and radians, not [-1, 1].
        advice = checker_said(caught)
        assert len(advice) == 2, advice
        assert "unconventional shape" in advice[0] and "symmetric and normalized" in advice[1]
    finally:
        env.close()


def test_gymnasium_checkers_pass_on_the_bounded_spaces(server):
    single = gym.make(hcg.ENV_ID, address=server.address, **OPTIONS).unwrapped
    vector = hcg.make_vec(server.address, 3, seed=0, **OPTIONS)
    try:
        joints = single.observation_space["joints"]
        assert joints.is_bounded() and single.observation_space["remaining"].shape == (1,)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            gymnasium_check_env(single)
        # Only the points' x, y, z are unbounded (hcg.envs.spaces says why): a minimum of
        # -infinity and a maximum of infinity, nothing else.
        said = checker_said(caught)
        assert len(said) == 2 and all("infinity" in text for text in said), said
        # The vector env (gymnasium 1.4 has no checker of its own): gymnasium's space checks
        # on its single spaces, and every reset and step observation inside its batched space.
        check_space_limit(vector.single_observation_space, "observation")
        check_space_limit(vector.single_action_space, "action")
        check_observation_space(vector.single_observation_space)
        assert vector.observation_space["remaining"].shape == (3, 1)
        obs, _ = vector.reset(seed=5)
        assert vector.observation_space.contains(obs)
        rng = np.random.default_rng(0)
        for _ in range(20):
            obs, *_ = vector.step(rng_actions(vector, rng))
            assert vector.observation_space.contains(obs)
        # The single env is the vector env's view: the same spaces without the batch.
        assert single.observation_space == vector.single_observation_space
        assert single.metadata["render_fps"] == vector.metadata["render_fps"] == 8
    finally:
        single.close()
        vector.close()


def rng_actions(env, rng) -> np.ndarray:
    high = env.single_action_space.high
    return (rng.uniform(-1, 1, (env.num_envs, 6)) * high).astype(np.float32)


def test_the_docs_ppo_block_learns_against_the_server(server):
    from stable_baselines3 import PPO

    code = docs_block().replace("127.0.0.1:50051", server.address)
    scope: dict = {}
    exec(compile(code, "docs/envs.md", "exec"), scope)
    model, action, envs = scope["model"], scope["action"], scope["envs"]
    assert isinstance(model, PPO)
    # Two rollouts of 64 steps by 2 envs, each followed by PPO's updates.
    assert model.num_timesteps == 256 and model._n_updates > 0
    assert action.shape == (2, 6)
    assert all(envs.action_space.contains(a) for a in action)
