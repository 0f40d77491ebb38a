"""numpy arguments -> request messages, and response messages -> result dataclasses.

Pure functions, no I/O: the sync and async clients and their streams share them.
Arguments are checked here, before anything is sent, and a bad one raises
``ValueError`` (``TypeError`` for a non-numeric dtype) naming it. A response that
does not match its request raises `ProtocolError`.

Building a request also returns a plan: what the parser must know about the
request (mode, sizes, which outputs were asked for, which axes to drop). Request
and plan travel together as a query (`DistanceQuery`, `CollisionQuery`), which also
knows its place in a StreamDistance message: the stream dispatches on its type.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from rndf_client._errors import ProtocolError
from rndf_client._gen.rndf.v1 import model_pb2, rndf_service_pb2, tensor_pb2
from rndf_client._requests import CollisionOptions, DistanceOptions
from rndf_client._results import (
    Accuracy,
    CollisionResult,
    DistanceResult,
    JointInfo,
    ModelInfo,
    ModelList,
    PointMode,
)
from rndf_client.wire import ArrayDecodeError, decode, encode

F32 = tensor_pb2.DATA_TYPE_FLOAT32
I32 = tensor_pb2.DATA_TYPE_INT32
BOOL = tensor_pb2.DATA_TYPE_BOOL

_WIRE_MODE = {"paired": rndf_service_pb2.POINT_MODE_PAIRED, "cloud": rndf_service_pb2.POINT_MODE_CLOUD}
_JOINT_TYPES = {
    model_pb2.JOINT_TYPE_REVOLUTE: "revolute",
    model_pb2.JOINT_TYPE_CONTINUOUS: "continuous",
    model_pb2.JOINT_TYPE_PRISMATIC: "prismatic",
}


# --- arguments --------------------------------------------------------------------------------


def as_float32(name: str, value: npt.ArrayLike) -> np.ndarray:
    """``value`` as a finite little-endian float32 array; errors name ``name``.

    Any real dtype is accepted (float64 is rounded, integers converted);
    booleans, complex numbers, strings and ragged lists are not.
    """
    try:
        array = np.asarray(value)
    except ValueError as exc:  # ragged nested lists
        raise ValueError(f"{name}: not a rectangular array of numbers ({exc})") from exc
    if array.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected real numbers, got an array of dtype {array.dtype}")
    with np.errstate(over="ignore"):  # float64 beyond float32's range becomes inf, caught below
        array = array.astype("<f4", copy=False)
    finite = np.isfinite(array)
    if not finite.all():
        where = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(
            f"{name}: every value must be finite (and within float32 range); "
            f"{name}[{', '.join(map(str, where))}] is {array[where]}"
        )
    return array


def _shape(array: np.ndarray) -> str:
    return "(" + ", ".join(map(str, array.shape)) + ("," if array.ndim == 1 else "") + ")"


def _configurations(q: npt.ArrayLike) -> tuple[np.ndarray, bool]:
    """q ``(m,)`` or ``(B, m)`` -> float32 ``(B, m)`` and whether it was a single one."""
    array = as_float32("q", q)
    if array.ndim not in (1, 2):
        raise ValueError(f"q: expected shape (m,) or (B, m), got {_shape(array)}")
    if array.shape[-1] == 0:
        raise ValueError(f"q: needs one column per joint, got shape {_shape(array)}")
    single = array.ndim == 1
    return (array[None, :] if single else array), single


def _points(name: str, points: npt.ArrayLike) -> tuple[np.ndarray, bool]:
    """points ``(3,)`` or ``(N, 3)`` -> float32 ``(N, 3)`` and whether it was a single one."""
    array = as_float32(name, points)
    if array.ndim == 1 and array.shape == (3,):
        return array[None, :], True
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (3,) or (N, 3), got {_shape(array)}")
    return array, False


# --- Distance ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DistancePlan:
    """What parsing a DistanceResponse needs to know about its request."""

    mode: PointMode
    num_configs: int  # B
    num_points: int  # N (== B when paired)
    num_joints: int  # m
    min_over_links: bool
    jacobian: bool
    point_gradient: bool
    drop_config_axis: bool  # q was (m,)
    drop_point_axis: bool  # cloud mode and points was (3,)


@dataclass(frozen=True)
class DistanceQuery:
    """A Distance request and the plan that parses its answer."""

    request: rndf_service_pb2.DistanceRequest
    plan: DistancePlan

    def parse(self, response: rndf_service_pb2.DistanceResponse) -> DistanceResult:
        return parse_distance(response, self.plan)

    def stream_request(self, request_id: str) -> rndf_service_pb2.StreamDistanceRequest:
        return rndf_service_pb2.StreamDistanceRequest(request_id=request_id, distance=self.request)

    def parse_stream(self, response: rndf_service_pb2.StreamDistanceResponse) -> DistanceResult:
        _expect(response, "distance")
        return self.parse(response.distance)


def infer_mode(num_configs: int, num_points: int, q_shape: str, points_shape: str) -> PointMode:
    """The point mode that ``mode=None`` stands for, where the shapes allow one reading only.

    One configuration and one point: paired (cloud gives the same distances). One
    configuration or one point (and not both): cloud, the only reading. Several of each:
    ValueError, whether or not the counts match, since B points at B configurations may be
    meant either way and B configurations with N != B points are as likely a paired call
    with a wrong count as a cloud.
    """
    if num_configs == 1 and num_points == 1:
        return "paired"
    if num_configs == 1 or num_points == 1:
        return "cloud"
    raise ValueError(
        f"mode: q of shape {q_shape} and points of shape {points_shape} could be meant as "
        "either mode: pass mode='paired' (point b at configuration b, points (B, 3)) or "
        "mode='cloud' (every point at every configuration, points (N, 3))"
    )


def build_distance(q: npt.ArrayLike, points: npt.ArrayLike, options: DistanceOptions) -> DistanceQuery:
    """Check the arguments of ``distance`` and build its query; see `DistanceClient.distance`."""
    q32, single_q = _configurations(q)
    p32, single_point = _points("points", points)
    num_configs = q32.shape[0]
    mode = options.mode
    if mode is None:
        mode = infer_mode(num_configs, p32.shape[0], _shape(q32), _shape(p32))
    elif mode not in _WIRE_MODE:
        raise ValueError(f"mode: expected 'paired' or 'cloud', got {mode!r}")
    if mode == "paired" and p32.shape[0] != num_configs:
        raise ValueError(
            f"points: paired mode needs one point per configuration, shape ({num_configs}, 3) "
            f"for q of shape {_shape(q32)}; got {_shape(p32)} (use mode='cloud' to evaluate "
            "every point at every configuration)"
        )
    temperature = float(options.smooth_min_temperature)
    if not math.isfinite(temperature) or temperature < 0:
        raise ValueError(f"smooth_min_temperature: must be finite and >= 0 metres (0: the hard minimum), "
                         f"got {options.smooth_min_temperature!r}")
    if temperature > 0 and not options.min_over_links:
        raise ValueError("smooth_min_temperature: applies to the minimum over links; "
                         "pass min_over_links=True")
    request = rndf_service_pb2.DistanceRequest(
        model_id=options.model_id or "",
        q=encode(q32, dtype=F32),
        points=encode(p32, dtype=F32),
        point_mode=_WIRE_MODE[mode],
        return_jacobian=options.jacobian,
        return_point_gradient=options.point_gradient,
        min_over_links=options.min_over_links,
        strict_joint_limits=options.strict_joint_limits,
        smooth_min_temperature=temperature,
    )
    plan = DistancePlan(
        mode=mode,
        num_configs=num_configs,
        num_points=p32.shape[0],
        num_joints=q32.shape[1],
        min_over_links=options.min_over_links,
        jacobian=options.jacobian,
        point_gradient=options.point_gradient,
        drop_config_axis=single_q,
        drop_point_axis=single_point and mode == "cloud",
    )
    return DistanceQuery(request, plan)


def _decode(
    tensor: tensor_pb2.Tensor, name: str, shape: Sequence[int | str | None], dtype: int
) -> np.ndarray:
    try:
        return decode(tensor, expected_dtype=dtype, expected_shape=shape, name=name)
    except ArrayDecodeError as exc:
        raise ProtocolError(f"malformed response: {exc}") from exc


def parse_distance(response: rndf_service_pb2.DistanceResponse, plan: DistancePlan) -> DistanceResult:
    """Decode and check a DistanceResponse against its request's plan."""
    lead: tuple[int, ...] = (
        (plan.num_configs,) if plan.mode == "paired" else (plan.num_configs, plan.num_points)
    )
    links: tuple[str, ...] = () if plan.min_over_links else ("L",)
    m = plan.num_joints
    d = _decode(response.distance, "distance", (*lead, *links), F32)
    closest = _decode(response.closest_link, "closest_link", lead, I32) if plan.min_over_links else None
    jac = _decode(response.jacobian, "jacobian", (*lead, *links, m), F32) if plan.jacobian else None
    grad = (
        _decode(response.point_gradient, "point_gradient", (*lead, *links, 3), F32)
        if plan.point_gradient
        else None
    )
    if links:  # the free L axis must agree between outputs
        num_links = d.shape[-1]
        for name, array in (("jacobian", jac), ("point_gradient", grad)):
            if array is not None and array.shape[-2] != num_links:
                raise ProtocolError(
                    f"malformed response: {name} has {array.shape[-2]} links, distance has {num_links}"
                )

    def squeeze(array: np.ndarray | None) -> np.ndarray | None:
        if array is None:
            return None
        if plan.drop_point_axis:
            array = array[:, 0]
        if plan.drop_config_axis:
            array = array[0]
        return array

    return DistanceResult(
        d=squeeze(d),  # type: ignore[arg-type]  # never None here
        closest_link=squeeze(closest),
        jacobian=squeeze(jac),
        point_gradient=squeeze(grad),
        mode=plan.mode,
        model_id=response.model_id,
        model_version=response.model_version,
        q_clamped=response.q_clamped,
    )


# --- CheckCollision ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CollisionPlan:
    """What parsing a CheckCollisionResponse needs to know about its request."""

    num_configs: int  # B
    link_collided: bool
    drop_config_axis: bool  # q was (m,)


@dataclass(frozen=True)
class CollisionQuery:
    """A CheckCollision request and the plan that parses its answer."""

    request: rndf_service_pb2.CheckCollisionRequest
    plan: CollisionPlan

    def parse(self, response: rndf_service_pb2.CheckCollisionResponse) -> CollisionResult:
        return parse_collision(response, self.plan)

    def stream_request(self, request_id: str) -> rndf_service_pb2.StreamDistanceRequest:
        return rndf_service_pb2.StreamDistanceRequest(request_id=request_id, check_collision=self.request)

    def parse_stream(self, response: rndf_service_pb2.StreamDistanceResponse) -> CollisionResult:
        _expect(response, "check_collision")
        return self.parse(response.check_collision)


def build_collision(
    q: npt.ArrayLike, obstacle_points: npt.ArrayLike, options: CollisionOptions
) -> CollisionQuery:
    """Check the arguments of ``check_collision`` and build its query."""
    q32, single_q = _configurations(q)
    obstacles, _ = _points("obstacle_points", obstacle_points)
    margin = float(options.safety_margin)
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(
            f"safety_margin: expected a finite distance >= 0 metres, got {options.safety_margin}"
        )
    request = rndf_service_pb2.CheckCollisionRequest(
        model_id=options.model_id or "",
        q=encode(q32, dtype=F32),
        obstacle_points=encode(obstacles, dtype=F32),
        safety_margin=margin,
        return_link_collided=options.link_collided,
        strict_joint_limits=options.strict_joint_limits,
    )
    return CollisionQuery(request, CollisionPlan(q32.shape[0], options.link_collided, single_q))


def parse_collision(
    response: rndf_service_pb2.CheckCollisionResponse, plan: CollisionPlan
) -> CollisionResult:
    """Decode and check a CheckCollisionResponse against its request's plan."""
    b = plan.num_configs
    arrays = {
        "collided": _decode(response.collided, "collided", (b,), BOOL),
        "min_distance": _decode(response.min_distance, "min_distance", (b,), F32),
        "closest_link": _decode(response.closest_link, "closest_link", (b,), I32),
        "closest_point": _decode(response.closest_point, "closest_point", (b,), I32),
    }
    per_link = (
        _decode(response.link_collided, "link_collided", (b, "L"), BOOL) if plan.link_collided else None
    )
    if plan.drop_config_axis:
        arrays = {name: array[0] for name, array in arrays.items()}
        per_link = None if per_link is None else per_link[0]
    return CollisionResult(
        **arrays,
        link_collided=per_link,
        model_id=response.model_id,
        model_version=response.model_version,
        q_clamped=response.q_clamped,
    )


# --- stream queries ---------------------------------------------------------------------------

ResultT = TypeVar("ResultT", covariant=True)


class StreamQuery(Protocol[ResultT]):
    """What a stream needs of a query: its StreamDistance request, and the parser of its answer."""

    def stream_request(self, request_id: str) -> rndf_service_pb2.StreamDistanceRequest: ...
    def parse_stream(self, response: rndf_service_pb2.StreamDistanceResponse) -> ResultT: ...


def _expect(response: rndf_service_pb2.StreamDistanceResponse, field: str) -> None:
    """A stream answer must carry the result its query asked for (errors are handled before)."""
    got = response.WhichOneof("result")
    if got != field:
        raise ProtocolError(f"malformed response: {field} query answered with {got!r}")


# --- models -----------------------------------------------------------------------------------


def parse_model(model: model_pb2.Model) -> ModelInfo:
    """A Model message as a `ModelInfo`."""
    joints = tuple(
        JointInfo(
            name=j.name,
            type=_JOINT_TYPES.get(j.type, "unspecified"),
            lower=j.lower if j.HasField("lower") else None,
            upper=j.upper if j.HasField("upper") else None,
            trained_lower=j.trained_lower if j.HasField("trained_lower") else None,
            trained_upper=j.trained_upper if j.HasField("trained_upper") else None,
        )
        for j in model.robot.joints
    )
    accuracy = None
    if model.HasField("accuracy"):
        a = model.accuracy
        accuracy = Accuracy(
            rmse=a.rmse,
            mae=a.mae,
            max_abs_error=a.max_abs_error,
            num_samples=a.num_samples,
            dataset=a.dataset,
            extra=dict(a.extra),
        )
    return ModelInfo(
        id=model.id,
        version=model.version,
        robot_name=model.robot.name,
        joints=joints,
        link_names=tuple(model.robot.link_names),
        architecture=model.architecture,
        accuracy=accuracy,
        compute_dtype=model.compute_dtype,
        device=model.device,
        trained_box=_box(model.trained_box) if model.HasField("trained_box") else None,
    )


def _box(box: model_pb2.Box) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """A Box message as (lower, upper) corners; None unless each has three coordinates."""
    if len(box.lower) != 3 or len(box.upper) != 3:
        return None
    return tuple(box.lower), tuple(box.upper)


def parse_models(response: rndf_service_pb2.ListModelsResponse) -> ModelList:
    """A ListModelsResponse as a `ModelList`."""
    return ModelList(
        models=tuple(parse_model(m) for m in response.models),
        default_model_id=response.default_model_id or None,
    )
