"""The server's one exception tree.

Every failure a client can be told about is a :class:`ServiceError` whose ``code`` is the
name of a gRPC status code. Compute, batching and decoding raise these without importing
grpc; ``service.py`` turns them into statuses (or ``QueryError`` messages on a stream),
once, at the boundary.
"""

from __future__ import annotations

__all__ = [
    "Cancelled",
    "DeadlineExceeded",
    "InvalidArgument",
    "NonFiniteOutput",
    "NotFound",
    "QueueFull",
    "ResourceExhausted",
    "ServiceError",
    "StartupError",
    "Unavailable",
]


class ServiceError(Exception):
    """A failure reported to the client; the message names the field and what was expected."""

    code = "INTERNAL"  # a grpc.StatusCode name

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class InvalidArgument(ServiceError):
    """Wrong shape, dtype, byte length, NaN/inf, unknown enum value, joint out of limits."""

    code = "INVALID_ARGUMENT"


class NotFound(ServiceError):
    """Unknown model id, or no model loaded."""

    code = "NOT_FOUND"


class ResourceExhausted(ServiceError):
    """A request or its response over the server's size limits."""

    code = "RESOURCE_EXHAUSTED"


class QueueFull(ResourceExhausted):
    """The model's batch queue holds its maximum; the client should back off and retry."""


class DeadlineExceeded(ServiceError):
    """The request's deadline passed before its result was ready."""

    code = "DEADLINE_EXCEEDED"


class NonFiniteOutput(ServiceError):
    """A model computed NaN or inf: answered INTERNAL, never passed on as a distance."""

    code = "INTERNAL"


class Cancelled(ServiceError):
    """The client cancelled the call (or went away) before its result was ready."""

    code = "CANCELLED"


class Unavailable(ServiceError):
    """The server is starting or draining; another replica may answer."""

    code = "UNAVAILABLE"


class StartupError(RuntimeError):
    """The server cannot start as configured (bad flags, no models with --require-models...)."""
