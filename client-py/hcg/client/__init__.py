"""Connection to an HCG server, the tensor codec and the client's one exception type."""

from hcg.client.connection import Batch, Client, StepStream
from hcg.client.errors import HcgError

__all__ = ["Batch", "Client", "HcgError", "StepStream"]
