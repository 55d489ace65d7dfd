"""Generated gRPC stubs of the ``hcg.v1`` contract (``sim_pb2``, ``sim_pb2_grpc``), written here
from ``proto/hcg/v1/sim.proto`` when the package is installed. Never edit them by hand."""
