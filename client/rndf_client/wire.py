"""The rndf.v1 wire format in numpy: arrays to and from ``Tensor`` messages, and the one
validation of Distance and CheckCollision requests that the server and the in-process
fake (``rndf_client.testing``) both apply.

A Tensor is ``dtype`` + ``shape`` + ``data``: the elements in row-major order,
little-endian whatever the host (see proto/rndf/v1/tensor.proto). Decoding adds
no copy on little-endian hosts: the array is a read-only view
(``numpy.frombuffer``) of the ``bytes`` object that protobuf hands out for
``data`` (the upb backend builds that object on each access, so ``data`` is
read once). Encoding copies once, into the ``bytes`` that protobuf requires.

    >>> t = encode(np.zeros((2, 7)))          # float64 in, float32 on the wire
    >>> decode(t, name="q", expected_shape=("B", 7)).shape
    (2, 7)

Requests (``check_distance``, ``check_collision``) are checked against a ``ModelSpec``
(joint count, links, limits and the range the model was trained on) and ``Limits``
(the server's sizes and joint policy); every problem raises ``RequestError`` with the
gRPC status name to answer and a message that starts with the field (with its place in
a stream query, e.g. ``distance.q``) and says what was expected.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from rndf_client._gen.rndf.v1 import rndf_service_pb2, tensor_pb2

__all__ = [
    "JOINT_POLICIES",
    "MAX_COORDINATE_M",
    "ArrayDecodeError",
    "CollisionInputs",
    "DistanceInputs",
    "Limits",
    "ModelSpec",
    "RequestError",
    "ShapeSpec",
    "check_collision",
    "check_distance",
    "decode",
    "encode",
]

# Wire element type -> numpy dtype with explicit little-endian byte order.
_WIRE_DTYPES: dict[int, np.dtype] = {
    tensor_pb2.DATA_TYPE_FLOAT32: np.dtype("<f4"),
    tensor_pb2.DATA_TYPE_INT32: np.dtype("<i4"),
    tensor_pb2.DATA_TYPE_BOOL: np.dtype("|b1"),  # one byte, 0 or 1; byte order moot
}
_INT32 = np.iinfo(np.int32)

# One entry per dimension: an int is a required size, a str a free size named in
# error messages ("B", "N"), None a free unnamed size.
ShapeSpec = Sequence[int | str | None]


class ArrayDecodeError(ValueError):
    """A Tensor that does not hold the array its field promises.

    The message names the field and says what was expected and what arrived,
    e.g. ``points: expected shape [N, 3], got [5, 2]``.
    """

    def __init__(self, name: str, problem: str) -> None:
        super().__init__(f"{name}: {problem}")
        self.name = name  # the field, e.g. "points" or "request.q"
        self.problem = problem


def _dtype_name(dtype: int) -> str:
    try:
        return str(tensor_pb2.DataType.Name(dtype))  # typed Any by the stubs
    except ValueError:  # a value from a newer version of the contract
        return f"unknown DataType {dtype}"


def _format_shape(shape: Sequence[int | str | None]) -> str:
    return "[" + ", ".join("?" if d is None else str(d) for d in shape) + "]"


def _wire_dtype_for(array: np.ndarray) -> tensor_pb2.DataType:
    kind = array.dtype.kind
    if kind == "b":
        return tensor_pb2.DATA_TYPE_BOOL
    if kind in "iu":
        return tensor_pb2.DATA_TYPE_INT32
    if kind == "f":
        return tensor_pb2.DATA_TYPE_FLOAT32
    raise TypeError(f"cannot encode a {array.dtype} array: expected bool, integer or float")


def encode(array: npt.ArrayLike, *, dtype: tensor_pb2.DataType | None = None) -> tensor_pb2.Tensor:
    """Encode ``array`` (any shape, any byte order, any memory layout) as a Tensor.

    ``dtype`` is a ``tensor_pb2.DataType``; by default it follows the array:
    floats become FLOAT32 (float64 is rounded), integers INT32 and booleans
    BOOL. Casts must stay within a kind (no float -> int): a TypeError
    otherwise. Integers outside the int32 range raise ValueError.
    """
    arr = np.asarray(array)
    wire = _wire_dtype_for(arr) if dtype is None else dtype
    if wire not in _WIRE_DTYPES:
        raise ValueError(f"cannot encode as {_dtype_name(wire)}")
    target = _WIRE_DTYPES[wire]
    if not np.can_cast(arr.dtype, target, casting="same_kind"):
        raise TypeError(f"refusing to cast a {arr.dtype} array to {_dtype_name(wire)}")
    # int32 and narrower integers always fit: only wider ones are scanned
    if wire == tensor_pb2.DATA_TYPE_INT32 and arr.dtype.kind in "iu" and arr.size and not (
        arr.dtype.itemsize < 4 or (arr.dtype.itemsize == 4 and arr.dtype.kind == "i")
    ):
        lo, hi = int(arr.min()), int(arr.max())
        if lo < _INT32.min or hi > _INT32.max:
            raise ValueError(f"integer values [{lo}, {hi}] do not fit in int32")
    # astype to an explicit '<' dtype swaps bytes of big-endian input; order="C"
    # makes the bytes row-major whatever the input's strides.
    data = arr.astype(target, order="C", copy=False).tobytes(order="C")
    return tensor_pb2.Tensor(dtype=wire, shape=arr.shape, data=data)


def decode(
    tensor: tensor_pb2.Tensor,
    *,
    expected_dtype: int | None = tensor_pb2.DATA_TYPE_FLOAT32,
    expected_shape: ShapeSpec | None = None,
    name: str = "tensor",
    copy: bool = False,
) -> np.ndarray:
    """Decode ``tensor`` into a numpy array of its shape, checking it first.

    Args:
        tensor: the message.
        expected_dtype: the ``tensor_pb2.DataType`` the field must hold, or
            None to accept any known one.
        expected_shape: the shape the field must have, one entry per
            dimension (see ``ShapeSpec``), e.g. ``("B", 3)``; None accepts
            any rank.
        name: the field, for error messages.
        copy: return a writable copy instead of a read-only view of the
            message's bytes (torch.from_numpy warns on read-only arrays).

    Returns:
        An array of ``tensor.shape`` with dtype float32, int32 or bool, in
        native byte order.

    Raises:
        ArrayDecodeError: unset, unknown or unexpected dtype; negative
            dimension; wrong rank or size; byte length not equal to
            product(shape) * itemsize; a BOOL byte other than 0 or 1.
    """
    wire = tensor.dtype
    if wire == tensor_pb2.DATA_TYPE_UNSPECIFIED:
        raise ArrayDecodeError(name, "missing, or its dtype is not set")
    if wire not in _WIRE_DTYPES:
        raise ArrayDecodeError(name, f"unsupported dtype ({_dtype_name(wire)})")
    if expected_dtype is not None and wire != expected_dtype:
        raise ArrayDecodeError(
            name, f"expected dtype {_dtype_name(expected_dtype)}, got {_dtype_name(wire)}"
        )

    shape = tuple(tensor.shape)
    if any(d < 0 for d in shape):
        raise ArrayDecodeError(name, f"negative dimension in shape {_format_shape(shape)}")
    if expected_shape is not None:
        fits = len(shape) == len(expected_shape) and all(
            want is None or isinstance(want, str) or got == want
            for got, want in zip(shape, expected_shape, strict=True)
        )
        if not fits:
            raise ArrayDecodeError(
                name,
                f"expected shape {_format_shape(expected_shape)}, got {_format_shape(shape)}",
            )

    dtype = _WIRE_DTYPES[wire]
    data = tensor.data  # read once: each access may copy the bytes out of the message
    want_bytes = math.prod(shape) * dtype.itemsize  # exact: Python ints cannot overflow
    if len(data) != want_bytes:
        raise ArrayDecodeError(
            name,
            f"shape {_format_shape(shape)} of {_dtype_name(wire)} needs {want_bytes} bytes, "
            f"got {len(data)}",
        )

    if wire == tensor_pb2.DATA_TYPE_BOOL:
        raw = np.frombuffer(data, dtype=np.uint8)
        if raw.size and raw.max() > 1:
            raise ArrayDecodeError(name, "BOOL bytes must be 0 or 1")
        array = raw.view(np.bool_)
    else:
        array = np.frombuffer(data, dtype=dtype)
        if not dtype.isnative:  # big-endian host: one swap into native order
            array = array.astype(dtype.newbyteorder("="))
    array = array.reshape(shape)
    if copy and not array.flags.writeable:  # a view of the message's bytes
        array = array.copy()
    return array


# ---------------------------------------------------------------------------------------
# Requests

_PAIRED, _CLOUD = rndf_service_pb2.POINT_MODE_PAIRED, rndf_service_pb2.POINT_MODE_CLOUD
_MESSAGE_OVERHEAD = 4096  # bytes kept for a response's non-tensor fields and framing
# Largest |coordinate| of a point, metres. A robot's workspace is metres across: a point a
# thousand kilometres away is a unit or frame mistake of the caller, and far beyond it the
# float32 arithmetic of a trained box's bound overflows into inf and NaN.
MAX_COORDINATE_M = 1e6
JOINT_POLICIES = ("refuse", "clamp")
_LIMIT_TOLERANCE = 1e-6  # float32 rounding of the bounds


class RequestError(ValueError):
    """A request the server refuses: ``code`` is the gRPC status name to answer with
    ("INVALID_ARGUMENT" or "RESOURCE_EXHAUSTED"), ``message`` starts with the field."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code, self.message = code, message


def _invalid(message: str) -> RequestError:
    return RequestError("INVALID_ARGUMENT", message)


@dataclass(frozen=True)
class ModelSpec:
    """What validation needs of a model. Bounds are (m,) float64, -inf/+inf for a joint
    without limits; the trained range is the limits widened by the training margin."""

    n_joints: int
    n_links: int
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    trained_lower: np.ndarray
    trained_upper: np.ndarray


@dataclass(frozen=True)
class Limits:
    """The server's per-request limits and joint policy."""

    max_request_samples: int = 2**20  # B (paired) or B * N (cloud, collision)
    max_message_bytes: int = 64 * 2**20  # a response must fit in one message
    strict_joint_limits: bool = False  # check q against the limits whatever the request says
    # q beyond the trained joint range when not strict: "refuse" (INVALID_ARGUMENT naming
    # the joint) or "clamp" (into the range; the response's q_clamped is set)
    joint_domain: str = "refuse"

    def __post_init__(self) -> None:
        if self.joint_domain not in JOINT_POLICIES:
            raise ValueError(f"joint_domain must be one of {JOINT_POLICIES}, got {self.joint_domain!r}")


@dataclass(frozen=True)
class DistanceInputs:
    """A valid DistanceRequest: q (B, m) and points (B, 3) paired or (N, 3) cloud, float32,
    writable (q clamped in place where the policy says so)."""

    q: np.ndarray
    points: np.ndarray
    cloud: bool
    jacobian: bool
    point_gradient: bool
    min_over_links: bool
    q_clamped: bool
    smooth_min_temperature: float = 0.0  # metres; 0: the hard minimum


@dataclass(frozen=True)
class CollisionInputs:
    """A valid CheckCollisionRequest: q (B, m), obstacles (N, 3), float32, writable."""

    q: np.ndarray
    obstacles: np.ndarray
    safety_margin: float
    link_collided: bool
    q_clamped: bool


def _array(tensor: tensor_pb2.Tensor, name: str, shape: ShapeSpec) -> np.ndarray:
    """A float32 tensor of ``shape`` as a writable array, every value finite."""
    try:
        array = decode(tensor, expected_shape=shape, name=name, copy=True)
    except ArrayDecodeError as exc:
        raise _invalid(str(exc)) from None
    return array


def _check_finite(array: np.ndarray, name: str) -> None:
    finite = np.isfinite(array)
    if finite.all():
        return
    bad = ~finite
    where = tuple(int(i) for i in np.argwhere(bad)[0])
    raise _invalid(
        f"{name}: element {list(where)} is {array[where]}; every value must be finite "
        f"({int(bad.sum())} of {array.size} are not)"
    )


def _check_points(points: np.ndarray, name: str) -> None:
    """Every value finite and within MAX_COORDINATE_M: one comparison where all are (NaN
    compares false), else the two checks in turn for the message."""
    if (np.abs(points) <= MAX_COORDINATE_M).all():
        return
    _check_finite(points, name)
    _check_coordinates(points, name)


def _check_coordinates(points: np.ndarray, name: str) -> None:
    far = np.abs(points) > MAX_COORDINATE_M
    if far.any():
        where = [int(i) for i in np.argwhere(far)[0]]
        raise _invalid(
            f"{name}: element {where} is {float(points[tuple(where)]):.6g} m; every coordinate must be "
            f"within +-{MAX_COORDINATE_M:.0e} m of the robot's base (metres, base frame; "
            f"{int(far.sum())} of {points.size} are not)"
        )


def _check_samples(samples: int, what: str, limits: Limits) -> None:
    if samples > limits.max_request_samples:
        raise RequestError(
            "RESOURCE_EXHAUSTED",
            f"{what} = {samples} samples, over the server's limit of {limits.max_request_samples} "
            "per request; split the request",
        )


def _check_response_bytes(n_bytes: int, limits: Limits, hint: str) -> None:
    if n_bytes + _MESSAGE_OVERHEAD > limits.max_message_bytes:
        raise RequestError(
            "RESOURCE_EXHAUSTED",
            f"the response would be {n_bytes / 2**20:.1f} MiB, over the server's message limit of "
            f"{limits.max_message_bytes / 2**20:.1f} MiB; {hint}",
        )


def _enum(value: int, enum: Any, name: str, allowed: tuple[int, ...]) -> int:
    if value in allowed:
        return value
    names = " or ".join(enum.Name(v) for v in allowed)
    if value == 0:
        raise _invalid(f"{name}: required; set {names}")
    try:
        label = enum.Name(value)
    except ValueError:  # a value from a newer contract
        label = f"unknown value {value}"
    raise _invalid(f"{name}: {label} is not supported; expected {names}")


def _refuse_outside(
    q: np.ndarray, outside: np.ndarray, lower: np.ndarray, upper: np.ndarray, model: ModelSpec,
    name: str, range_name: str, why: str,
) -> None:
    b, j = (int(i) for i in np.argwhere(outside)[0])
    raise _invalid(
        f"{name}: element [{b}, {j}] = {float(q[b, j]):.6g} is outside the {range_name} "
        f"[{lower[j]:.6g}, {upper[j]:.6g}] of joint {model.joint_names[j]!r} "
        f"({why}; {int(outside.sum())} values outside in all)"
    )


def _check_joints(q: np.ndarray, model: ModelSpec, name: str, strict: bool, limits: Limits) -> bool:
    """Apply the joint policy to q (B, m) in place; True when some value was clamped.

    strict: refuse anything outside the joint limits. Otherwise refuse (or clamp, by
    ``limits.joint_domain``) what lies beyond the trained range, the limits widened by
    the training margin, where a network's output has no bound.
    """
    tol = _LIMIT_TOLERANCE
    if strict:
        outside = (q < model.lower - tol) | (q > model.upper + tol)  # (B, m)
        if outside.any():
            lower, upper = model.lower, model.upper
            _refuse_outside(q, outside, lower, upper, model, name, "limits", "strict_joint_limits")
        return False
    lower, upper = model.trained_lower, model.trained_upper
    outside = (q < lower - tol) | (q > upper + tol)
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


def _configurations(tensor: Any, name: str, model: ModelSpec) -> np.ndarray:
    """q (B, m) for ``model``; a wrong shape's message also names the model's joints, so that
    q for another model (the arm's 7 joints sent to an arm with a hand) says what is expected."""
    try:
        return _array(tensor, name, ("B", model.n_joints))
    except RequestError as exc:
        if exc.code != "INVALID_ARGUMENT" or "expected shape" not in exc.message:
            raise
        raise _invalid(f"{exc.message}; the model has {model.n_joints} joints, in this order: "
                       f"{', '.join(model.joint_names)}") from None


def check_distance(
    request: rndf_service_pb2.DistanceRequest, model: ModelSpec, limits: Limits, prefix: str = ""
) -> DistanceInputs:
    """Validate a DistanceRequest for ``model`` (its model_id already resolved). Raises
    RequestError. ``prefix`` is prepended to field names (e.g. "distance.")."""
    mode = _enum(request.point_mode, rndf_service_pb2.PointMode, prefix + "point_mode", (_PAIRED, _CLOUD))
    m, n_links = model.n_joints, model.n_links
    q = _configurations(request.q, prefix + "q", model)
    n_configs = q.shape[0]
    if mode == _PAIRED:
        points = _array(request.points, prefix + "points", ("B", 3))
        if points.shape[0] != n_configs:
            raise _invalid(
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
    temperature = request.smooth_min_temperature
    if not math.isfinite(temperature) or temperature < 0:
        raise _invalid(f"{prefix}smooth_min_temperature: must be finite and >= 0 metres (0: the hard "
                       f"minimum), got {temperature}")
    if temperature > 0 and not request.min_over_links:
        raise _invalid(f"{prefix}smooth_min_temperature: applies to the minimum over links; set "
                       f"min_over_links too (got smooth_min_temperature {temperature} without it)")
    _check_finite(q, prefix + "q")
    _check_points(points, prefix + "points")
    strict = request.strict_joint_limits or limits.strict_joint_limits
    clamped = _check_joints(q, model, prefix + "q", strict, limits)
    return DistanceInputs(
        q, points, mode == _CLOUD, request.return_jacobian, request.return_point_gradient,
        request.min_over_links, clamped, float(temperature),
    )


def check_collision(
    request: rndf_service_pb2.CheckCollisionRequest, model: ModelSpec, limits: Limits, prefix: str = ""
) -> CollisionInputs:
    """Validate a CheckCollisionRequest for ``model`` (raises like check_distance)."""
    q = _configurations(request.q, prefix + "q", model)
    obstacles = _array(request.obstacle_points, prefix + "obstacle_points", ("N", 3))
    margin = request.safety_margin
    if not math.isfinite(margin) or margin < 0:
        raise _invalid(f"{prefix}safety_margin: must be finite and >= 0 metres, got {margin}")
    n_configs, n_points = q.shape[0], obstacles.shape[0]
    _check_samples(n_configs * n_points, f"B x N = {n_configs} x {n_points}", limits)
    _check_finite(q, prefix + "q")
    _check_points(obstacles, prefix + "obstacle_points")
    strict = request.strict_joint_limits or limits.strict_joint_limits
    clamped = _check_joints(q, model, prefix + "q", strict, limits)
    return CollisionInputs(q, obstacles, float(margin), request.return_link_collided, clamped)
