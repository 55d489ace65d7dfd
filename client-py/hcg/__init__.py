"""HCG: a client of the HCG simulation server (Franka Panda grasping a target in clutter).

``hcg.make_vec(address, num_envs, seed=...)`` gives a ``gymnasium.vector.VectorEnv``; importing
``hcg`` registers ``hcg/PandaClutter-v0`` for ``gymnasium.make`` and ``gymnasium.make_vec``;
``hcg.Client`` is the low-level client; ``python -m hcg info ADDRESS`` describes a server.
This part of the package needs no torch.
"""

from hcg.client import Batch, Client, HcgError
from hcg.envs import ENV_ID, HcgEnv, HcgVectorEnv, make_vec

__version__ = "0.1.0"
__all__ = [
    "ENV_ID",
    "Batch",
    "Client",
    "HcgEnv",
    "HcgError",
    "HcgVectorEnv",
    "make_vec",
    "__version__",
]
