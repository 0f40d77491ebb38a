"""Between rndf.v1 messages and compute work: decode and validate requests, encode results.

Every check raises a ServiceError whose message names the field (with its place in a
stream query, e.g. ``distance.q``) and what was expected; nothing here knows about
contexts or status codes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from rndf_client._arrays import ArrayDecodeError, decode, encode
from rndf_client._gen.rndf.v1 import model_pb2, rndf_service_pb2, tensor_pb2
from rndf_server.compute import CollisionResult, CollisionWork, DistanceResult, DistanceWork
from rndf_server.errors import InvalidArgument, NotFound, ResourceExhausted
from rndf_server.registry import ModelRegistry, ServedModel

__all__ = [
    "CollisionQuery",
    "DistanceQuery",
    "Limits",
    "decode_collision",
    "decode_distance",
    "encode_collision",
    "encode_distance",
    "model_message",
]

_PAIRED, _CLOUD = rndf_service_pb2.POINT_MODE_PAIRED, rndf_service_pb2.POINT_MODE_CLOUD
_MESSAGE_OVERHEAD = 4096  # bytes kept for the response's non-tensor fields and framing
# Largest |coordinate| of a point, metres. A robot's workspace is metres across: a point a
# thousand kilometres away is a unit or frame mistake of the caller, and far beyond it the
# float32 arithmetic of the trained box's bound (rndf.domain) overflows into inf and NaN.
MAX_COORDINATE_M = 1e6
JOINT_DOMAIN_POLICIES = ("refuse", "clamp")


@dataclass(frozen=True)
class Limits:
    """Per-request limits, from ServerConfig."""

    max_request_samples: int = 2**20  # B (paired) or B * N (cloud, collision)
    max_message_bytes: int = 64 * 2**20  # a response must fit in one message
    strict_joint_limits: bool = False  # check q against the limits whatever the request says
    # q beyond the trained joint domain (limits + training margin) when not strict:
    # "refuse" (INVALID_ARGUMENT naming the joint) or "clamp" (into the domain, q_clamped set)
    joint_domain: str = "refuse"

    def __post_init__(self) -> None:
        if self.joint_domain not in JOINT_DOMAIN_POLICIES:
            raise ValueError(
                f"joint_domain must be one of {JOINT_DOMAIN_POLICIES}, got {self.joint_domain!r}"
            )


@dataclass(frozen=True)
class DistanceQuery:
    model: ServedModel
    work: DistanceWork
    q_clamped: bool = False  # some configuration was clamped into the trained joint domain


@dataclass(frozen=True)
class CollisionQuery:
    model: ServedModel
    work: CollisionWork
    q_clamped: bool = False


# ---------------------------------------------------------------------------------------
# Decoding


def _resolve(registry: ModelRegistry, model_id: str, prefix: str) -> ServedModel:
    try:
        return registry.resolve(model_id)
    except NotFound as exc:
        raise NotFound(prefix + exc.message) from None


def _array(tensor: tensor_pb2.Tensor, name: str, shape: tuple) -> np.ndarray:
    """Decode a float32 tensor of ``shape`` (ints fixed, strs free) into a writable array."""
    try:
        return decode(tensor, expected_shape=shape, name=name, copy=True)
    except ArrayDecodeError as exc:
        raise InvalidArgument(str(exc)) from None


def _check_finite(array: np.ndarray, name: str) -> None:
    finite = np.isfinite(array)
    if finite.all():
        return
    bad = ~finite
    where = tuple(int(i) for i in np.argwhere(bad)[0])
    raise InvalidArgument(
        f"{name}: element {list(where)} is {array[where]}; every value must be finite "
        f"({int(bad.sum())} of {array.size} are not)"
    )


def _check_coordinates(points: np.ndarray, name: str) -> None:
    """Reject points with a coordinate beyond +-MAX_COORDINATE_M (finite already)."""
    far = np.abs(points) > MAX_COORDINATE_M
    if far.any():
        where = [int(i) for i in np.argwhere(far)[0]]
        raise InvalidArgument(
            f"{name}: element {where} is {float(points[tuple(where)]):.6g} m; every coordinate must be "
            f"within +-{MAX_COORDINATE_M:.0e} m of the robot's base (metres, base frame; "
            f"{int(far.sum())} of {points.size} are not)"
        )


def _outside(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(B, m) bool: q[b, j] outside [lower_j, upper_j] (float32 rounding of the bounds allowed)."""
    tol = 1e-6
    return (q < lower - tol) | (q > upper + tol)


def _refuse_outside(
    q: np.ndarray, outside: np.ndarray, lower: np.ndarray, upper: np.ndarray, model: ServedModel,
    name: str, range_name: str, why: str,
) -> None:
    b, j = (int(i) for i in np.argwhere(outside)[0])
    raise InvalidArgument(
        f"{name}: element [{b}, {j}] = {float(q[b, j]):.6g} is outside the {range_name} "
        f"[{lower[j]:.6g}, {upper[j]:.6g}] of joint {model.robot.joint_names[j]!r} "
        f"({why}; {int(outside.sum())} values outside in all)"
    )


def _check_joints(q: np.ndarray, model: ServedModel, name: str, strict: bool, limits: Limits) -> bool:
    """Apply the joint policy to q (B, m) in place; True when some value was clamped.

    strict: refuse anything outside the joint limits. Otherwise refuse (or clamp, by
    ``limits.joint_domain``) what lies beyond the trained domain, the limits widened by the
    training margin, where the network's output has no bound.
    """
    if strict:
        outside = _outside(q, model.lower, model.upper)
        if outside.any():
            lower, upper = model.lower, model.upper
            _refuse_outside(q, outside, lower, upper, model, name, "limits", "strict_joint_limits")
        return False
    lower, upper = model.trained_lower, model.trained_upper
    outside = _outside(q, lower, upper)
    if not outside.any():
        return False
    if limits.joint_domain == "refuse":
        _refuse_outside(
            q, outside, lower, upper, model, name, "trained range",
            "the joint limits widened by the training margin; beyond it the model extrapolates "
            "without bound. Radians for revolute joints",
        )
    np.clip(q, lower.astype(np.float32), upper.astype(np.float32), out=q)
    return True


def _check_samples(samples: int, what: str, limits: Limits) -> None:
    if samples > limits.max_request_samples:
        raise ResourceExhausted(
            f"{what} = {samples} samples, over the server's limit of {limits.max_request_samples} "
            "per request; split the request"
        )


def _check_response_bytes(n_bytes: int, limits: Limits, hint: str) -> None:
    if n_bytes + _MESSAGE_OVERHEAD > limits.max_message_bytes:
        raise ResourceExhausted(
            f"the response would be {n_bytes / 2**20:.1f} MiB, over the server's message limit of "
            f"{limits.max_message_bytes / 2**20:.1f} MiB; {hint}"
        )


def _tensor_to(array: np.ndarray, model: ServedModel) -> torch.Tensor:
    tensor = torch.from_numpy(array)  # shares the array's memory
    return tensor if model.device.type == "cpu" else tensor.to(model.device)


def _enum(value: int, enum: Any, name: str, allowed: tuple[int, ...]) -> int:
    if value in allowed:
        return value
    names = " or ".join(enum.Name(v) for v in allowed)
    if value == 0:
        raise InvalidArgument(f"{name}: required; set {names}")
    try:
        label = enum.Name(value)
    except ValueError:  # a value from a newer contract
        label = f"unknown value {value}"
    raise InvalidArgument(f"{name}: {label} is not supported; expected {names}")


def decode_distance(
    request: rndf_service_pb2.DistanceRequest, registry: ModelRegistry, limits: Limits, prefix: str = ""
) -> DistanceQuery:
    """Validate a DistanceRequest into a DistanceQuery. Raises InvalidArgument, NotFound,
    ResourceExhausted. ``prefix`` is prepended to field names (e.g. "distance.")."""
    model = _resolve(registry, request.model_id, prefix)
    mode = _enum(request.point_mode, rndf_service_pb2.PointMode, prefix + "point_mode", (_PAIRED, _CLOUD))
    m, n_links = model.n_joints, model.n_links
    q = _array(request.q, prefix + "q", ("B", m))
    n_configs = q.shape[0]
    if mode == _PAIRED:
        points = _array(request.points, prefix + "points", ("B", 3))
        if points.shape[0] != n_configs:
            raise InvalidArgument(
                f"{prefix}points: expected shape [B, 3] with B = {n_configs} (the rows of q) in "
                f"POINT_MODE_PAIRED, got {list(points.shape)}"
            )
        samples, what = n_configs, f"B = {n_configs}"
    else:
        points = _array(request.points, prefix + "points", ("N", 3))
        samples = n_configs * points.shape[0]
        what = f"B x N = {n_configs} x {points.shape[0]}"
    _check_samples(samples, what, limits)
    per_sample = 1 if request.min_over_links else n_links  # distances per sample
    floats = per_sample * (1 + m * request.return_jacobian + 3 * request.return_point_gradient)
    n_bytes = samples * (floats * 4 + 4 * request.min_over_links)
    _check_response_bytes(n_bytes, limits, "ask for fewer configurations or points, or min_over_links")
    _check_finite(q, prefix + "q")
    _check_finite(points, prefix + "points")
    _check_coordinates(points, prefix + "points")
    strict = request.strict_joint_limits or limits.strict_joint_limits
    clamped = _check_joints(q, model, prefix + "q", strict, limits)
    work = DistanceWork(
        _tensor_to(q, model),
        _tensor_to(points, model),
        n_links=n_links,
        cloud=mode == _CLOUD,
        jacobian=request.return_jacobian,
        point_gradient=request.return_point_gradient,
        min_over_links=request.min_over_links,
    )
    return DistanceQuery(model, work, clamped)


def decode_collision(
    request: rndf_service_pb2.CheckCollisionRequest,
    registry: ModelRegistry,
    limits: Limits,
    prefix: str = "",
) -> CollisionQuery:
    """Validate a CheckCollisionRequest into a CollisionQuery (raises like decode_distance)."""
    model = _resolve(registry, request.model_id, prefix)
    q = _array(request.q, prefix + "q", ("B", model.n_joints))
    obstacles = _array(request.obstacle_points, prefix + "obstacle_points", ("N", 3))
    margin = request.safety_margin
    if not math.isfinite(margin) or margin < 0:
        raise InvalidArgument(f"{prefix}safety_margin: must be finite and >= 0 metres, got {margin}")
    n_configs, n_points = q.shape[0], obstacles.shape[0]
    _check_samples(n_configs * n_points, f"B x N = {n_configs} x {n_points}", limits)
    _check_finite(q, prefix + "q")
    _check_finite(obstacles, prefix + "obstacle_points")
    _check_coordinates(obstacles, prefix + "obstacle_points")
    strict = request.strict_joint_limits or limits.strict_joint_limits
    clamped = _check_joints(q, model, prefix + "q", strict, limits)
    work = CollisionWork(
        _tensor_to(q, model),
        _tensor_to(obstacles, model),
        safety_margin=margin,
        n_links=model.n_links,
        link_collided=request.return_link_collided,
    )
    return CollisionQuery(model, work, clamped)


# ---------------------------------------------------------------------------------------
# Encoding


def encode_distance(query: DistanceQuery, result: DistanceResult) -> rndf_service_pb2.DistanceResponse:
    """Shapes as in DistanceResult: distance (*P, L) | (*P), closest_link int32 (*P), ..."""
    response = rndf_service_pb2.DistanceResponse(
        model_id=query.model.id,
        model_version=query.model.version,
        distance=encode(result.distance),
        q_clamped=query.q_clamped,
    )
    if result.closest_link is not None:
        response.closest_link.CopyFrom(encode(result.closest_link, dtype=tensor_pb2.DATA_TYPE_INT32))
    if result.jacobian is not None:
        response.jacobian.CopyFrom(encode(result.jacobian))
    if result.point_gradient is not None:
        response.point_gradient.CopyFrom(encode(result.point_gradient))
    return response


def encode_collision(
    query: CollisionQuery, result: CollisionResult
) -> rndf_service_pb2.CheckCollisionResponse:
    """collided bool (B,), min_distance float32 (B,), closest_link and closest_point int32 (B,),
    link_collided bool (B, L)."""
    response = rndf_service_pb2.CheckCollisionResponse(
        model_id=query.model.id,
        model_version=query.model.version,
        collided=encode(result.collided),
        min_distance=encode(result.min_distance),
        closest_link=encode(result.closest_link, dtype=tensor_pb2.DATA_TYPE_INT32),
        closest_point=encode(result.closest_point, dtype=tensor_pb2.DATA_TYPE_INT32),
        q_clamped=query.q_clamped,
    )
    if result.link_collided is not None:
        response.link_collided.CopyFrom(encode(result.link_collided))
    return response


_JOINT_TYPES = {
    "revolute": model_pb2.JOINT_TYPE_REVOLUTE,
    "continuous": model_pb2.JOINT_TYPE_CONTINUOUS,
    "prismatic": model_pb2.JOINT_TYPE_PRISMATIC,
}


def _number(evaluation: Mapping[str, Any], *keys: str) -> float | None:
    for key in keys:
        value = evaluation.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
    return None


def _accuracy(evaluation: Mapping[str, Any]) -> model_pb2.Accuracy | None:
    """Accuracy from a checkpoint's free-form evaluation record; None without an RMSE.

    Read keys: rmse_m | rmse, mae_m | mae, max_abs_error_m | max_abs_error, num_samples,
    dataset | dataset_manifest_sha256 (a string); every other number whose key ends in "_m"
    goes to ``extra``.
    """
    rmse = _number(evaluation, "rmse_m", "rmse")
    if rmse is None:
        return None
    known = {"rmse_m", "rmse", "mae_m", "mae", "max_abs_error_m", "max_abs_error", "num_samples"}
    dataset = evaluation.get("dataset", evaluation.get("dataset_manifest_sha256", ""))
    accuracy = model_pb2.Accuracy(
        rmse=rmse,
        mae=_number(evaluation, "mae_m", "mae") or 0.0,
        max_abs_error=_number(evaluation, "max_abs_error_m", "max_abs_error") or 0.0,
        num_samples=int(_number(evaluation, "num_samples") or 0),
        dataset=dataset if isinstance(dataset, str) else "",
    )
    for key, value in evaluation.items():
        if key not in known and key.endswith("_m") and _number(evaluation, key) is not None:
            accuracy.extra[key] = float(value)
    return accuracy


def model_message(model: ServedModel) -> model_pb2.Model:
    """The rndf.v1.Model describing ``model``."""
    joints = []
    for j, (name, kind) in enumerate(zip(model.robot.joint_names, model.joint_types, strict=True)):
        joint = model_pb2.Joint(name=name, type=_JOINT_TYPES.get(kind, model_pb2.JOINT_TYPE_UNSPECIFIED))
        if model.has_limits(j):
            joint.lower, joint.upper = float(model.lower[j]), float(model.upper[j])
            joint.trained_lower = float(model.trained_lower[j])
            joint.trained_upper = float(model.trained_upper[j])
        joints.append(joint)
    message = model_pb2.Model(
        id=model.id,
        version=model.version,
        robot=model_pb2.Robot(name=model.robot.name, joints=joints, link_names=model.robot.link_names),
        architecture=model.architecture,
        compute_dtype="float32",
        device=str(model.device),
    )
    accuracy = _accuracy(model.evaluation)
    if accuracy is not None:
        message.accuracy.CopyFrom(accuracy)
    domain = model.checkpoint.domain
    if domain is not None:
        message.trained_box.CopyFrom(model_pb2.Box(lower=domain.lower, upper=domain.upper))
    return message
