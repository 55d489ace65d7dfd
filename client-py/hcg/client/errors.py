"""The client's exception type, ``HcgError``, and its one subclass ``ServerRestarted``."""

from __future__ import annotations

import grpc
from google.protobuf.message import DecodeError
from google.rpc import error_details_pb2, status_pb2

# The trailer in which gRPC servers send a google.rpc.Status with its details.
_DETAILS_KEY = "grpc-status-details-bin"


class HcgError(RuntimeError):
    """A request the server refused or could not serve.

    ``code`` is the ``grpc.StatusCode`` (INVALID_ARGUMENT for bad shapes, NaN/inf or out-of-range
    values; NOT_FOUND for an unknown pool, or one another connection created; RESOURCE_EXHAUSTED
    past the server's limits in envs or bytes; FAILED_PRECONDITION for stepping a finished
    episode without auto-reset; UNAUTHENTICATED without the server's token, or with a session
    the server does not know (expired, closed, or from before a restart); UNAVAILABLE when no
    server answers or it stopped answering keepalive pings; DEADLINE_EXCEEDED past a call's
    deadline). ``message`` is the server's explanation, which names the field, or for the last
    two the client's, which names the server's address.

    For INVALID_ARGUMENT the server also sends a ``google.rpc.BadRequest`` detail:
    ``field_violations`` lists its ``(field, description)`` pairs, ``field`` is the first
    field (a path into the request, e.g. ``"options.max_obstacles"``, ``"actions"`` or
    ``"env_ids"``), None without one.
    """

    def __init__(
        self,
        code: grpc.StatusCode,
        message: str,
        method: str,
        field_violations: tuple[tuple[str, str], ...] = (),
    ):
        super().__init__(f"{method}: {code.name}: {message}")
        self.code = code
        self.message = message
        self.method = method
        self.field_violations = field_violations
        self.field = field_violations[0][0] if field_violations else None

    def __reduce__(self):
        # Pickled by its fields (Ray carries it from an actor to the driver), not by args.
        return (type(self), (self.code, self.message, self.method))

    @classmethod
    def from_rpc(
        cls,
        err: grpc.RpcError,
        method: str,
        address: str | None = None,
        deadline_s: float | None = None,
    ) -> HcgError:
        code = err.code() if hasattr(err, "code") else grpc.StatusCode.UNKNOWN
        details = (err.details() if hasattr(err, "details") else str(err)) or ""
        if address and code == grpc.StatusCode.DEADLINE_EXCEEDED:
            within = f" within {deadline_s:g} s" if deadline_s else ""
            details = (
                f"the HCG server at {address} did not answer{within} (the call's deadline): "
                "is it stopped, frozen or overloaded? Longer calls take deadline_s= or "
                f"HCG_DEADLINE_S ({details})"
            )
        elif address and code == grpc.StatusCode.UNAVAILABLE:
            details = (
                f"lost the HCG server at {address}: it stopped answering (keepalive pings "
                f"unanswered), exited, or the network failed ({details}); once it answers "
                "again, rerun: collecting, training and evaluating resume where they stopped"
            )
        return cls(code, details, method, field_violations(err))


class ServerRestarted(HcgError):
    """The server no longer has work this client had on it: a pool this client created and did
    not close (NOT_FOUND), its session (UNAUTHENTICATED), or a stream in flight (UNAVAILABLE).
    It restarted, or the connection that owned the pools dropped (the server frees a
    connection's pools when it closes). The call was not retried: create new pools (with
    explicit seeds, a new pool restarts its own seed stream) and redo the unit of work that was
    in flight. ``code`` is the status that showed it; the server answers again when this is
    raised."""


def field_violations(err: grpc.RpcError) -> tuple[tuple[str, str], ...]:
    """The ``(field, description)`` pairs of the BadRequest details in an error's
    ``grpc-status-details-bin`` trailer; empty when it has none (or cannot be read)."""
    trailers = err.trailing_metadata() if hasattr(err, "trailing_metadata") else None
    raw = next((v for k, v in trailers or () if k == _DETAILS_KEY), None)
    if not isinstance(raw, bytes):
        return ()
    status = status_pb2.Status()
    try:
        status.ParseFromString(raw)
    except DecodeError:  # a malformed trailer must not hide the error itself
        return ()
    found: list[tuple[str, str]] = []
    for any_detail in status.details:
        bad = error_details_pb2.BadRequest()
        if any_detail.Unpack(bad):
            found.extend((v.field, v.description) for v in bad.field_violations)
    return tuple(found)
