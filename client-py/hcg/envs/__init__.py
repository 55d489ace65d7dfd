"""Gymnasium environments over an HCG server."""

from hcg.envs.vector import HcgVectorEnv, make_vec

__all__ = ["HcgVectorEnv", "make_vec"]
