"""Connection to an HCG server, the tensor codec, the client's exception type (HcgError, and
its ServerRestarted) and the hand's geometry the server reports."""

from hcg.client.connection import Batch, Client, StepStream
from hcg.client.errors import HcgError, ServerRestarted
from hcg.client.hand import HandGeometry

__all__ = ["Batch", "Client", "HandGeometry", "HcgError", "ServerRestarted", "StepStream"]
