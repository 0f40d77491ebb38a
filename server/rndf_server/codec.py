"""Between rndf.v1 messages and compute work: decode and validate requests, encode results.

Validation is ``rndf_client.wire``'s (the same code checks requests in the client's
in-process fake); its RequestError becomes a ServiceError whose message names the field
(with its place in a stream query, e.g. ``distance.q``) and what was expected; nothing
here knows about contexts or status codes. ``Limits`` is wire's, re-exported.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from rndf_client import wire
from rndf_client._gen.rndf.v1 import model_pb2, rndf_service_pb2, tensor_pb2
from rndf_client.wire import Limits, encode
from rndf_server.compute import CollisionResult, CollisionWork, DistanceResult, DistanceWork
from rndf_server.errors import InvalidArgument, NotFound, ResourceExhausted, ServiceError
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

@dataclass(frozen=True)
class DistanceQuery:
    model: ServedModel
    work: DistanceWork
    q_clamped: bool = False  # some configuration was clamped into the trained joint range


@dataclass(frozen=True)
class CollisionQuery:
    model: ServedModel
    work: CollisionWork
    q_clamped: bool = False


# ---------------------------------------------------------------------------------------
# Decoding: the shared validation of rndf_client.wire, then the model's device


def _resolve(registry: ModelRegistry, model_id: str, prefix: str) -> ServedModel:
    try:
        return registry.resolve(model_id)
    except NotFound as exc:
        raise NotFound(prefix + exc.message) from None


def _service_error(exc: wire.RequestError) -> ServiceError:
    if exc.code == "RESOURCE_EXHAUSTED":
        return ResourceExhausted(exc.message)
    return InvalidArgument(exc.message)


def _tensor_to(array: np.ndarray, model: ServedModel) -> torch.Tensor:
    tensor = torch.from_numpy(array)  # shares the array's memory
    return tensor if model.device.type == "cpu" else tensor.to(model.device)


def decode_distance(
    request: rndf_service_pb2.DistanceRequest, registry: ModelRegistry, limits: Limits, prefix: str = ""
) -> DistanceQuery:
    """Validate a DistanceRequest into a DistanceQuery. Raises InvalidArgument, NotFound,
    ResourceExhausted. ``prefix`` is prepended to field names (e.g. "distance.")."""
    model = _resolve(registry, request.model_id, prefix)
    try:
        inputs = wire.check_distance(request, model.spec, limits, prefix)
    except wire.RequestError as exc:
        raise _service_error(exc) from None
    work = DistanceWork(
        _tensor_to(inputs.q, model),
        _tensor_to(inputs.points, model),
        n_links=model.n_links,
        cloud=inputs.cloud,
        jacobian=inputs.jacobian,
        point_gradient=inputs.point_gradient,
        min_over_links=inputs.min_over_links,
        smooth_min_temperature=inputs.smooth_min_temperature,
    )
    return DistanceQuery(model, work, inputs.q_clamped)


def decode_collision(
    request: rndf_service_pb2.CheckCollisionRequest,
    registry: ModelRegistry,
    limits: Limits,
    prefix: str = "",
) -> CollisionQuery:
    """Validate a CheckCollisionRequest into a CollisionQuery (raises like decode_distance)."""
    model = _resolve(registry, request.model_id, prefix)
    try:
        inputs = wire.check_collision(request, model.spec, limits, prefix)
    except wire.RequestError as exc:
        raise _service_error(exc) from None
    work = CollisionWork(
        _tensor_to(inputs.q, model),
        _tensor_to(inputs.obstacles, model),
        safety_margin=inputs.safety_margin,
        n_links=model.n_links,
        link_collided=inputs.link_collided,
    )
    return CollisionQuery(model, work, inputs.q_clamped)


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
    hits = np.flatnonzero(result.collided)
    response.first_collision = int(hits[0]) if hits.size else -1
    response.num_checked = len(result.collided) if result.num_checked is None else result.num_checked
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
