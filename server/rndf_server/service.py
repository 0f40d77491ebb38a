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
from dataclasses import dataclass
from typing import Any, TypeVar

import grpc
from google.protobuf.message import DecodeError

import rndf_server.scene_service as scene_service
from rndf_client._gen.rndf.v1 import kinematics_pb2 as kpb
from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_client._gen.rndf.v1 import rndf_service_pb2_grpc
from rndf_client._gen.rndf.v1 import scene_pb2 as spb
from rndf_server import codec, kinematics
from rndf_server.batcher import Batcher
from rndf_server.errors import (
    Cancelled,
    DeadlineExceeded,
    InvalidArgument,
    ResourceExhausted,
    ServiceError,
    Unavailable,
)
from rndf_server.metrics import Metrics
from rndf_server.registry import ModelRegistry
from rndf_server.scenes import SceneLimits, SceneStore, owner_of

__all__ = ["MalformedMessage", "RndfServicer", "ServingSet", "add_to_server"]

logger = logging.getLogger(__name__)

T = TypeVar("T")
_NO_DEADLINE_S = 1e7  # grpc reports a far-future deadline for calls without one
_STREAM_POLL_S = 0.2  # how often an idle stream looks at the draining flag
# Longest status message: messages may echo the client's input (a model id), and gRPC sends
# them in trailing metadata, whose size is limited (8 KiB by default).
_MAX_MESSAGE_CHARS = 1000


def _truncated(message: str) -> str:
    if len(message) <= _MAX_MESSAGE_CHARS:
        return message
    return message[: _MAX_MESSAGE_CHARS - 40] + f"... ({len(message)} characters in all)"


class MalformedMessage:
    """What the lenient deserializers give for bytes that do not parse as the method's
    request type: the handler answers INVALID_ARGUMENT (gRPC's own deserializer would log a
    traceback for each and answer INTERNAL)."""

    __slots__ = ("error", "type_name")

    def __init__(self, type_name: str, error: str) -> None:
        self.type_name, self.error = type_name, error

    def describe(self, field: str) -> str:
        return f"{field}: the message is not a valid {self.type_name} ({self.error})"


def _lenient(message_type: Any) -> Callable[[bytes], Any]:
    def parse(data: bytes) -> Any:
        try:
            return message_type.FromString(data)
        except DecodeError as exc:
            return MalformedMessage(message_type.DESCRIPTOR.full_name, str(exc))

    return parse


def add_to_server(servicer: RndfServicer, server: grpc.Server) -> None:
    """Register ``servicer`` as rndf.v1.RndfService on ``server``: the generated
    registration, but with request parsing that turns corrupt bytes into INVALID_ARGUMENT."""
    def unary(behaviour: Any, request_type: Any, response_type: Any) -> grpc.RpcMethodHandler:
        return grpc.unary_unary_rpc_method_handler(
            behaviour, _lenient(request_type), response_type.SerializeToString
        )

    handlers = {
        "ListModels": unary(servicer.ListModels, pb.ListModelsRequest, pb.ListModelsResponse),
        "GetModel": unary(servicer.GetModel, pb.GetModelRequest, pb.GetModelResponse),
        "Distance": unary(servicer.Distance, pb.DistanceRequest, pb.DistanceResponse),
        "CheckCollision": unary(servicer.CheckCollision, pb.CheckCollisionRequest, pb.CheckCollisionResponse),
        "RegisterScene": unary(servicer.RegisterScene, spb.RegisterSceneRequest, spb.RegisterSceneResponse),
        "UpdateScene": unary(servicer.UpdateScene, spb.UpdateSceneRequest, spb.UpdateSceneResponse),
        "DeleteScene": unary(servicer.DeleteScene, spb.DeleteSceneRequest, spb.DeleteSceneResponse),
        "ForwardKinematics": unary(
            servicer.ForwardKinematics,
            kpb.ForwardKinematicsRequest,
            kpb.ForwardKinematicsResponse,
        ),
        "StreamDistance": grpc.stream_stream_rpc_method_handler(
            servicer.StreamDistance,
            _lenient(pb.StreamDistanceRequest),
            pb.StreamDistanceResponse.SerializeToString,
        ),
    }
    service = pb.DESCRIPTOR.services_by_name["RndfService"]
    missing = {m.name for m in service.methods} - set(handlers)
    if missing:  # a method added to the contract must be registered here too
        raise AssertionError(f"rndf.v1.RndfService methods not registered: {sorted(missing)}")
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(service.full_name, handlers),))
    server.add_registered_method_handlers(service.full_name, handlers)


@dataclass(frozen=True)
class ServingSet:
    """The models served at one moment and their batchers (one per model id)."""

    registry: ModelRegistry
    batchers: Mapping[str, Batcher]


def _owner(context: grpc.ServicerContext) -> str:
    """Whose scenes a call sees: its bearer token's (scenes.owner_of)."""
    return owner_of(context.invocation_metadata())


def _time_remaining(context: grpc.ServicerContext) -> float | None:
    remaining = context.time_remaining()
    return None if remaining is None or remaining > _NO_DEADLINE_S else remaining


class RndfServicer(rndf_service_pb2_grpc.RndfServiceServicer):
    """Serves ``registry``'s models through one ``Batcher`` per model id."""

    def __init__(
        self,
        registry: ModelRegistry,
        batchers: Mapping[str, Batcher],
        limits: codec.Limits,
        metrics: Metrics,
        *,
        max_streams: int = 32,
        scene_limits: SceneLimits | None = None,
    ) -> None:
        self._models = ServingSet(registry, batchers)
        self.scenes = SceneStore(scene_limits)  # planning scenes, in this process's memory only
        self._limits = limits
        self._metrics = metrics
        self._ready = threading.Event()  # models warmed up
        self._draining = threading.Event()
        self._max_streams = max_streams
        self._streams = 0  # StreamDistance calls open now
        self._streams_lock = threading.Lock()

    @property
    def models(self) -> ServingSet:
        """The models served now (replaced as a whole when the model directory changes)."""
        return self._models

    def swap_models(self, models: ServingSet) -> ServingSet:
        """Serve ``models`` from now on; returns the set it replaces. Calls that took the old
        set keep it to their end (an attribute swap is atomic)."""
        old, self._models = self._models, models
        return old

    @property
    def open_streams(self) -> int:
        return self._streams

    # the registry of the models served now: decoding and ListModels read it
    @property
    def _registry(self) -> ModelRegistry:
        return self._models.registry

    def mark_ready(self) -> None:
        self._ready.set()

    @property
    def ready(self) -> bool:
        return self._ready.is_set()

    def start_draining(self) -> None:
        """New compute calls get UNAVAILABLE; open streams finish their queries and end."""
        self._draining.set()

    def _check_serving(self) -> None:
        if self._draining.is_set():
            raise Unavailable("the server is draining; retry on another replica")
        if not self._ready.is_set():
            raise Unavailable("the server is starting (warming up its models); retry shortly")

    # ------------------------------------------------------------------ plumbing
    def _handle(self, method: str, context: grpc.ServicerContext, request: Any, fn: Callable[[], T]) -> T:
        """Run ``fn`` (which answers ``request``), translating its errors into the call's
        status, and count it."""
        start, code = time.perf_counter(), "OK"
        try:
            if isinstance(request, MalformedMessage):
                raise InvalidArgument(request.describe("request"))
            return fn()
        except ServiceError as exc:
            code = exc.code
            context.abort(grpc.StatusCode[exc.code], _truncated(exc.message))
        except Exception:
            code = "INTERNAL"
            logger.exception("%s failed", method)
            context.abort(grpc.StatusCode.INTERNAL, "internal error; see the server's log")
        finally:
            self._metrics.observe_request(method, code, time.perf_counter() - start)
        raise AssertionError("unreachable: context.abort raises")

    def _submit(
        self,
        models: ServingSet,
        model_id: str,
        work: Any,
        context: grpc.ServicerContext,
        *,
        inline: bool = False,
    ) -> tuple[Future, float | None]:
        remaining = _time_remaining(context)
        if remaining is not None and remaining <= 0:
            raise DeadlineExceeded("the call's deadline passed before compute started")
        deadline = None if remaining is None else time.monotonic() + remaining
        batcher = models.batchers[model_id]
        return batcher.submit(work, deadline, inline=inline, is_active=context.is_active), remaining

    def _compute(self, models: ServingSet, model_id: str, work: Any, context: grpc.ServicerContext) -> Any:
        # a unary call's thread would only wait: it computes the pass itself when the
        # model's batcher is idle (a stream's reader must go on reading instead)
        future, remaining = self._submit(models, model_id, work, context, inline=True)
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
        def handle() -> pb.ListModelsResponse:
            registry = self._registry
            return pb.ListModelsResponse(
                models=[codec.model_message(m) for m in registry.values()],
                default_model_id=registry.default_id,
            )

        return self._handle("ListModels", context, request, handle)

    def GetModel(self, request: pb.GetModelRequest, context: grpc.ServicerContext) -> pb.GetModelResponse:
        return self._handle(
            "GetModel",
            context,
            request,
            lambda: pb.GetModelResponse(model=codec.model_message(self._registry.resolve(request.model_id))),
        )

    def Distance(self, request: pb.DistanceRequest, context: grpc.ServicerContext) -> pb.DistanceResponse:
        def handle() -> pb.DistanceResponse:
            self._check_serving()
            models = self._models
            if request.scene_id:
                model, work, clamped = scene_service.decode_scene_distance(
                    request, models.registry, self._limits, self.scenes, _owner(context))
                query = codec.DistanceQuery(model, work, clamped)
            else:
                query = codec.decode_distance(request, models.registry, self._limits)
            return codec.encode_distance(query, self._compute(models, query.model.id, query.work, context))

        return self._handle("Distance", context, request, handle)

    def CheckCollision(
        self, request: pb.CheckCollisionRequest, context: grpc.ServicerContext
    ) -> pb.CheckCollisionResponse:
        def handle() -> pb.CheckCollisionResponse:
            self._check_serving()
            models = self._models
            if request.scene_id or request.stop_at_first_collision:
                scene_query = scene_service.decode_scene_collision(
                    request, models.registry, self._limits, self.scenes, _owner(context))
                result = scene_service.check_collision(
                    scene_query, lambda work: self._compute(models, scene_query.model.id, work, context))
                return codec.encode_collision(scene_query, result)
            query = codec.decode_collision(request, models.registry, self._limits)
            return codec.encode_collision(query, self._compute(models, query.model.id, query.work, context))

        return self._handle("CheckCollision", context, request, handle)

    def RegisterScene(
        self, request: spb.RegisterSceneRequest, context: grpc.ServicerContext
    ) -> spb.RegisterSceneResponse:
        def handle() -> spb.RegisterSceneResponse:
            self._check_serving()
            owner = _owner(context)
            return scene_service.register_scene(request, self._registry, self.scenes, owner)

        return self._handle("RegisterScene", context, request, handle)

    def UpdateScene(
        self, request: spb.UpdateSceneRequest, context: grpc.ServicerContext
    ) -> spb.UpdateSceneResponse:
        def handle() -> spb.UpdateSceneResponse:
            self._check_serving()
            owner = _owner(context)
            return scene_service.update_scene(request, self._registry, self.scenes, owner)

        return self._handle("UpdateScene", context, request, handle)

    def DeleteScene(
        self, request: spb.DeleteSceneRequest, context: grpc.ServicerContext
    ) -> spb.DeleteSceneResponse:
        return self._handle(
            "DeleteScene", context, request,
            lambda: scene_service.delete_scene(request, self.scenes, _owner(context)),
        )

    def ForwardKinematics(
        self, request: kpb.ForwardKinematicsRequest, context: grpc.ServicerContext
    ) -> kpb.ForwardKinematicsResponse:
        return self._handle(
            "ForwardKinematics",
            context,
            request,
            lambda: kinematics.forward_kinematics(request, self._registry, self._limits),
        )

    # ------------------------------------------------------------------ streaming
    def StreamDistance(
        self, request_iterator: Iterator[pb.StreamDistanceRequest], context: grpc.ServicerContext
    ) -> Iterator[pb.StreamDistanceResponse]:
        try:
            self._check_serving()
            self._open_stream()
        except ServiceError as exc:
            self._metrics.observe_request("StreamDistance", exc.code, 0.0)
            context.abort(grpc.StatusCode[exc.code], exc.message)
        try:
            stream = _Stream(self, context)
            reader = threading.Thread(
                target=stream.read, args=(request_iterator,), name="stream-reader", daemon=True
            )
            reader.start()
            yield from stream.responses()
        finally:
            with self._streams_lock:
                self._streams -= 1

    def _open_stream(self) -> None:
        """Take a stream slot: each open stream holds one of gRPC's handler threads for its
        whole life, so they are bounded below the thread count and never starve unary calls
        and health checks."""
        with self._streams_lock:
            if self._streams >= self._max_streams:
                raise ResourceExhausted(
                    f"{self._streams} StreamDistance calls are open, the server's limit "
                    f"(--max-streams {self._max_streams}); close idle streams, share one per "
                    "client, or use the unary methods"
                )
            self._streams += 1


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
        self._half_closed = False  # the client ended its requests (not the drain, not an error)
        self._pending: set[Future] = set()

    def read(self, requests: Iterator[pb.StreamDistanceRequest]) -> None:
        try:
            for request in requests:
                with self._lock:
                    if self._closed:  # not taken in: the client sends it again elsewhere
                        break
                    self._received += 1
                self._start(request)
            else:
                self._half_closed = True
        except Exception:  # the call ended (cancelled, deadline): its iterator raises
            logger.debug("stream reader stopped", exc_info=True)
        finally:
            self._answers.put(_READER_DONE)

    def _start(self, request: pb.StreamDistanceRequest) -> None:
        t0, servicer = time.perf_counter(), self._servicer
        if isinstance(request, MalformedMessage):  # answered, with no request_id to echo
            self._answers.put(("", None, None, InvalidArgument(request.describe("query")), t0))
            return
        kind, models = request.WhichOneof("query"), servicer.models
        try:
            owner = _owner(self._context)
            if kind == "distance" and request.distance.scene_id:
                model, work, clamped = scene_service.decode_scene_distance(
                    request.distance, models.registry, servicer._limits, servicer.scenes, owner, "distance.")
                query: Any = codec.DistanceQuery(model, work, clamped)
            elif kind == "distance":
                query = codec.decode_distance(
                    request.distance, models.registry, servicer._limits, "distance."
                )
            elif kind == "check_collision" and (
                request.check_collision.scene_id or request.check_collision.stop_at_first_collision
            ):
                query = scene_service.decode_scene_collision(
                    request.check_collision, models.registry, servicer._limits, servicer.scenes, owner,
                    "check_collision.")
            elif kind == "check_collision":
                query = codec.decode_collision(
                    request.check_collision, models.registry, servicer._limits, "check_collision."
                )
            else:
                raise InvalidArgument("query: exactly one of distance or check_collision must be set")
            future, _ = servicer._submit(models, query.model.id, query.work, self._context)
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
            if closed and not self._half_closed:
                # every query taken in is answered; any the client sent after the drain began
                # was not taken in, and UNAVAILABLE tells the SDK to send those again elsewhere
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
            response.error.code = grpc.StatusCode[code].value[0]
            response.error.message = _truncated(exc.message)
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
