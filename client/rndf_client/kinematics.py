"""ForwardKinematics on the wire: building its request, the one validation the server and
the in-process fake apply, and parsing its response into `KinematicsResult`.

    >>> result = client.forward_kinematics(q, jacobian=True)   # doctest: +SKIP
    >>> result.link_poses.shape, result.jacobian.shape          # doctest: +SKIP
    ((B, L, 4, 4), (B, L, 6, m))

Shapes: B configurations, m joints, L links (``ModelInfo.link_names``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rndf_client._errors import ProtocolError
from rndf_client._gen.rndf.v1 import kinematics_pb2
from rndf_client._messages import as_float32
from rndf_client.wire import (
    ArrayDecodeError,
    Limits,
    ModelSpec,
    RequestError,
    decode,
    encode,
)

__all__ = [
    "KinematicsInputs",
    "KinematicsResult",
    "build_forward_kinematics",
    "check_forward_kinematics",
    "parse_forward_kinematics",
]

_MESSAGE_OVERHEAD = 4096  # bytes kept for a response's non-tensor fields and framing


@dataclass(frozen=True)
class KinematicsResult:
    """Link poses (and geometric Jacobians) of the robot at each configuration.

    The B axis is absent when ``q`` was passed as one configuration ``(m,)``.

    Attributes:
        link_poses: float32 ``(B, L, 4, 4)``: link frame -> base frame, metres.
        jacobian: float32 ``(B, L, 6, m)``, base frame: rows 0-2 the linear velocity of
            each link frame's origin, rows 3-5 its angular velocity, per joint rate; only
            when asked, else None.
        model_id, model_version: the model that answered.
    """

    link_poses: np.ndarray
    jacobian: np.ndarray | None
    model_id: str
    model_version: str


@dataclass(frozen=True)
class KinematicsInputs:
    """A valid ForwardKinematicsRequest: q (B, m) float32, writable."""

    q: np.ndarray
    jacobian: bool


@dataclass(frozen=True)
class KinematicsPlan:
    """What parsing a response must know of its request."""

    n_configs: int
    jacobian: bool
    single: bool  # q was one configuration (m,): drop the B axis


def build_forward_kinematics(
    q: npt.ArrayLike, *, jacobian: bool, model_id: str | None
) -> tuple[kinematics_pb2.ForwardKinematicsRequest, KinematicsPlan]:
    """The request for ``q`` ((B, m) or (m,)) and its parse plan; ValueError names ``q``."""
    array = as_float32("q", q)
    single = array.ndim == 1
    if single:
        array = array[None, :]
    if array.ndim != 2:
        raise ValueError(f"q: expected shape (B, m) or (m,), got {array.shape}")
    request = kinematics_pb2.ForwardKinematicsRequest(
        model_id=model_id or "", q=encode(array), return_jacobian=jacobian
    )
    return request, KinematicsPlan(array.shape[0], jacobian, single)


def check_forward_kinematics(
    request: kinematics_pb2.ForwardKinematicsRequest, model: ModelSpec, limits: Limits
) -> KinematicsInputs:
    """Validate a ForwardKinematicsRequest for ``model``. Raises RequestError whose message
    starts with the field."""
    try:
        q = decode(request.q, expected_shape=("B", model.n_joints), name="q", copy=True)
    except ArrayDecodeError as exc:
        raise RequestError("INVALID_ARGUMENT", f"{exc} (joints: {', '.join(model.joint_names)})") from None
    finite = np.isfinite(q)
    if not finite.all():
        where = [int(i) for i in np.argwhere(~finite)[0]]
        raise RequestError(
            "INVALID_ARGUMENT",
            f"q: element {where} is {q[tuple(where)]}; every value must be finite "
            f"({int((~finite).sum())} of {q.size} are not)",
        )
    n_configs = q.shape[0]
    if n_configs > limits.max_request_samples:
        raise RequestError(
            "RESOURCE_EXHAUSTED",
            f"q: B = {n_configs} configurations, over the server's limit of "
            f"{limits.max_request_samples} per request; split the request",
        )
    floats = model.n_links * (16 + 6 * model.n_joints * request.return_jacobian)
    n_bytes = n_configs * floats * 4
    if n_bytes + _MESSAGE_OVERHEAD > limits.max_message_bytes:
        raise RequestError(
            "RESOURCE_EXHAUSTED",
            f"the response would be {n_bytes / 2**20:.1f} MiB, over the server's message limit of "
            f"{limits.max_message_bytes / 2**20:.1f} MiB; ask for fewer configurations",
        )
    return KinematicsInputs(q, request.return_jacobian)


def parse_forward_kinematics(
    response: kinematics_pb2.ForwardKinematicsResponse, plan: KinematicsPlan
) -> KinematicsResult:
    """The response as a `KinematicsResult`; ProtocolError when it does not fit the request."""
    try:
        poses = decode(response.link_poses, expected_shape=(plan.n_configs, "L", 4, 4), name="link_poses")
        jacobian = None
        if plan.jacobian:
            n_links = poses.shape[1]
            jacobian = decode(
                response.jacobian, expected_shape=(plan.n_configs, n_links, 6, "m"), name="jacobian"
            )
    except ArrayDecodeError as exc:
        raise ProtocolError(f"malformed ForwardKinematicsResponse: {exc}") from None
    if plan.single:
        poses = poses[0]
        jacobian = None if jacobian is None else jacobian[0]
    return KinematicsResult(poses, jacobian, response.model_id, response.model_version)
