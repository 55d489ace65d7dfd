"""The one exception type of the client."""

from __future__ import annotations

import grpc


class HcgError(RuntimeError):
    """A request the server refused or could not serve.

    ``code`` is the ``grpc.StatusCode`` (INVALID_ARGUMENT for bad shapes, NaN/inf or out-of-range
    values; NOT_FOUND for an unknown pool; RESOURCE_EXHAUSTED past the server's limits;
    FAILED_PRECONDITION for stepping a finished episode without auto-reset; UNAVAILABLE when no
    server answers). ``message`` is the server's explanation, which names the field.
    """

    def __init__(self, code: grpc.StatusCode, message: str, method: str):
        super().__init__(f"{method}: {code.name}: {message}")
        self.code = code
        self.message = message
        self.method = method

    def __reduce__(self):
        # Pickled by its fields (Ray carries it from an actor to the driver), not by args.
        return (type(self), (self.code, self.message, self.method))

    @classmethod
    def from_rpc(cls, err: grpc.RpcError, method: str) -> HcgError:
        code = err.code() if hasattr(err, "code") else grpc.StatusCode.UNKNOWN
        details = err.details() if hasattr(err, "details") else str(err)
        return cls(code, details or "", method)
