"""The rndf.v1.RndfService servicer: decode, submit to the model's batcher, wait, encode.

Handlers run on gRPC's thread pool and never compute: they wait on a batcher's future.
Errors are translated here and only here: a ServiceError becomes its status (or, on the
stream, a QueryError), anything else is logged and becomes INTERNAL.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import CancelledError, Future
from concurrent.futures import TimeoutError as FutureTimeout  # not the builtin before 3.11
from typing import Any, TypeVar

import grpc

from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_client._gen.rndf.v1 import rndf_service_pb2_grpc
from rndf_server import codec
from rndf_server.batcher import Batcher
from rndf_server.errors import (
    Cancelled,
    DeadlineExceeded,
    InvalidArgument,
    ServiceError,
    Unavailable,
)
from rndf_server.metrics import Metrics
from rndf_server.registry import ModelRegistry

__all__ = ["RndfServicer"]

logger = logging.getLogger(__name__)

T = TypeVar("T")
_NO_DEADLINE_S = 1e7  # grpc reports a far-future deadline for calls without one
_STREAM_POLL_S = 0.2  # how often an idle stream looks at the draining flag


def _time_remaining(context: grpc.ServicerContext) -> float | None:
    remaining = context.time_remaining()
    return None if remaining is None or remaining > _NO_DEADLINE_S else remaining


class RndfServicer(rndf_service_pb2_grpc.RndfServiceServicer):
    """Serves ``registry``'s models through one ``Batcher`` per model id."""

    def __init__(
        self, registry: ModelRegistry, batchers: Mapping[str, Batcher], limits: codec.Limits, metrics: Metrics
    ) -> None:
        self._registry = registry
        self._batchers = batchers
        self._limits = limits
        self._metrics = metrics
        self._ready = threading.Event()  # models warmed up
        self._draining = threading.Event()

    def mark_ready(self) -> None:
        self._ready.set()

    def start_draining(self) -> None:
        """New compute calls get UNAVAILABLE; open streams finish their queries and end."""
        self._draining.set()

    def _check_serving(self) -> None:
        if self._draining.is_set():
            raise Unavailable("the server is draining; retry on another replica")
        if not self._ready.is_set():
            raise Unavailable("the server is starting (warming up its models); retry shortly")

    # ------------------------------------------------------------------ plumbing
    def _handle(self, method: str, context: grpc.ServicerContext, fn: Callable[[], T]) -> T:
        """Run ``fn``, translating its errors into the call's status, and count it."""
        start, code = time.perf_counter(), "OK"
        try:
            return fn()
        except ServiceError as exc:
            code = exc.code
            context.abort(grpc.StatusCode[exc.code], exc.message)
        except Exception:
            code = "INTERNAL"
            logger.exception("%s failed", method)
            context.abort(grpc.StatusCode.INTERNAL, "internal error; see the server's log")
        finally:
            self._metrics.observe_request(method, code, time.perf_counter() - start)
        raise AssertionError("unreachable: context.abort raises")

    def _submit(
        self, model_id: str, work: Any, context: grpc.ServicerContext, *, inline: bool = False
    ) -> tuple[Future, float | None]:
        remaining = _time_remaining(context)
        if remaining is not None and remaining <= 0:
            raise DeadlineExceeded("the call's deadline passed before compute started")
        deadline = None if remaining is None else time.monotonic() + remaining
        return self._batchers[model_id].submit(work, deadline, inline=inline), remaining

    def _compute(self, model_id: str, work: Any, context: grpc.ServicerContext) -> Any:
        # a unary call's thread would only wait: it computes the pass itself when the
        # model's batcher is idle (a stream's reader must go on reading instead)
        future, remaining = self._submit(model_id, work, context, inline=True)
        if not future.done():  # computed inline, it is
            context.add_callback(future.cancel)  # the client went away: drop it if still queued
        try:
            return future.result(timeout=remaining)
        except FutureTimeout:
            future.cancel()
            raise DeadlineExceeded(
                f"the call's deadline ({remaining:.3f} s) passed while the request was queued or computed"
            ) from None
        except CancelledError:
            raise Cancelled("the call was cancelled") from None

    # ------------------------------------------------------------------ unary methods
    def ListModels(
        self, request: pb.ListModelsRequest, context: grpc.ServicerContext
    ) -> pb.ListModelsResponse:
        return self._handle(
            "ListModels",
            context,
            lambda: pb.ListModelsResponse(
                models=[codec.model_message(m) for m in self._registry.values()],
                default_model_id=self._registry.default_id,
            ),
        )

    def GetModel(self, request: pb.GetModelRequest, context: grpc.ServicerContext) -> pb.GetModelResponse:
        return self._handle(
            "GetModel",
            context,
            lambda: pb.GetModelResponse(model=codec.model_message(self._registry.resolve(request.model_id))),
        )

    def Distance(self, request: pb.DistanceRequest, context: grpc.ServicerContext) -> pb.DistanceResponse:
        def handle() -> pb.DistanceResponse:
            self._check_serving()
            query = codec.decode_distance(request, self._registry, self._limits)
            return codec.encode_distance(query, self._compute(query.model.id, query.work, context))

        return self._handle("Distance", context, handle)

    def CheckCollision(
        self, request: pb.CheckCollisionRequest, context: grpc.ServicerContext
    ) -> pb.CheckCollisionResponse:
        def handle() -> pb.CheckCollisionResponse:
            self._check_serving()
            query = codec.decode_collision(request, self._registry, self._limits)
            return codec.encode_collision(query, self._compute(query.model.id, query.work, context))

        return self._handle("CheckCollision", context, handle)

    # ------------------------------------------------------------------ streaming
    def StreamDistance(
        self, request_iterator: Iterator[pb.StreamDistanceRequest], context: grpc.ServicerContext
    ) -> Iterator[pb.StreamDistanceResponse]:
        try:
            self._check_serving()
        except ServiceError as exc:
            context.abort(grpc.StatusCode[exc.code], exc.message)
        stream = _Stream(self, context)
        reader = threading.Thread(
            target=stream.read, args=(request_iterator,), name="stream-reader", daemon=True
        )
        reader.start()
        yield from stream.responses()


_READER_DONE = object()


class _Stream:
    """One StreamDistance call: a reader thread submits queries as they arrive; the call's
    own thread yields each answer as soon as its future completes (in any order)."""

    def __init__(self, servicer: RndfServicer, context: grpc.ServicerContext) -> None:
        self._servicer = servicer
        self._context = context
        self._answers: queue.Queue = queue.Queue()  # (request_id, kind, query, outcome, t0) | _READER_DONE
        self._lock = threading.Lock()
        self._received = 0  # queries taken in; each puts exactly one item in _answers
        self._closed = False  # draining: take no further queries
        self._pending: set[Future] = set()

    def read(self, requests: Iterator[pb.StreamDistanceRequest]) -> None:
        try:
            for request in requests:
                with self._lock:
                    if self._closed:
                        break
                    self._received += 1
                self._start(request)
        except Exception:  # the call ended (cancelled, deadline): its iterator raises
            logger.debug("stream reader stopped", exc_info=True)
        finally:
            self._answers.put(_READER_DONE)

    def _start(self, request: pb.StreamDistanceRequest) -> None:
        t0, kind, servicer = time.perf_counter(), request.WhichOneof("query"), self._servicer
        try:
            if kind == "distance":
                query: Any = codec.decode_distance(
                    request.distance, servicer._registry, servicer._limits, "distance."
                )
            elif kind == "check_collision":
                query = codec.decode_collision(
                    request.check_collision, servicer._registry, servicer._limits, "check_collision."
                )
            else:
                raise InvalidArgument("query: exactly one of distance or check_collision must be set")
            future, _ = servicer._submit(query.model.id, query.work, self._context)
        except Exception as exc:
            self._answers.put((request.request_id, kind, None, exc, t0))
            return
        with self._lock:
            self._pending.add(future)
        future.add_done_callback(lambda f: self._answers.put((request.request_id, kind, query, f, t0)))

    def responses(self) -> Iterator[pb.StreamDistanceResponse]:
        answered, reader_done = 0, False
        try:
            while True:
                with self._lock:
                    if self._servicer._draining.is_set():
                        self._closed = True
                    received, closed = self._received, self._closed
                if answered == received and (reader_done or closed):
                    break
                try:
                    item = self._answers.get(timeout=_STREAM_POLL_S)
                except queue.Empty:
                    if not self._context.is_active():
                        return
                    continue
                if item is _READER_DONE:
                    reader_done = True
                    continue
                answered += 1
                yield self._answer(*item)
            if closed and not reader_done:
                self._context.abort(
                    grpc.StatusCode.UNAVAILABLE,
                    "the server is draining; reopen the stream on another replica",
                )
        finally:
            with self._lock:
                for future in self._pending:
                    future.cancel()

    def _answer(
        self, request_id: str, kind: str | None, query: Any, outcome: Any, t0: float
    ) -> pb.StreamDistanceResponse:
        response = pb.StreamDistanceResponse(request_id=request_id)
        code = "OK"
        try:
            if isinstance(outcome, Exception):
                raise outcome
            with self._lock:
                self._pending.discard(outcome)
            result = outcome.result()
            if kind == "distance":
                response.distance.CopyFrom(codec.encode_distance(query, result))
            else:
                response.check_collision.CopyFrom(codec.encode_collision(query, result))
        except ServiceError as exc:
            code = exc.code
            response.error.code, response.error.message = grpc.StatusCode[code].value[0], exc.message
        except CancelledError:
            code = "CANCELLED"
            response.error.code, response.error.message = grpc.StatusCode.CANCELLED.value[0], "cancelled"
        except Exception:
            code = "INTERNAL"
            logger.exception("StreamDistance query %r failed", request_id)
            response.error.code = grpc.StatusCode.INTERNAL.value[0]
            response.error.message = "internal error; see the server's log"
        self._servicer._metrics.observe_request("StreamDistance", code, time.perf_counter() - t0)
        return response
