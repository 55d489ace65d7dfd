"""gRPC server reflection: a client that has no .proto (grpcurl, grpcio-reflection's
descriptor database) lists the service, reads its schema and calls it; behind the server's
token like the service itself."""

from __future__ import annotations

import grpc
import pytest
from google.protobuf import descriptor_pool, message_factory
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)

SERVICE = "hcg.v1.SimulatorService"
METHODS = {
    "GetServerInfo",
    "CreatePool",
    "ClosePool",
    "Reset",
    "Step",
    "StepStream",
    "ProbeGrasp",
    "SendStep",
    "RecvStep",
    "Render",
    "Plan",
    "Rollout",
    "SaveState",
    "RestoreState",
    "OpenSession",
    "RenewSession",
    "CloseSession",
}


def test_reflection_lists_describes_and_calls_the_service(server):
    with grpc.insecure_channel(server.address) as channel:
        database = ProtoReflectionDescriptorDatabase(channel)
        assert SERVICE in database.get_services()
        pool = descriptor_pool.DescriptorPool(database)
        service = pool.FindServiceByName(SERVICE)
        assert {m.name for m in service.methods} == METHODS
        termination = pool.FindEnumTypeByName("hcg.v1.Termination")
        assert termination.values_by_number[0].name == "TERMINATION_UNSPECIFIED"
        # Call GetServerInfo with message classes built from the served schema only.
        method = service.methods_by_name["GetServerInfo"]
        request = message_factory.GetMessageClass(method.input_type)
        response = message_factory.GetMessageClass(method.output_type)
        call = channel.unary_unary(
            f"/{SERVICE}/GetServerInfo",
            request_serializer=request.SerializeToString,
            response_deserializer=response.FromString,
        )
        info = call(request(), timeout=30)
        assert info.api_version == "hcg.v1"
        assert info.default_options.horizon > 0


def test_reflection_needs_the_token_of_a_token_server(start_server, tmp_path):
    token = "0123456789abcdef0123456789abcdef"
    token_file = tmp_path / "token"
    token_file.write_text(token + "\n")
    server = start_server("--token-file", str(token_file))
    with grpc.insecure_channel(server.address) as channel:
        with pytest.raises(grpc.RpcError) as e:
            ProtoReflectionDescriptorDatabase(channel).get_services()
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    with grpc.insecure_channel(server.address) as channel:
        intercepted = grpc.intercept_channel(channel, _BearerToken(token))
        assert SERVICE in ProtoReflectionDescriptorDatabase(intercepted).get_services()


class _BearerToken(grpc.StreamStreamClientInterceptor):
    """Adds `authorization: Bearer <token>` to a stream call (reflection is one)."""

    def __init__(self, token: str):
        self._metadata = (("authorization", f"Bearer {token}"),)

    def intercept_stream_stream(self, continuation, details, request_iterator):
        details = details._replace(metadata=tuple(details.metadata or ()) + self._metadata)
        return continuation(details, request_iterator)
