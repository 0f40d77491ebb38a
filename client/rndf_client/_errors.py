"""One exception tree for everything the server (or the wire) can say went wrong.

Every failed call raises a subclass of `RndfError` chosen by its gRPC status
code; the original ``grpc.RpcError`` is kept as ``__cause__`` (errors are
translated once, at the client boundary, with ``raise ... from exc``). Local
argument checks that fail before anything is sent raise plain ``ValueError`` /
``TypeError`` instead, naming the argument.
"""

from __future__ import annotations

from typing import Any

import grpc

__all__ = [
    "Aborted",
    "AlreadyExists",
    "Cancelled",
    "DataLoss",
    "DeadlineExceeded",
    "FailedPrecondition",
    "Internal",
    "InvalidArgument",
    "NotFound",
    "OutOfRange",
    "PermissionDenied",
    "ProtocolError",
    "ResourceExhausted",
    "RndfError",
    "Unauthenticated",
    "Unavailable",
    "Unimplemented",
    "Unknown",
    "error_from_code",
    "error_from_rpc",
]


class RndfError(Exception):
    """A call that ended with a non-OK gRPC status.

    Attributes:
        code: the status, e.g. ``grpc.StatusCode.INVALID_ARGUMENT``.
        details: the server's message, which names the offending field and the
            expected shape (e.g. ``"q: expected shape [B, 7], got [2, 6]"``).
    """

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN  # the class's own code; instances may differ

    def __init__(self, details: str = "", *, code: grpc.StatusCode | None = None) -> None:
        super().__init__(details)
        self.code = type(self).code if code is None else code
        self.details = details

    def __str__(self) -> str:
        return f"{self.code.name}: {self.details}" if self.details else self.code.name

    def __reduce__(self) -> tuple[Any, ...]:  # keep code across pickling (e.g. to a worker process and back)
        return (_rebuild, (type(self), self.details, self.code))


def _rebuild(cls: type[RndfError], details: str, code: grpc.StatusCode) -> RndfError:
    return cls(details, code=code)


class Cancelled(RndfError):
    """The call was cancelled, usually by the client."""

    code = grpc.StatusCode.CANCELLED


class Unknown(RndfError):
    """The server failed without saying why."""

    code = grpc.StatusCode.UNKNOWN


class InvalidArgument(RndfError):
    """A bad request: shape, dtype, NaN/inf, unknown enum, out-of-limit joints when strict."""

    code = grpc.StatusCode.INVALID_ARGUMENT


class DeadlineExceeded(RndfError):
    """The call's deadline passed before the answer arrived."""

    code = grpc.StatusCode.DEADLINE_EXCEEDED


class NotFound(RndfError):
    """An unknown model id."""

    code = grpc.StatusCode.NOT_FOUND


class AlreadyExists(RndfError):
    """Not used by rndf.v1; mapped for completeness."""

    code = grpc.StatusCode.ALREADY_EXISTS


class PermissionDenied(RndfError):
    """Authenticated, but not allowed to call this."""

    code = grpc.StatusCode.PERMISSION_DENIED


class ResourceExhausted(RndfError):
    """The server's queue is full or the request (or response) is too large."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class FailedPrecondition(RndfError):
    """The server is not in a state to answer this request."""

    code = grpc.StatusCode.FAILED_PRECONDITION


class Aborted(RndfError):
    """The call was aborted by the server."""

    code = grpc.StatusCode.ABORTED


class OutOfRange(RndfError):
    """A value outside its valid range."""

    code = grpc.StatusCode.OUT_OF_RANGE


class Unimplemented(RndfError):
    """The server does not implement this method (an older server)."""

    code = grpc.StatusCode.UNIMPLEMENTED


class Internal(RndfError):
    """A bug on the server (or a response the client could not read: `ProtocolError`)."""

    code = grpc.StatusCode.INTERNAL


class Unavailable(RndfError):
    """The server cannot be reached, is starting, or is draining. Retried by the client."""

    code = grpc.StatusCode.UNAVAILABLE


class DataLoss(RndfError):
    """Unrecoverable data loss or corruption."""

    code = grpc.StatusCode.DATA_LOSS


class Unauthenticated(RndfError):
    """Missing or wrong bearer token or client certificate."""

    code = grpc.StatusCode.UNAUTHENTICATED


class ProtocolError(Internal):
    """The server answered OK but the response breaks the wire contract.

    For example a tensor whose shape does not match the request, or a stream
    response for an unknown request. Detected by the client.
    """


_BY_CODE: dict[grpc.StatusCode, type[RndfError]] = {
    cls.code: cls
    for cls in (
        Cancelled,
        Unknown,
        InvalidArgument,
        DeadlineExceeded,
        NotFound,
        AlreadyExists,
        PermissionDenied,
        ResourceExhausted,
        FailedPrecondition,
        Aborted,
        OutOfRange,
        Unimplemented,
        Internal,
        Unavailable,
        DataLoss,
        Unauthenticated,
    )
}
# grpc.StatusCode members are (number, name) pairs; the stream's QueryError carries the number.
_BY_NUMBER: dict[int, grpc.StatusCode] = {code.value[0]: code for code in grpc.StatusCode}


def error_from_code(code: grpc.StatusCode | int, details: str) -> RndfError:
    """The `RndfError` subclass for ``code`` (a StatusCode or its number), with ``details``.

    An unknown number (from a newer server) gives a plain `Unknown` whose details
    say the number.
    """
    if isinstance(code, int):
        status = _BY_NUMBER.get(code)
        if status is None:
            return Unknown(f"status code {code}: {details}")
        code = status
    if code == grpc.StatusCode.OK:  # an error reported with code OK is itself a contract violation
        return ProtocolError(f"error reported with status OK: {details}")
    return _BY_CODE.get(code, RndfError)(details, code=code)


def error_from_rpc(exc: grpc.RpcError) -> RndfError:
    """Translate a failed gRPC call (sync or ``grpc.aio``) into an `RndfError`.

    The result has ``exc`` as its ``__cause__`` already (for errors handed to a
    future); a caller that raises it writes ``raise error_from_rpc(exc) from exc``.
    """
    code = exc.code() if callable(getattr(exc, "code", None)) else grpc.StatusCode.UNKNOWN
    details = exc.details() if callable(getattr(exc, "details", None)) else str(exc)
    error = error_from_code(code or grpc.StatusCode.UNKNOWN, details or "")
    error.__cause__ = exc
    return error
