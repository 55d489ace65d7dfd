"""HCG: a client of the HCG simulation server (Franka Panda grasping a target in clutter).

``hcg.make_vec(address, num_envs, seed=...)`` gives a ``gymnasium.vector.VectorEnv``; importing
``hcg`` registers ``hcg/PandaClutter-v0`` for ``gymnasium.make`` and ``gymnasium.make_vec``;
``hcg.Client`` is the low-level client; ``python -m hcg info ADDRESS`` describes a server.
This part of the package needs no torch.
"""

import os

# grpcio's fork handlers, on by default, break this process's open channels when it starts a
# subprocess (an open grpcio bug since 1.81: epoll EBADF after subprocess.Popen; here ffmpeg's
# pipe broke while `eval` wrote its videos beside an open stream). HCG only ever forks to exec
# (ffmpeg, the server, Ray), the case for which gRPC documents turning the handlers off. It
# must be set before grpc is first imported; a user's own setting wins.
os.environ.setdefault("GRPC_ENABLE_FORK_SUPPORT", "false")

from hcg.client import Batch, Client, HcgError, ServerRestarted
from hcg.envs import ENV_ID, HcgEnv, HcgVectorEnv, make_vec

__version__ = "0.5.0"
__all__ = [
    "ENV_ID",
    "Batch",
    "Client",
    "HcgEnv",
    "HcgError",
    "HcgVectorEnv",
    "ServerRestarted",
    "make_vec",
    "__version__",
]
