"""Bearer-token authentication as a gRPC server interceptor.

When tokens are configured, every call must carry ``authorization: Bearer <token>``
metadata with one of them, or it ends with UNAUTHENTICATED before reaching the service.
Health checks and reflection stay open, so that load balancers and grpcurl need no token.
"""

from __future__ import annotations

import hmac
import logging
from collections.abc import Callable, Iterable

import grpc

__all__ = ["OPEN_SERVICES", "BearerTokenInterceptor"]

logger = logging.getLogger(__name__)

OPEN_SERVICES = (
    "grpc.health.v1.Health",
    "grpc.reflection.v1alpha.ServerReflection",
    "grpc.reflection.v1.ServerReflection",
)


def _service_of(method: str) -> str:
    """ "/rndf.v1.RndfService/Distance" -> "rndf.v1.RndfService"."""
    return method.lstrip("/").split("/", 1)[0]


class BearerTokenInterceptor(grpc.ServerInterceptor):
    """Rejects calls without a valid bearer token.

    Args:
        tokens: accepted tokens (compared in constant time).
        on_reject: called with the method's name for each rejected call (metrics).
    """

    def __init__(self, tokens: Iterable[str], on_reject: Callable[[str], None] | None = None) -> None:
        self._tokens = tuple(t.encode() for t in tokens)
        if not self._tokens:
            raise ValueError("BearerTokenInterceptor needs at least one token")
        self._on_reject = on_reject

    def _authorized(self, metadata: Iterable[tuple[str, str | bytes]]) -> bool:
        for key, value in metadata:
            if key != "authorization":
                continue
            text = value.decode() if isinstance(value, bytes) else value
            scheme, _, token = text.partition(" ")
            if scheme.lower() != "bearer":
                return False
            given = token.strip().encode()
            # any(): check every token, so the time taken does not say which one matched
            return any([hmac.compare_digest(given, t) for t in self._tokens])
        return False

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        if _service_of(method) in OPEN_SERVICES or self._authorized(
            handler_call_details.invocation_metadata or ()
        ):
            return continuation(handler_call_details)
        handler = continuation(handler_call_details)
        if handler is None:  # unknown method: let grpc answer UNIMPLEMENTED
            return None
        logger.debug("rejected unauthenticated call to %s", method)
        if self._on_reject is not None:
            self._on_reject(method)
        return _rejecting_handler(handler)


def _abort(request_or_iterator, context: grpc.ServicerContext):
    context.abort(
        grpc.StatusCode.UNAUTHENTICATED,
        "missing or invalid bearer token: send metadata 'authorization: Bearer <token>'",
    )


def _rejecting_handler(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    """A handler of the same shape as ``handler`` that ends the call with UNAUTHENTICATED."""
    kwargs = {
        "request_deserializer": handler.request_deserializer,
        "response_serializer": handler.response_serializer,
    }
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(_abort, **kwargs)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(_abort, **kwargs)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(_abort, **kwargs)
    return grpc.unary_unary_rpc_method_handler(_abort, **kwargs)
