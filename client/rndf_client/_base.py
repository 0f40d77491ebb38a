"""What the sync and async clients share: settings, the channel, requests, streams.

The subclasses add only the I/O: how a channel is opened, how a call is awaited,
how a stream's reopening waits. Balancing and the retries of unary calls are gRPC's
own (round_robin and a retryPolicy in the channel's service config, `_options`).
"""

from __future__ import annotations

import itertools
import logging
import random
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Generic, Protocol, TypeVar

import grpc
import numpy.typing as npt

from rndf_client import _messages, _options, _targets
from rndf_client._errors import RndfError, error_from_code
from rndf_client._gen.rndf.v1 import rndf_service_pb2, rndf_service_pb2_grpc
from rndf_client._options import DEFAULT_MAX_MESSAGE_BYTES, Keepalive, RetryPolicy, TlsConfig
from rndf_client._requests import CollisionOptions, DistanceOptions

logger = logging.getLogger("rndf_client")

ChannelT = TypeVar("ChannelT")
T = TypeVar("T")
T_contra = TypeVar("T_contra", contravariant=True)

DEFAULT_TIMEOUT_S = 10.0


class BaseClient(Generic[ChannelT]):
    """Settings, the channel and request building shared by the sync and async clients.

    Args:
        address: one gRPC target, passed on as it is (``"host:port"``,
            ``dns:///rndf:50051``, ``unix:/run/rndf.sock``,
            ``ipv4:10.0.0.1:50051,10.0.0.2:50051``), or several ``host:port``
            (a comma-separated string or a list). The client opens ONE channel,
            whose round_robin balancer spreads calls over every address of its
            target and leaves out those that are down. Several addresses are
            resolved to IP literals once, here, into one ``ipv4:`` (or ``ipv6:``)
            target list, which is never resolved again: use one
            ``dns:///name:port`` target to follow a name whose addresses change.
        timeout: default deadline of each call in seconds, retries included;
            None for none. Every method takes ``timeout=`` to override it.
        retry: retries on UNAVAILABLE (unary calls also on the CANCELLED of a
            stopping server), by gRPC itself for unary calls (at most 5 attempts,
            gRPC's cap), by the stream for its reopening;
            ``RetryPolicy(max_attempts=1)`` turns them off.
        tls: None for plaintext, True for TLS with gRPC's bundled public roots,
            or a `TlsConfig` (own CA, mTLS client certificate, name override).
            Several addresses of one host name (``localhost:1,localhost:2``) are
            checked against that name; several different hosts need
            ``TlsConfig.server_name``, the one name every certificate carries.
        token: bearer token sent as ``authorization: Bearer <token>`` metadata
            on every call. Use TLS with it outside a trusted network.
        model_id: default model of every query; None means the server's default.
        max_message_bytes: largest request and response, both ways (64 MiB,
            as the server). gRPC's own default is 4 MiB.
        keepalive: HTTP/2 keepalive pings; None (the default) sends none.
        channel_options: further gRPC channel arguments, applied last.
    """

    def __init__(
        self,
        address: str | Sequence[str] = "localhost:50051",
        *,
        timeout: float | None = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
        tls: TlsConfig | bool | None = None,
        token: str | None = None,
        model_id: str | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        keepalive: Keepalive | None = None,
        channel_options: Sequence[tuple[str, Any]] = (),
    ) -> None:
        if timeout is not None and not timeout > 0:
            raise ValueError(f"timeout: expected seconds > 0 or None, got {timeout}")
        self.addresses: tuple[str, ...] = tuple(_options.parse_addresses(address))
        self.target = _targets.channel_target(self.addresses)
        self.timeout = timeout
        self.retry = RetryPolicy() if retry is None else retry
        self.tls: TlsConfig | None = TlsConfig() if tls is True else (tls or None)
        self.model_id = model_id
        self.max_message_bytes = max_message_bytes
        self.keepalive = keepalive
        self._metadata: tuple[tuple[str, str], ...] = (("authorization", f"Bearer {token}"),) if token else ()
        several_hosts = len(self.addresses) > 1 and self.target.host_name is None
        if self.tls is not None and not self.tls.server_name and several_hosts:
            raise ValueError(
                f"tls: addresses {list(self.addresses)} name different hosts; one channel checks "
                "one name: set TlsConfig(server_name=...) to the name their certificates carry"
            )
        options = _options.channel_options(
            max_message_bytes=max_message_bytes,
            keepalive=keepalive,
            tls=self.tls,
            extra=channel_options,
            retry=self.retry,
            authority=self.target.authority,
            host_name=self.target.host_name,
        )
        credentials = None if self.tls is None else self.tls.credentials()
        self._channel: ChannelT = self._open_channel(self.target.target, credentials, options)
        self._stub = rndf_service_pb2_grpc.RndfServiceStub(self._channel)  # type: ignore[no-untyped-call]

    def _open_channel(
        self, target: str, credentials: grpc.ChannelCredentials | None, options: list[tuple[str, Any]]
    ) -> ChannelT:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({list(self.addresses)!r}, timeout={self.timeout})"

    # --- calls --------------------------------------------------------------------------------

    def _call_timeout(self, timeout: float | None) -> float | None:
        """The deadline of one call, gRPC's retries included: ``timeout``, else the client's."""
        return self.timeout if timeout is None else timeout

    # --- requests -----------------------------------------------------------------------------

    def _distance_query(
        self, q: npt.ArrayLike, points: npt.ArrayLike, options: DistanceOptions
    ) -> _messages.DistanceQuery:
        return _messages.build_distance(q, points, options.with_default_model(self.model_id))

    def _collision_query(
        self, q: npt.ArrayLike, obstacle_points: npt.ArrayLike, options: CollisionOptions
    ) -> _messages.CollisionQuery:
        return _messages.build_collision(q, obstacle_points, options.with_default_model(self.model_id))


# --- streams ----------------------------------------------------------------------------------


class FutureLike(Protocol[T_contra]):
    """What both ``concurrent.futures.Future`` and ``asyncio.Future`` offer."""

    def set_result(self, result: T_contra) -> None: ...
    def set_exception(self, exception: BaseException) -> None: ...
    def done(self) -> bool: ...


class StreamDispatcher:
    """Matches StreamDistance responses to their queries by request_id, and keeps the
    requests of unanswered queries so that a new call can send them again.

    Shared by the sync and async streams. Thread-safe: the sync stream adds from
    the caller's threads and resolves from its reader thread.
    """

    def __init__(self) -> None:
        self._ids = itertools.count(1)
        # request_id -> (future, query, the request as sent), in the order sent
        self._pending: dict[
            str, tuple[FutureLike[Any], _messages.StreamQuery[Any], rndf_service_pb2.StreamDistanceRequest]
        ] = {}
        self._lock = threading.Lock()
        self._failure: Callable[[], RndfError] | None = None  # set once the stream is over
        self.answered = 0  # answers matched to their queries, in all

    def add(
        self, future: FutureLike[T], query: _messages.StreamQuery[T]
    ) -> rndf_service_pb2.StreamDistanceRequest | None:
        """Register ``future`` for ``query``; returns the request to send (its request_id new).

        If the stream is already over, fails ``future`` with the stream's failure
        instead and returns None: there is nothing to send.
        """
        with self._lock:
            failure = self._failure
            if failure is None:
                request = query.stream_request(str(next(self._ids)))
                self._pending[request.request_id] = (future, query, request)
                return request
        future.set_exception(failure())
        return None

    def unanswered(self) -> list[rndf_service_pb2.StreamDistanceRequest]:
        """The requests of the queries not answered yet, oldest first: what a stream that
        reopens its call sends again (queries are pure reads: answering one twice is harmless)."""
        with self._lock:
            return [request for _, _, request in self._pending.values()]

    def resolve(self, response: rndf_service_pb2.StreamDistanceResponse) -> bool:
        """Complete the future of ``response``; False when its request_id is unknown."""
        with self._lock:
            entry = self._pending.pop(response.request_id, None)
            if entry is not None:
                self.answered += 1
        if entry is None:
            return False
        future, query, _ = entry
        if future.done():  # an asyncio future the caller cancelled
            return True
        if response.WhichOneof("result") == "error":
            future.set_exception(error_from_code(response.error.code, response.error.message))
            return True
        try:
            future.set_result(query.parse_stream(response))
        except RndfError as exc:
            future.set_exception(exc)
        return True

    def fail_all(self, failure: Callable[[], RndfError]) -> None:
        """End the stream: every pending query and every later one fails with ``failure()``."""
        with self._lock:
            if self._failure is None:
                self._failure = failure
            pending, self._pending = self._pending, {}
        for future, _, _ in pending.values():
            if not future.done():
                future.set_exception(failure())

    @property
    def pending(self) -> int:
        """Queries sent and not yet answered."""
        return len(self._pending)


class StreamReopening:
    """Whether a stream whose call ended opens a new one, and when: the client's retry
    policy with its attempts counted since the stream's last answer (a call that worked a
    while and then aged out starts afresh), within the stream's deadline. A call reopens
    after UNAVAILABLE, or after OK while the stream is not done (the server ended it with
    queries unanswered, or before the client half-closed). Shared by the sync and async
    streams; they do the waiting and the reopening."""

    def __init__(self, client: BaseClient[Any], dispatcher: StreamDispatcher, timeout: float | None) -> None:
        self._policy, self._dispatcher = client.retry, dispatcher
        self.deadline = None if timeout is None else time.monotonic() + timeout
        self._attempt, self._answered = 1, 0
        self._rng = random.Random()  # jitter of the waits; per stream, no global state

    def call_timeout(self) -> float | None:
        """The timeout of a new call: what is left of the stream's deadline."""
        return None if self.deadline is None else max(0.0, self.deadline - time.monotonic())

    def wait(self, exc: grpc.RpcError | None, *, retryable: bool = False) -> float | None:
        """Seconds to wait before reopening after the call failed with ``exc``; None: give
        up. Only UNAVAILABLE reopens, or any code where the caller knows better (``retryable``).
        ``exc`` None: the call ended with OK before the stream was done (queries unanswered,
        or not half-closed), which reopens as UNAVAILABLE does."""
        if self._dispatcher.answered > self._answered:  # the call worked: a fresh count of tries
            self._attempt, self._answered = 1, self._dispatcher.answered
        code = grpc.StatusCode.OK if exc is None else _code(exc)
        if not (retryable or code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.OK)):
            return None
        if self._attempt >= self._policy.max_attempts:
            return None
        wait = self._policy.backoff(self._attempt, self._rng)
        if self.deadline is not None and time.monotonic() + wait >= self.deadline:
            return None  # no time left for another try: report the failure itself
        self._attempt += 1
        logger.info(
            "stream: call ended with %s; reopening in %.3f s, %d queries to send again",
            "no status" if code is None else code.name,
            wait,
            self._dispatcher.pending,
        )
        return wait


def _code(exc: grpc.RpcError) -> grpc.StatusCode | None:
    """The status code of ``exc``; None for an RpcError that has none."""
    return exc.code() if callable(getattr(exc, "code", None)) else None
