"""Connection to an HCG server, the tensor codec, the client's one exception type and the
hand's geometry the server reports."""

from hcg.client.connection import Batch, Client, StepStream
from hcg.client.errors import HcgError
from hcg.client.hand import HandGeometry

__all__ = ["Batch", "Client", "HandGeometry", "HcgError", "StepStream"]
