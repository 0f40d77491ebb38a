"""An in-process fake rndf server, for testing code that uses the client without a model.

The fake robot's links are spheres whose centres move linearly with q:
``centre_l(q) = base_l + A_l @ q`` and ``d_l(q, p) = |p - centre_l(q)| - radius_l``,
so distances, dd/dq and dd/dp are exact and cheap (`FakeRobot.evaluate` is the
float64 reference). The service speaks the whole rndf.v1 contract, checks
requests with the server's own validation (`rndf_client.wire`), and can be told to fail
or stall::

    with FakeRndfServer() as server:
        server.service.fail(grpc.StatusCode.UNAVAILABLE, times=2)
        with DistanceClient(server.address) as client:
            client.distance(np.zeros(3), [0.5, 0.0, 0.5])   # retried, then answered

Not a model of any real robot; imports only grpc and numpy.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent import futures
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, NoReturn

import grpc
import numpy as np

from rndf_client import wire
from rndf_client._gen.rndf.v1 import model_pb2, rndf_service_pb2, rndf_service_pb2_grpc, scene_pb2, tensor_pb2
from rndf_client.wire import encode

__all__ = ["CallRecord", "FakeRndfServer", "FakeRndfService", "FakeRobot"]

_F32, _I32, _BOOL = tensor_pb2.DATA_TYPE_FLOAT32, tensor_pb2.DATA_TYPE_INT32, tensor_pb2.DATA_TYPE_BOOL


@dataclass(frozen=True)
class FakeRobot:
    """Spheres around fake links, moving linearly with q.

    Attributes:
        joint_names: m names; joints are revolute with limits ``lower``/``upper``.
        link_names: L names.
        base: float64 ``(L, 3)`` sphere centres at q = 0, metres.
        motion: float64 ``(L, 3, m)`` d(centre)/dq.
        radius: float64 ``(L,)`` metres.
        lower, upper: float64 ``(m,)`` joint limits, radians.
        training_margin: the joint range it "was trained on" is the limits widened by
            this fraction of each range (split over both ends), as a real model's
            sampler records; beyond it the fake refuses q as the real server does.
    """

    joint_names: tuple[str, ...]
    link_names: tuple[str, ...]
    base: np.ndarray
    motion: np.ndarray
    radius: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    training_margin: float = 0.05

    @classmethod
    def make(cls, num_joints: int = 3, num_links: int = 4, seed: int = 0) -> FakeRobot:
        """A reproducible robot of ``num_joints`` joints and ``num_links`` links."""
        rng = np.random.default_rng(seed)
        base = np.stack([np.zeros(num_links), np.zeros(num_links), np.linspace(0.1, 0.8, num_links)], -1)
        return cls(
            joint_names=tuple(f"joint_{i}" for i in range(num_joints)),
            link_names=tuple(f"link_{i}" for i in range(num_links)),
            base=base,
            motion=rng.uniform(-0.2, 0.2, (num_links, 3, num_joints)),
            radius=np.linspace(0.12, 0.05, num_links),
            lower=np.full(num_joints, -2.5),
            upper=np.full(num_joints, 2.5),
        )

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def spec(self) -> wire.ModelSpec:
        """What request validation needs of this robot."""
        pad = 0.5 * self.training_margin * (self.upper - self.lower)
        return wire.ModelSpec(
            n_joints=self.num_joints,
            n_links=len(self.link_names),
            joint_names=self.joint_names,
            lower=self.lower,
            upper=self.upper,
            trained_lower=self.lower - pad,
            trained_upper=self.upper + pad,
        )

    def evaluate(
        self, q: np.ndarray, points: np.ndarray, mode: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distances and derivatives in float64.

        Args:
            q: ``(B, m)``.
            points: ``(B, 3)`` when ``mode == "paired"``, ``(N, 3)`` when ``"cloud"``.

        Returns:
            ``d (*P, L)``, ``dd/dq (*P, L, m)``, ``dd/dp (*P, L, 3)`` with P = (B,)
            paired or (B, N) cloud.
        """
        q = np.asarray(q, dtype=np.float64)
        points = np.asarray(points, dtype=np.float64)
        centres = self.base + np.einsum("lkm,bm->blk", self.motion, q)  # (B, L, 3)
        if mode == "paired":
            offset = points[:, None, :] - centres  # (B, L, 3)
        else:
            offset = points[None, :, None, :] - centres[:, None]  # (B, N, L, 3)
        norm = np.maximum(np.linalg.norm(offset, axis=-1), 1e-12)  # (*P, L)
        grad_p = offset / norm[..., None]  # (*P, L, 3)
        grad_q = -np.einsum("...lk,lkm->...lm", grad_p, self.motion)  # (*P, L, m)
        return norm - self.radius, grad_q, grad_p

    def model(self, model_id: str, version: str) -> model_pb2.Model:
        """This robot as a Model message."""
        spec = self.spec()
        return model_pb2.Model(
            id=model_id,
            version=version,
            architecture="fake-spheres",
            compute_dtype="float64",
            device="cpu",
            robot=model_pb2.Robot(
                name="fake",
                link_names=self.link_names,
                joints=[
                    model_pb2.Joint(
                        name=n, type=model_pb2.JOINT_TYPE_REVOLUTE, lower=lo, upper=hi,
                        trained_lower=tlo, trained_upper=thi,
                    )
                    for n, lo, hi, tlo, thi in zip(
                        self.joint_names, self.lower, self.upper, spec.trained_lower, spec.trained_upper,
                        strict=True,
                    )
                ],
            ),
            accuracy=model_pb2.Accuracy(rmse=0.0, mae=0.0, max_abs_error=0.0, num_samples=1, dataset="exact"),
        )


@dataclass(frozen=True)
class CallRecord:
    """One call the fake received: method name and its invocation metadata."""

    method: str
    metadata: dict[str, str]


class _Abort(Exception):
    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        super().__init__(details)
        self.code, self.details = code, details


def _abort(context: grpc.ServicerContext, failure: _Abort) -> NoReturn:
    """End the call with ``failure``'s status (``context.abort`` raises)."""
    context.abort(failure.code, failure.details)
    raise AssertionError("grpc's context.abort returned")  # it never does


@dataclass
class _Failure:
    code: grpc.StatusCode
    details: str
    method: str | None  # None: any unary method


class FakeRndfService(rndf_service_pb2_grpc.RndfServiceServicer):
    """The rndf.v1 service over a `FakeRobot`, with failure injection and call records.

    Args:
        robot: the robot; `FakeRobot.make()` by default.
        model_id, version: the one model served, also the default model.
        token: if set, every call needs ``authorization: Bearer <token>``.
        delay_s: seconds every unary call sleeps before answering.
        stream_window: StreamDistance answers its queries in groups of this
            many, each group in reverse order (so answers arrive out of order).
        limits: request limits and joint policy, as the real server's flags set them;
            `rndf_client.wire.Limits()` (the server's defaults) by default.
    """

    def __init__(
        self,
        robot: FakeRobot | None = None,
        *,
        model_id: str = "fake",
        version: str = "0.0.1",
        token: str | None = None,
        delay_s: float = 0.0,
        stream_window: int = 1,
        limits: wire.Limits | None = None,
    ) -> None:
        self.robot = FakeRobot.make() if robot is None else robot
        self._spec = self.robot.spec()
        self.limits = wire.Limits() if limits is None else limits
        self.model_id, self.version = model_id, version
        self.token = token
        self.delay_s = delay_s
        self.stream_window = stream_window
        self.calls: list[CallRecord] = []
        self._failures: deque[_Failure] = deque()
        self._stream_cuts: deque[tuple[int, grpc.StatusCode, str]] = deque()
        self._lock = threading.Lock()
        # planning scenes: id -> (points (N, 3) float32, revision); points only (the fake
        # refuses primitives), no lifetime, no owners
        self.scenes: dict[str, tuple[np.ndarray, int]] = {}

    # --- test controls ------------------------------------------------------------------------

    def fail(
        self,
        code: grpc.StatusCode,
        details: str = "injected failure",
        *,
        times: int = 1,
        method: str | None = None,
    ) -> None:
        """Fail the next ``times`` calls of ``method`` (None: any unary method) with ``code``."""
        with self._lock:
            self._failures.extend(_Failure(code, details, method) for _ in range(times))

    def cut_stream(
        self,
        after_queries: int,
        code: grpc.StatusCode = grpc.StatusCode.UNAVAILABLE,
        details: str = "max connection age",
    ) -> None:
        """End the next StreamDistance call with ``code`` when its query number
        ``after_queries + 1`` arrives, as a server closing an old connection does:
        that query, and any the answer window still holds, stay unanswered.
        ``grpc.StatusCode.OK`` ends the call with OK (``details`` unused)."""
        with self._lock:
            self._stream_cuts.append((after_queries, code, details))

    def count(self, method: str) -> int:
        """How many calls of ``method`` arrived (failed ones included)."""
        with self._lock:
            return sum(c.method == method for c in self.calls)

    def reset(self) -> None:
        """Forget calls and pending failures; no delay, answer streams in order."""
        with self._lock:
            self.calls.clear()
            self._failures.clear()
            self._stream_cuts.clear()
        self.delay_s = 0.0
        self.stream_window = 1

    # --- plumbing -----------------------------------------------------------------------------

    def _enter(self, method: str, context: grpc.ServicerContext) -> None:
        """Record the call, then apply auth, injected failures and delay."""
        metadata = {k: v for k, v in context.invocation_metadata() if isinstance(v, str)}
        with self._lock:
            self.calls.append(CallRecord(method, metadata))
            failure = next(
                (
                    f
                    for f in self._failures
                    if f.method == method or (f.method is None and method != "StreamDistance")
                ),
                None,
            )
            if failure is not None:
                self._failures.remove(failure)
        if self.token is not None and metadata.get("authorization") != f"Bearer {self.token}":
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or wrong bearer token")
        if failure is not None:
            context.abort(failure.code, failure.details)
        if self.delay_s and method != "StreamDistance":
            time.sleep(self.delay_s)

    def _model(self, model_id: str, prefix: str = "") -> None:
        if model_id not in ("", self.model_id):
            raise _Abort(
                grpc.StatusCode.NOT_FOUND,
                f"{prefix}model_id: no model {model_id!r}; have [{self.model_id!r}]",
            )

    def _checked(self, check: Any, request: Any, prefix: str) -> Any:
        """``check(request, spec, limits, prefix)`` of rndf_client.wire, its RequestError as
        the status the real server answers."""
        try:
            return check(request, self._spec, self.limits, prefix)
        except wire.RequestError as exc:
            raise _Abort(grpc.StatusCode[exc.code], exc.message) from None

    def _distance(
        self, request: rndf_service_pb2.DistanceRequest, prefix: str = ""
    ) -> rndf_service_pb2.DistanceResponse:
        self._model(request.model_id, prefix)
        if request.scene_id:  # the scene's points as the cloud
            with_points = rndf_service_pb2.DistanceRequest()
            with_points.CopyFrom(request)
            with_points.points.CopyFrom(encode(self._scene_points(request.scene_id, prefix)))
            request = with_points
        inputs: wire.DistanceInputs = self._checked(wire.check_distance, request, prefix)
        q, points, mode = inputs.q, inputs.points, "cloud" if inputs.cloud else "paired"
        d, grad_q, grad_p = self.robot.evaluate(q, points, mode)
        response = rndf_service_pb2.DistanceResponse(
            model_id=self.model_id, model_version=self.version, q_clamped=inputs.q_clamped
        )
        if request.min_over_links and inputs.smooth_min_temperature > 0:  # the smooth minimum
            t = inputs.smooth_min_temperature
            closest = d.argmin(axis=-1)  # (*P,): the hard minimum's link
            scaled = -d / t
            top = scaled.max(axis=-1, keepdims=True)
            weights = np.exp(scaled - top)
            total = weights.sum(axis=-1, keepdims=True)
            d = -t * (np.log(total) + top)[..., 0]
            weights = weights / total  # (*P, L) softmax(-d / T)
            grad_q = (weights[..., None] * grad_q).sum(axis=-2)
            grad_p = (weights[..., None] * grad_p).sum(axis=-2)
            response.closest_link.CopyFrom(encode(closest, dtype=_I32))
        elif request.min_over_links:
            closest = d.argmin(axis=-1)  # (*P,)
            pick = closest[..., None]
            d = np.take_along_axis(d, pick, axis=-1)[..., 0]
            grad_q = np.take_along_axis(grad_q, pick[..., None], axis=-2)[..., 0, :]
            grad_p = np.take_along_axis(grad_p, pick[..., None], axis=-2)[..., 0, :]
            response.closest_link.CopyFrom(encode(closest, dtype=_I32))
        response.distance.CopyFrom(encode(d, dtype=_F32))
        if request.return_jacobian:
            response.jacobian.CopyFrom(encode(grad_q, dtype=_F32))
        if request.return_point_gradient:
            response.point_gradient.CopyFrom(encode(grad_p, dtype=_F32))
        return response

    def _scene_points(self, scene_id: str, prefix: str) -> np.ndarray:
        with self._lock:
            scene = self.scenes.get(scene_id)
        if scene is None:
            raise _Abort(grpc.StatusCode.NOT_FOUND, f"{prefix}scene_id: no scene {scene_id!r}")
        return scene[0]

    def _collision(
        self, request: rndf_service_pb2.CheckCollisionRequest, prefix: str = ""
    ) -> rndf_service_pb2.CheckCollisionResponse:
        self._model(request.model_id, prefix)
        if request.scene_id:  # the scene's points as the obstacles
            with_points = rndf_service_pb2.CheckCollisionRequest()
            with_points.CopyFrom(request)
            with_points.obstacle_points.CopyFrom(encode(self._scene_points(request.scene_id, prefix)))
            request = with_points
        inputs: wire.CollisionInputs = self._checked(wire.check_collision, request, prefix)
        q, obstacles = inputs.q, inputs.obstacles
        b, n, num_links = q.shape[0], obstacles.shape[0], len(self.robot.link_names)
        if n:
            d = self.robot.evaluate(q, obstacles, "cloud")[0]  # (B, N, L)
            flat = d.reshape(b, -1).argmin(axis=1)  # (B,) over (N, L)
            closest_point, closest_link = np.divmod(flat, num_links)
            min_distance = d.reshape(b, -1).min(axis=1, initial=np.inf)
            link_collided = d.min(axis=1) < request.safety_margin  # (B, L)
        else:
            closest_point = closest_link = np.full(b, -1)
            min_distance = np.full(b, np.inf)
            link_collided = np.zeros((b, num_links), dtype=bool)
        hits = np.flatnonzero(min_distance < request.safety_margin)
        checked = int(hits[0]) + 1 if hits.size and request.stop_at_first_collision else b
        if checked < b:  # not evaluated after the first collision, as the server answers
            min_distance = np.where(np.arange(b) < checked, min_distance, np.nan)
            closest_point = np.where(np.arange(b) < checked, closest_point, -1)
            closest_link = np.where(np.arange(b) < checked, closest_link, -1)
            link_collided[checked:] = False
        response = rndf_service_pb2.CheckCollisionResponse(
            model_id=self.model_id,
            model_version=self.version,
            collided=encode(min_distance < request.safety_margin, dtype=_BOOL),
            min_distance=encode(min_distance, dtype=_F32),
            closest_link=encode(closest_link, dtype=_I32),
            closest_point=encode(closest_point, dtype=_I32),
            q_clamped=inputs.q_clamped,
            first_collision=int(hits[0]) if hits.size else -1,
            num_checked=checked,
        )
        if request.return_link_collided:
            response.link_collided.CopyFrom(encode(link_collided, dtype=_BOOL))
        return response

    # --- rndf.v1.RndfService ------------------------------------------------------------------

    def ListModels(
        self, request: rndf_service_pb2.ListModelsRequest, context: grpc.ServicerContext
    ) -> rndf_service_pb2.ListModelsResponse:
        self._enter("ListModels", context)
        return rndf_service_pb2.ListModelsResponse(
            models=[self.robot.model(self.model_id, self.version)], default_model_id=self.model_id
        )

    def GetModel(
        self, request: rndf_service_pb2.GetModelRequest, context: grpc.ServicerContext
    ) -> rndf_service_pb2.GetModelResponse:
        self._enter("GetModel", context)
        try:
            self._model(request.model_id)
        except _Abort as exc:
            _abort(context, exc)
        return rndf_service_pb2.GetModelResponse(model=self.robot.model(self.model_id, self.version))

    def Distance(
        self, request: rndf_service_pb2.DistanceRequest, context: grpc.ServicerContext
    ) -> rndf_service_pb2.DistanceResponse:
        self._enter("Distance", context)
        try:
            return self._distance(request)
        except _Abort as exc:
            _abort(context, exc)

    def CheckCollision(
        self, request: rndf_service_pb2.CheckCollisionRequest, context: grpc.ServicerContext
    ) -> rndf_service_pb2.CheckCollisionResponse:
        self._enter("CheckCollision", context)
        try:
            return self._collision(request)
        except _Abort as exc:
            _abort(context, exc)

    def _scene_request_points(self, request: Any) -> np.ndarray:
        if request.primitives:
            raise _Abort(grpc.StatusCode.UNIMPLEMENTED, "primitives: the fake server stores points only")
        if not request.HasField("points"):
            return np.zeros((0, 3), np.float32)
        try:
            return wire.decode(request.points, expected_shape=("N", 3), name="points", copy=True)
        except wire.ArrayDecodeError as exc:
            raise _Abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc)) from None

    def _scene_info(self, scene_id: str) -> scene_pb2.SceneInfo:
        points, revision = self.scenes[scene_id]
        return scene_pb2.SceneInfo(scene_id=scene_id, model_id=self.model_id, num_points=len(points),
                                   ttl_s=600.0, revision=revision, culled=False)

    def RegisterScene(
        self, request: scene_pb2.RegisterSceneRequest, context: grpc.ServicerContext
    ) -> scene_pb2.RegisterSceneResponse:
        self._enter("RegisterScene", context)
        try:
            self._model(request.model_id)
            points = self._scene_request_points(request)
        except _Abort as exc:
            _abort(context, exc)
        with self._lock:
            scene_id = f"scene-{len(self.scenes) + 1}"
            self.scenes[scene_id] = (points, 1)
            return scene_pb2.RegisterSceneResponse(scene=self._scene_info(scene_id))

    def UpdateScene(
        self, request: scene_pb2.UpdateSceneRequest, context: grpc.ServicerContext
    ) -> scene_pb2.UpdateSceneResponse:
        self._enter("UpdateScene", context)
        try:
            old = self._scene_points(request.scene_id, "")
            points = self._scene_request_points(request)
            if request.mode not in (scene_pb2.SCENE_UPDATE_MODE_ADD, scene_pb2.SCENE_UPDATE_MODE_REPLACE):
                raise _Abort(grpc.StatusCode.INVALID_ARGUMENT, "mode: required")
        except _Abort as exc:
            _abort(context, exc)
        with self._lock:
            replace = request.mode == scene_pb2.SCENE_UPDATE_MODE_REPLACE
            merged = points if replace else np.concatenate([old, points])
            self.scenes[request.scene_id] = (merged, self.scenes[request.scene_id][1] + 1)
            return scene_pb2.UpdateSceneResponse(scene=self._scene_info(request.scene_id))

    def DeleteScene(
        self, request: scene_pb2.DeleteSceneRequest, context: grpc.ServicerContext
    ) -> scene_pb2.DeleteSceneResponse:
        self._enter("DeleteScene", context)
        try:
            self._scene_points(request.scene_id, "")
        except _Abort as exc:
            _abort(context, exc)
        with self._lock:
            self.scenes.pop(request.scene_id, None)
        return scene_pb2.DeleteSceneResponse()

    def StreamDistance(
        self,
        request_iterator: Iterable[rndf_service_pb2.StreamDistanceRequest],
        context: grpc.ServicerContext,
    ) -> Iterator[rndf_service_pb2.StreamDistanceResponse]:
        self._enter("StreamDistance", context)
        with self._lock:
            cut = self._stream_cuts.popleft() if self._stream_cuts else None
        window: list[rndf_service_pb2.StreamDistanceRequest] = []
        for received, request in enumerate(request_iterator):
            if cut is not None and received >= cut[0]:
                if cut[1] == grpc.StatusCode.OK:
                    return
                context.abort(cut[1], cut[2])
            window.append(request)
            if len(window) >= self.stream_window:
                yield from reversed([self._answer(r) for r in window])
                window = []
        yield from reversed([self._answer(r) for r in window])

    def _answer(
        self, request: rndf_service_pb2.StreamDistanceRequest
    ) -> rndf_service_pb2.StreamDistanceResponse:
        response = rndf_service_pb2.StreamDistanceResponse(request_id=request.request_id)
        kind = request.WhichOneof("query")
        try:
            if kind == "distance":
                response.distance.CopyFrom(self._distance(request.distance, "distance."))
            elif kind == "check_collision":
                answer = self._collision(request.check_collision, "check_collision.")
                response.check_collision.CopyFrom(answer)
            else:
                raise _Abort(grpc.StatusCode.INVALID_ARGUMENT, "query: exactly one must be set")
        except _Abort as exc:
            response.error.code = exc.code.value[0]
            response.error.message = exc.details
        return response


# grpc.health.v1.HealthCheckResponse{status: SERVING}, serialised by hand: the fake needs no
# grpcio-health-checking, and the SDK's channels ask for health (client-side health checks)
_SERVING = b"\x08\x01"


def _health_handler() -> grpc.GenericRpcHandler:
    """grpc.health.v1.Health answering SERVING for every service, on Check and Watch."""

    def check(request: bytes, context: grpc.ServicerContext) -> bytes:
        return _SERVING

    def watch(request: bytes, context: grpc.ServicerContext) -> Iterator[bytes]:
        yield _SERVING
        ended = threading.Event()
        context.add_callback(ended.set)
        ended.wait()

    def raw(data: bytes) -> bytes:
        return data

    return grpc.method_handlers_generic_handler(
        "grpc.health.v1.Health",
        {
            "Check": grpc.unary_unary_rpc_method_handler(check, raw, raw),
            "Watch": grpc.unary_stream_rpc_method_handler(watch, raw, raw),
        },
    )


@dataclass
class FakeRndfServer:
    """Serves a `FakeRndfService` on ``host`` at a free port while in a ``with`` block.

    Attributes:
        service: the servicer (for `FakeRndfService.fail`, ``calls``, ...).
        credentials: serve TLS with these (``grpc.ssl_server_credentials``);
            None for plaintext.
        address: ``"127.0.0.1:<port>"`` once started.
    """

    service: FakeRndfService = field(default_factory=FakeRndfService)
    credentials: grpc.ServerCredentials | None = None
    host: str = "127.0.0.1"
    max_workers: int = 8
    address: str = ""
    _server: grpc.Server | None = None

    def start(self) -> FakeRndfServer:
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=self.max_workers))
        rndf_service_pb2_grpc.add_RndfServiceServicer_to_server(self.service, server)  # type: ignore[no-untyped-call]
        server.add_generic_rpc_handlers((_health_handler(),))
        if self.credentials is None:
            port = server.add_insecure_port(f"{self.host}:0")
        else:
            port = server.add_secure_port(f"{self.host}:0", self.credentials)
        server.start()
        self._server, self.address = server, f"{self.host}:{port}"
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.stop(grace=None).wait()
            self._server = None

    def __enter__(self) -> FakeRndfServer:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
