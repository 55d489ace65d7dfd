"""Gymnasium environments over an HCG server: ``HcgVectorEnv`` (a pool), ``HcgEnv`` (one env),
registered as ``hcg/PandaClutter-v0``."""

from hcg.envs.registration import ENV_ID, register_envs
from hcg.envs.single import HcgEnv
from hcg.envs.vector import HcgVectorEnv, make_vec

register_envs()

__all__ = ["ENV_ID", "HcgEnv", "HcgVectorEnv", "make_vec"]
