"""The standard gRPC health check (``grpc.health.v1.Health/Check``) against a server: what the
node launcher, Ray actors and probes ask before they use a server, instead of reading its log.

The two messages (``HealthCheckRequest {string service = 1}``, ``HealthCheckResponse {ServingStatus
status = 1}``) are built here from their descriptor in a private pool, so no generated module
named ``grpc.health`` is needed and nothing clashes with a ``grpcio-health-checking`` install."""

from __future__ import annotations

import time
from collections.abc import Callable

import grpc
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

# The service names the server reports: "" (the whole server) and the simulator itself.
SIMULATOR_SERVICE = "hcg.v1.SimulatorService"
_METHOD = "/grpc.health.v1.Health/Check"
STATUS_NAMES = ("UNKNOWN", "SERVING", "NOT_SERVING", "SERVICE_UNKNOWN")


def _message_classes():
    f = descriptor_pb2.FileDescriptorProto(
        name="hcg_client_health.proto", package="grpc.health.v1", syntax="proto3"
    )
    request = f.message_type.add(name="HealthCheckRequest")
    request.field.add(name="service", number=1, type=9, label=1)  # TYPE_STRING, optional
    response = f.message_type.add(name="HealthCheckResponse")
    status = response.enum_type.add(name="ServingStatus")
    for number, name in enumerate(STATUS_NAMES):
        status.value.add(name=name, number=number)
    response.field.add(
        name="status",
        number=1,
        type=14,  # TYPE_ENUM
        label=1,
        type_name=".grpc.health.v1.HealthCheckResponse.ServingStatus",
    )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(f)
    get = message_factory.GetMessageClass
    return (
        get(pool.FindMessageTypeByName("grpc.health.v1.HealthCheckRequest")),
        get(pool.FindMessageTypeByName("grpc.health.v1.HealthCheckResponse")),
    )


_Request, _Response = _message_classes()


def check(address: str, service: str = "", timeout_s: float = 2.0) -> str:
    """The serving status of ``service`` at ``address``: ``"SERVING"``, ``"NOT_SERVING"``,
    ``"SERVICE_UNKNOWN"`` (the server does not know that name), or ``"UNAVAILABLE"`` when no
    server answers within ``timeout_s``."""
    with grpc.insecure_channel(address) as channel:
        call = channel.unary_unary(
            _METHOD,
            request_serializer=_Request.SerializeToString,
            response_deserializer=_Response.FromString,
        )
        try:
            reply = call(_Request(service=service), timeout=timeout_s, wait_for_ready=False)
        except grpc.RpcError as e:
            if e.code() == grpc.StatusCode.NOT_FOUND:
                return "SERVICE_UNKNOWN"
            return "UNAVAILABLE"
    return STATUS_NAMES[reply.status] if reply.status < len(STATUS_NAMES) else "UNKNOWN"


def wait_until_serving(
    address: str,
    timeout_s: float = 30.0,
    service: str = SIMULATOR_SERVICE,
    still_starting: Callable[[], bool] | None = None,
) -> float:
    """Polls ``check`` until ``service`` answers SERVING; returns the seconds waited. Raises
    TimeoutError past ``timeout_s``, or RuntimeError as soon as ``still_starting()`` (e.g. "the
    server process is alive") turns false."""
    started = time.monotonic()
    last = "UNAVAILABLE"
    while True:
        last = check(address, service, timeout_s=1.0)
        if last == "SERVING":
            return time.monotonic() - started
        if still_starting is not None and not still_starting():
            raise RuntimeError(f"the server for {address} exited before it was serving")
        if time.monotonic() - started > timeout_s:
            raise TimeoutError(f"{address}: {service or 'server'} is {last} after {timeout_s:g} s")
        time.sleep(0.1)
