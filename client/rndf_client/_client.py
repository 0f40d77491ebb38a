"""The blocking client, `DistanceClient`, and its streaming session `DistanceStream`."""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from types import TracebackType
from typing import Any, TypeVar

import grpc
import numpy.typing as npt

from rndf_client import _messages
from rndf_client._base import BaseClient, StreamDispatcher, StreamReopening
from rndf_client._errors import Cancelled, ProtocolError, RndfError, error_from_rpc
from rndf_client._gen.rndf.v1 import rndf_service_pb2, rndf_service_pb2_grpc
from rndf_client._messages import StreamQuery
from rndf_client._requests import CollisionOptions, DistanceOptions
from rndf_client._results import CollisionResult, DistanceResult, ModelInfo, ModelList, PointMode
from rndf_client.kinematics import KinematicsResult, build_forward_kinematics, parse_forward_kinematics

__all__ = ["DistanceClient", "DistanceStream"]

logger = logging.getLogger(__name__)

ResultT = TypeVar("ResultT")


class DistanceClient(BaseClient[grpc.Channel]):
    """Blocking client of an rndf server: numpy in, numpy out.

    Thread-safe; share one client across threads (each call is multiplexed on
    the same connections). Close it, or use it as a context manager::

        with DistanceClient("localhost:50051") as client:
            result = client.distance(q, points, mode="paired")  # q (B, m), points (B, 3)
            result.d                                  # (B, L) metres

    Failed calls raise a subclass of `RndfError` chosen by the status code;
    bad arguments raise ``ValueError``/``TypeError`` before anything is sent.
    See `BaseClient` for the constructor's arguments.
    """

    def _open_channel(
        self, target: str, credentials: grpc.ChannelCredentials | None, options: list[tuple[str, Any]]
    ) -> grpc.Channel:
        if credentials is None:
            return grpc.insecure_channel(target, options=options)
        return grpc.secure_channel(target, credentials, options=options)

    def close(self) -> None:
        """Close the channel; calls in flight are cancelled."""
        self._channel.close()

    def __enter__(self) -> DistanceClient:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _call(self, method: str, request: Any, timeout: float | None) -> Any:
        """One unary call (gRPC retries UNAVAILABLE within its deadline), errors translated."""
        stub_method = getattr(self._stub, method)
        try:
            return stub_method(request, timeout=self._call_timeout(timeout), metadata=self._metadata)
        except grpc.RpcError as exc:
            raise error_from_rpc(exc) from exc

    # --- methods ------------------------------------------------------------------------------

    def list_models(self, *, timeout: float | None = None) -> ModelList:
        """Every model the server has loaded, ordered by id, and the default model's id."""
        response = self._call("ListModels", rndf_service_pb2.ListModelsRequest(), timeout)
        return _messages.parse_models(response)

    def get_model(self, model_id: str | None = None, *, timeout: float | None = None) -> ModelInfo:
        """One model's description; None means the client's, else the server's, default.

        Raises:
            NotFound: no model with this id.
        """
        request = rndf_service_pb2.GetModelRequest(model_id=model_id or self.model_id or "")
        return _messages.parse_model(self._call("GetModel", request, timeout).model)

    def distance(
        self,
        q: npt.ArrayLike,
        points: npt.ArrayLike,
        *,
        mode: PointMode | None = None,
        jacobian: bool = False,
        point_gradient: bool = False,
        min_over_links: bool = False,
        smooth_min_temperature: float = 0.0,
        strict_joint_limits: bool = False,
        model_id: str | None = None,
        timeout: float | None = None,
    ) -> DistanceResult:
        """Signed distances from every link of the robot at ``q`` to ``points``.

        Args:
            q: joint configurations, ``(B, m)``, or ``(m,)`` for one (then the
                B axis is dropped from every output). Radians / metres in the
                model's joint order (``ModelInfo.joint_names``). Any real dtype;
                sent as float32.
            points: metres in the robot's base frame. Paired mode: ``(B, 3)``,
                point b evaluated at configuration b. Cloud mode: ``(N, 3)``,
                every point at every configuration. ``(3,)`` is one point (in
                cloud mode the N axis is then dropped from every output).
            mode: ``"paired"`` or ``"cloud"``. None infers it only where the
                shapes allow one reading: one configuration and one point (paired),
                one configuration or one point (cloud); with several of each it
                raises ValueError: pass the mode.
            jacobian: also return dd/dq.
            point_gradient: also return dd/dp.
            min_over_links: return only the minimum over links and its link index.
            smooth_min_temperature: with ``min_over_links``, a temperature T > 0
                (metres) returns the smooth minimum -T log sum_l exp(-d_l / T) and its
                gradient (softmax-weighted over the links) instead of the hard one,
                for gradient-based optimisers; never farther than the hard minimum,
                at most T log L closer. ``closest_link`` stays the hard minimum's.
            strict_joint_limits: have the server reject (INVALID_ARGUMENT)
                configurations outside the joint limits instead of evaluating them.
            model_id: the model; None means the client's, else the server's, default.
            timeout: deadline in seconds, retries included; None: the client's.

        Returns:
            A `DistanceResult`; with P the leading axes, ``(B,)`` paired or
            ``(B, N)`` cloud: ``d (*P, L)``, ``jacobian (*P, L, m)``,
            ``point_gradient (*P, L, 3)``; with ``min_over_links`` the L axis
            is dropped and ``closest_link (*P,)`` is set.

        Raises:
            ValueError, TypeError: a bad argument (shape, NaN/inf, dtype), before sending.
            InvalidArgument: the server rejected the request (e.g. wrong m).
            NotFound: unknown model. Other `RndfError` subclasses by status.
        """
        options = DistanceOptions(
            mode=mode,
            jacobian=jacobian,
            point_gradient=point_gradient,
            min_over_links=min_over_links,
            smooth_min_temperature=smooth_min_temperature,
            strict_joint_limits=strict_joint_limits,
            model_id=model_id,
        )
        query = self._distance_query(q, points, options)
        return query.parse(self._call("Distance", query.request, timeout))

    def check_collision(
        self,
        q: npt.ArrayLike,
        obstacle_points: npt.ArrayLike,
        *,
        safety_margin: float = 0.0,
        link_collided: bool = False,
        strict_joint_limits: bool = False,
        model_id: str | None = None,
        timeout: float | None = None,
    ) -> CollisionResult:
        """Whether the robot at each configuration comes within ``safety_margin`` of the obstacles.

        Args:
            q: ``(B, m)``, or ``(m,)`` for one configuration (outputs are then scalars).
            obstacle_points: ``(N, 3)`` metres in the base frame (N may be 0), or ``(3,)``.
            safety_margin: clearance in metres, >= 0; a configuration collides
                when its minimum signed distance is strictly less.
            link_collided: also return which links collide, ``(B, L)``.
            strict_joint_limits, model_id, timeout: as for `distance`.

        Returns:
            A `CollisionResult` with ``collided``, ``min_distance``, ``closest_link``
            and ``closest_point``, each ``(B,)``.
        """
        options = CollisionOptions(
            safety_margin=safety_margin,
            link_collided=link_collided,
            strict_joint_limits=strict_joint_limits,
            model_id=model_id,
        )
        query = self._collision_query(q, obstacle_points, options)
        return query.parse(self._call("CheckCollision", query.request, timeout))

    def forward_kinematics(
        self,
        q: npt.ArrayLike,
        *,
        jacobian: bool = False,
        model_id: str | None = None,
        timeout: float | None = None,
    ) -> KinematicsResult:
        """Poses of every link of the model's robot at ``q``, and their geometric Jacobians.

        Args:
            q: ``(B, m)`` configurations, or ``(m,)`` for one (the B axis is then dropped).
            jacobian: also return the geometric Jacobians ``(B, L, 6, m)``.
            model_id, timeout: as for `distance`.

        Returns:
            A `KinematicsResult`: ``link_poses (B, L, 4, 4)`` (link frame -> base frame),
            ``jacobian (B, L, 6, m)`` (linear rows, then angular, base frame) when asked.
        """
        request, plan = build_forward_kinematics(q, jacobian=jacobian, model_id=model_id or self.model_id)
        return parse_forward_kinematics(self._call("ForwardKinematics", request, timeout), plan)

    def stream(self, *, model_id: str | None = None, timeout: float | None = None) -> DistanceStream:
        """Open a `DistanceStream`: many queries over one long-lived call.

        Args:
            model_id: default model of the stream's queries.
            timeout: deadline of the whole stream in seconds; None (the default)
                for none, since a planner may keep a stream open for long.
                Bound single queries with ``future.result(timeout=...)``.
        """
        return DistanceStream(self, self._stub, model_id=model_id, timeout=timeout)


class DistanceStream:
    """Queries over one StreamDistance call; each returns a ``concurrent.futures.Future``.

    For planners that query in a loop: no per-call setup, and many queries can be
    in flight at once. Answers may arrive in any order and are matched to their
    queries by request_id. A failed query fails only its future (with an
    `RndfError`)::

        with client.stream() as stream:
            futures = [stream.distance(q, points) for q in batch]
            results = [f.result() for f in futures]

    When the call ends with UNAVAILABLE (the server closing a connection at its
    ``max_connection_age``, a server draining for a restart, a lost connection),
    or with OK while queries are unanswered or before the stream was closed,
    the stream opens a new call (which round_robin puts on a server that is up) and sends the
    unanswered queries again: the client's retry policy, its attempts counted
    since the last answer, and the stream's deadline bound this. Any other
    failure of the whole call (UNAUTHENTICATED, the stream's deadline) fails
    every pending and later query.

    Leaving the block half-closes the stream and waits for the answers still
    in flight; leaving it with an exception cancels them.
    """

    def __init__(
        self,
        client: DistanceClient,
        stub: rndf_service_pb2_grpc.RndfServiceStub,
        *,
        model_id: str | None,
        timeout: float | None,
    ) -> None:
        self._client = client
        self._model_id = model_id
        self._dispatcher = StreamDispatcher()
        self._reopening = StreamReopening(client, self._dispatcher, timeout)
        self._lock = threading.Lock()  # a query is registered and queued as one step, never amid a reopen
        self._closed = False  # half-closed: no more queries
        self._cancelled = threading.Event()
        self._call, self._requests = self._open(stub, [])
        self._reader = threading.Thread(target=self._read, name="rndf-stream-reader", daemon=True)
        self._reader.start()

    def _open(
        self,
        stub: rndf_service_pb2_grpc.RndfServiceStub,
        resend: list[rndf_service_pb2.StreamDistanceRequest],
    ) -> tuple[Any, queue.SimpleQueue[rndf_service_pb2.StreamDistanceRequest | None]]:
        """A new call whose request queue starts with ``resend`` (half-closed after them if
        the stream is closed already)."""
        requests: queue.SimpleQueue[rndf_service_pb2.StreamDistanceRequest | None] = queue.SimpleQueue()
        for request in resend:
            requests.put(request)
        if self._closed:
            requests.put(None)
        timeout = self._reopening.call_timeout()
        call = stub.StreamDistance(_drain(requests), timeout=timeout, metadata=self._client._metadata)
        return call, requests

    def _read(self) -> None:
        """Reader thread: resolve futures as answers arrive; reopen the call after an
        UNAVAILABLE, or an OK before the stream was done, while retries allow, else fail
        what is pending when the call ends."""
        while True:
            call, requests = self._call, self._requests
            error: grpc.RpcError | None = None
            try:
                for response in call:
                    if not self._dispatcher.resolve(response):
                        logger.warning(
                            "ignored a stream answer for unknown request_id %r", response.request_id
                        )
            except grpc.RpcError as exc:
                error = exc
            requests.put(None)  # lets gRPC's request-sending thread of that call finish
            with self._lock:
                if error is None and self._closed and not self._dispatcher.pending:  # done
                    self._dispatcher.fail_all(lambda: ProtocolError("the stream is closed"))
                    return
            wait = None if self._cancelled.is_set() else self._reopening.wait(error)
            if wait is None:
                self._dispatcher.fail_all(_failure(error))
                return
            if self._cancelled.wait(wait):
                self._dispatcher.fail_all(lambda: Cancelled("the stream was cancelled"))
                return
            with self._lock:
                resend = self._dispatcher.unanswered()
                if self._closed and not resend:  # nothing left to ask
                    self._dispatcher.fail_all(lambda: ProtocolError("the stream is closed"))
                    return
                self._call, self._requests = self._open(self._client._stub, resend)

    def _submit(self, query: StreamQuery[ResultT]) -> Future[ResultT]:
        future: Future[ResultT] = Future()
        future.set_running_or_notify_cancel()  # cannot be cancelled once sent
        with self._lock:
            if self._closed:
                raise RuntimeError("the stream is closed")
            request = self._dispatcher.add(future, query)
            if request is not None:  # else the stream is over and the future failed already
                self._requests.put(request)
        return future

    def distance(
        self,
        q: npt.ArrayLike,
        points: npt.ArrayLike,
        *,
        mode: PointMode | None = None,
        jacobian: bool = False,
        point_gradient: bool = False,
        min_over_links: bool = False,
        smooth_min_temperature: float = 0.0,
        strict_joint_limits: bool = False,
        model_id: str | None = None,
    ) -> Future[DistanceResult]:
        """Send a distance query; arguments, shapes and result as `DistanceClient.distance`.

        Raises ValueError/TypeError at once for bad arguments; the future
        raises an `RndfError` if the query or the stream fails.
        """
        options = DistanceOptions(
            mode=mode,
            jacobian=jacobian,
            point_gradient=point_gradient,
            min_over_links=min_over_links,
            smooth_min_temperature=smooth_min_temperature,
            strict_joint_limits=strict_joint_limits,
            model_id=model_id,
        )
        query = self._client._distance_query(q, points, options.with_default_model(self._model_id))
        return self._submit(query)

    def check_collision(
        self,
        q: npt.ArrayLike,
        obstacle_points: npt.ArrayLike,
        *,
        safety_margin: float = 0.0,
        link_collided: bool = False,
        strict_joint_limits: bool = False,
        model_id: str | None = None,
    ) -> Future[CollisionResult]:
        """Send a collision query; arguments and result as `DistanceClient.check_collision`."""
        options = CollisionOptions(
            safety_margin=safety_margin,
            link_collided=link_collided,
            strict_joint_limits=strict_joint_limits,
            model_id=model_id,
        )
        query = self._client._collision_query(q, obstacle_points, options.with_default_model(self._model_id))
        return self._submit(query)

    @property
    def pending(self) -> int:
        """Queries sent and not answered yet."""
        return self._dispatcher.pending

    def close(self, timeout: float | None = None) -> None:
        """Half-close: wait (up to ``timeout`` s) for answers in flight, then end the call.

        Queries still unanswered after ``timeout`` are cancelled.
        """
        with self._lock:
            if not self._closed:
                self._closed = True
                self._requests.put(None)
        self._reader.join(timeout)
        if self._reader.is_alive():
            self.cancel()

    def cancel(self) -> None:
        """End the call now; pending queries fail with `Cancelled`."""
        with self._lock:
            self._closed = True
            self._cancelled.set()
            call = self._call
        call.cancel()
        self._reader.join()

    def __enter__(self) -> DistanceStream:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.cancel()


def _failure(error: grpc.RpcError | None) -> Callable[[], RndfError]:
    """What the queries of a stream that gave up fail with: the call's error, or for a
    call that ended with OK, that it ended before answering them."""
    if error is None:
        return lambda: ProtocolError("the stream ended before answering this query")
    return lambda: error_from_rpc(error)


def _drain(
    requests: queue.SimpleQueue[rndf_service_pb2.StreamDistanceRequest | None],
) -> Iterator[rndf_service_pb2.StreamDistanceRequest]:
    """A call's request iterator: the queue's requests until its None."""
    while (request := requests.get()) is not None:
        yield request
