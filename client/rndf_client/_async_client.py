"""The asyncio client, `AsyncDistanceClient` (grpc.aio), and its stream `AsyncDistanceStream`.

Same arguments, shapes, results and errors as the blocking `DistanceClient`;
only the waiting differs. Create and use it inside one running event loop.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator, Callable
from types import TracebackType
from typing import Any, TypeVar

import grpc
import grpc.aio
import numpy.typing as npt

from rndf_client import _messages
from rndf_client._base import BaseClient, StreamDispatcher, StreamReopening
from rndf_client._errors import Cancelled, Internal, ProtocolError, RndfError, error_from_rpc
from rndf_client._gen.rndf.v1 import rndf_service_pb2, rndf_service_pb2_grpc
from rndf_client._messages import StreamQuery
from rndf_client._requests import CollisionOptions, DistanceOptions
from rndf_client._results import CollisionResult, DistanceResult, ModelInfo, ModelList, PointMode
from rndf_client.kinematics import KinematicsResult, build_forward_kinematics, parse_forward_kinematics

__all__ = ["AsyncDistanceClient", "AsyncDistanceStream"]

logger = logging.getLogger(__name__)

ResultT = TypeVar("ResultT")


class AsyncDistanceClient(BaseClient[grpc.aio.Channel]):
    """asyncio client of an rndf server; see `DistanceClient` for every method::

        async with AsyncDistanceClient("localhost:50051") as client:
            result = await client.distance(q, points, mode="paired")

    Concurrent calls from many tasks share the client's connections. See
    `BaseClient` for the constructor's arguments.
    """

    def _open_channel(
        self, target: str, credentials: grpc.ChannelCredentials | None, options: list[tuple[str, Any]]
    ) -> grpc.aio.Channel:
        if credentials is None:
            return grpc.aio.insecure_channel(target, options=options)
        return grpc.aio.secure_channel(target, credentials, options=options)

    async def close(self) -> None:
        """Close the channel; calls in flight are cancelled."""
        await self._channel.close()

    async def __aenter__(self) -> AsyncDistanceClient:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    async def _call(self, method: str, request: Any, timeout: float | None) -> Any:
        """One unary call (gRPC retries UNAVAILABLE within its deadline), errors translated."""
        stub_method = getattr(self._stub, method)
        try:
            return await stub_method(request, timeout=self._call_timeout(timeout), metadata=self._metadata)
        except grpc.RpcError as exc:
            raise error_from_rpc(exc) from exc

    async def list_models(self, *, timeout: float | None = None) -> ModelList:
        """As `DistanceClient.list_models`."""
        response = await self._call("ListModels", rndf_service_pb2.ListModelsRequest(), timeout)
        return _messages.parse_models(response)

    async def get_model(self, model_id: str | None = None, *, timeout: float | None = None) -> ModelInfo:
        """As `DistanceClient.get_model`."""
        request = rndf_service_pb2.GetModelRequest(model_id=model_id or self.model_id or "")
        return _messages.parse_model((await self._call("GetModel", request, timeout)).model)

    async def distance(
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
        """As `DistanceClient.distance`: q ``(B, m)`` or ``(m,)``, points ``(B, 3)``/``(N, 3)``/``(3,)``."""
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
        return query.parse(await self._call("Distance", query.request, timeout))

    async def check_collision(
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
        """As `DistanceClient.check_collision`: q ``(B, m)`` or ``(m,)``, obstacles ``(N, 3)``."""
        options = CollisionOptions(
            safety_margin=safety_margin,
            link_collided=link_collided,
            strict_joint_limits=strict_joint_limits,
            model_id=model_id,
        )
        query = self._collision_query(q, obstacle_points, options)
        return query.parse(await self._call("CheckCollision", query.request, timeout))

    async def forward_kinematics(
        self,
        q: npt.ArrayLike,
        *,
        jacobian: bool = False,
        model_id: str | None = None,
        timeout: float | None = None,
    ) -> KinematicsResult:
        """As `DistanceClient.forward_kinematics`."""
        request, plan = build_forward_kinematics(q, jacobian=jacobian, model_id=model_id or self.model_id)
        return parse_forward_kinematics(await self._call("ForwardKinematics", request, timeout), plan)

    def stream(self, *, model_id: str | None = None, timeout: float | None = None) -> AsyncDistanceStream:
        """Open an `AsyncDistanceStream` (call from a coroutine); arguments as `DistanceClient.stream`."""
        return AsyncDistanceStream(self, self._stub, model_id=model_id, timeout=timeout)


class AsyncDistanceStream:
    """Queries over one StreamDistance call; each returns an ``asyncio.Future`` to await.

    The query is sent when the method returns, so several can be in flight
    before the first is awaited::

        async with client.stream() as stream:
            futures = [stream.distance(q, points) for q in batch]
            results = await asyncio.gather(*futures)

    Matching, reopening (after UNAVAILABLE, or OK before the stream was done),
    failures and closing as `DistanceStream`.
    """

    def __init__(
        self,
        client: AsyncDistanceClient,
        stub: rndf_service_pb2_grpc.RndfServiceStub,
        *,
        model_id: str | None,
        timeout: float | None,
    ) -> None:
        self._client = client
        self._model_id = model_id
        self._dispatcher = StreamDispatcher()
        self._reopening = StreamReopening(client, self._dispatcher, timeout)
        self._closed = False
        self._cancelled = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        self._call, self._requests = self._open(stub, [])
        self._reader = self._loop.create_task(self._read())

    def _open(
        self,
        stub: rndf_service_pb2_grpc.RndfServiceStub,
        resend: list[rndf_service_pb2.StreamDistanceRequest],
    ) -> tuple[Any, asyncio.Queue[rndf_service_pb2.StreamDistanceRequest | None]]:
        """A new call whose request queue starts with ``resend`` (half-closed after them if
        the stream is closed already)."""
        requests: asyncio.Queue[rndf_service_pb2.StreamDistanceRequest | None] = asyncio.Queue()
        for request in resend:
            requests.put_nowait(request)
        if self._closed:
            requests.put_nowait(None)
        timeout = self._reopening.call_timeout()
        call = stub.StreamDistance(_drain(requests), timeout=timeout, metadata=self._client._metadata)
        return call, requests

    async def _read(self) -> None:
        """Reader task: resolve futures as answers arrive; reopen the call after an
        UNAVAILABLE, or an OK before the stream was done, while retries allow, else fail
        what is pending when the call ends."""
        while True:
            call, requests = self._call, self._requests
            error: grpc.RpcError | None = None
            try:
                async for response in call:
                    if not self._dispatcher.resolve(response):
                        logger.warning(
                            "ignored a stream answer for unknown request_id %r", response.request_id
                        )
            except grpc.RpcError as exc:
                error = exc
            except asyncio.CancelledError:  # the call (or this task) was cancelled
                self._dispatcher.fail_all(lambda: Cancelled("the stream was cancelled"))
                raise
            requests.put_nowait(None)  # lets gRPC's request-sending task of that call finish
            if error is None and self._closed and not self._dispatcher.pending:  # done
                self._dispatcher.fail_all(lambda: ProtocolError("the stream is closed"))
                return
            # a status grpc.aio lost (see _stream_error) may well have been UNAVAILABLE
            lost = error is not None and _lost_status(error)
            wait = None if self._cancelled.is_set() else self._reopening.wait(error, retryable=lost)
            if wait is None:
                self._dispatcher.fail_all(_failure(error))
                return
            try:
                await asyncio.wait_for(self._cancelled.wait(), wait)
                self._dispatcher.fail_all(lambda: Cancelled("the stream was cancelled"))
                return
            except asyncio.TimeoutError:  # waited the backoff out: reopen
                pass
            resend = self._dispatcher.unanswered()
            if self._closed and not resend:  # nothing left to ask
                self._dispatcher.fail_all(lambda: ProtocolError("the stream is closed"))
                return
            self._call, self._requests = self._open(self._client._stub, resend)

    def _submit(self, query: StreamQuery[ResultT]) -> asyncio.Future[ResultT]:
        if self._closed:
            raise RuntimeError("the stream is closed")
        future: asyncio.Future[ResultT] = self._loop.create_future()
        request = self._dispatcher.add(future, query)
        if request is not None:  # else the stream is over and the future failed already
            self._requests.put_nowait(request)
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
    ) -> asyncio.Future[DistanceResult]:
        """Send a distance query now; await the returned future for its `DistanceResult`."""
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
    ) -> asyncio.Future[CollisionResult]:
        """Send a collision query now; await the returned future for its `CollisionResult`."""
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

    async def close(self, timeout: float | None = None) -> None:
        """Half-close: wait (up to ``timeout`` s) for answers in flight, then end the call."""
        if not self._closed:
            self._closed = True
            self._requests.put_nowait(None)
        _, still_running = await asyncio.wait({self._reader}, timeout=timeout)
        if still_running:
            await self.cancel()

    async def cancel(self) -> None:
        """End the call now; pending queries fail with `Cancelled`."""
        self._closed = True
        self._cancelled.set()
        self._call.cancel()
        await asyncio.wait({self._reader})

    async def __aenter__(self) -> AsyncDistanceStream:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            await self.close()
        else:
            await self.cancel()


def _failure(error: grpc.RpcError | None) -> Callable[[], RndfError]:
    """What the queries of a stream that gave up fail with: the call's error, or for a
    call that ended with OK, that it ended before answering them."""
    if error is None:
        return lambda: ProtocolError("the stream ended before answering this query")
    return lambda: _stream_error(error)


def _stream_error(exc: grpc.RpcError) -> RndfError:
    """Translate the error that ended a stream, explaining grpc.aio's lost-status case.

    When the server ends a stream (e.g. UNAUTHENTICATED at its start) while a
    query is being written, grpc.aio replaces the server's status with
    INTERNAL "Internal error from Core" (grpc/grpc#36066, open in grpcio 1.86).
    The real status cannot be recovered; say so instead of blaming the server.
    """
    error = error_from_rpc(exc)
    if _lost_status(exc):
        error = Internal(
            f"{error.details}: the server ended the stream while a query was being sent, and grpc.aio "
            "lost the server's status (grpc/grpc#36066); the sync DistanceStream reports it"
        )
        error.__cause__ = exc
    return error


def _lost_status(exc: grpc.RpcError) -> bool:
    """grpc.aio's INTERNAL "Internal error from Core" in place of the server's status
    (grpc/grpc#36066)."""
    code = exc.code() if callable(getattr(exc, "code", None)) else None
    debug = exc.debug_error_string() if callable(getattr(exc, "debug_error_string", None)) else ""
    return code == grpc.StatusCode.INTERNAL and "execute_batch" in debug


async def _drain(
    requests: asyncio.Queue[rndf_service_pb2.StreamDistanceRequest | None],
) -> AsyncIterator[rndf_service_pb2.StreamDistanceRequest]:
    """A call's request iterator: the queue's requests until its None."""
    while (request := await requests.get()) is not None:
        yield request
