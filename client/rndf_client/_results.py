"""What the client returns: frozen dataclasses of numpy arrays and plain values.

Shapes use B for configurations, m for joints, N for points and L for links
(``ModelInfo.link_names``). Arrays decoded from a response are read-only views
of its bytes (no copy); call ``.copy()`` to modify one.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

__all__ = [
    "Accuracy",
    "CollisionResult",
    "DistanceResult",
    "JointInfo",
    "ModelInfo",
    "ModelList",
    "PointMode",
]

PointMode = Literal["paired", "cloud"]


@dataclass(frozen=True)
class DistanceResult:
    """Signed distances from each link to each point, metres, negative inside.

    Leading axes P: ``(B,)`` in paired mode, ``(B, N)`` in cloud mode. The B axis
    is absent when ``q`` was passed as one configuration ``(m,)``, and in cloud
    mode the N axis is absent when ``points`` was one point ``(3,)``.

    Attributes:
        d: float32 ``(*P, L)``, or ``(*P,)`` with ``min_over_links`` (the minimum).
        closest_link: int32 ``(*P,)`` index into ``ModelInfo.link_names`` of the
            link attaining the minimum; only with ``min_over_links``, else None.
        jacobian: float32 dd/dq ``(*P, L, m)``, or ``(*P, m)`` with
            ``min_over_links`` (of the closest link); only when asked, else None.
        point_gradient: float32 dd/dp ``(*P, L, 3)``, or ``(*P, 3)`` with
            ``min_over_links``; only when asked, else None.
        mode: how points paired up with q: ``"paired"`` or ``"cloud"``.
        model_id: the model that answered.
        model_version: its version.
        q_clamped: some configuration lay beyond the model's trained joint range and
            was clamped into it (only from a server run with ``--joint-domain clamp``;
            by default such requests are refused with InvalidArgument).
    """

    d: np.ndarray
    closest_link: np.ndarray | None
    jacobian: np.ndarray | None
    point_gradient: np.ndarray | None
    mode: PointMode
    model_id: str
    model_version: str
    q_clamped: bool = False


@dataclass(frozen=True)
class CollisionResult:
    """Whether each configuration comes within the safety margin of the obstacles.

    Leading axis ``(B,)``, absent (numpy scalars) when ``q`` was one configuration.

    Attributes:
        collided: bool ``(B,)``: ``min_distance < safety_margin``.
        min_distance: float32 ``(B,)`` metres over links and obstacle points;
            +inf when there were no obstacle points.
        closest_link: int32 ``(B,)`` index into ``ModelInfo.link_names``; -1
            without obstacle points.
        closest_point: int32 ``(B,)`` index into the obstacle points; -1 without.
        link_collided: bool ``(B, L)`` per link; only with ``link_collided=True``.
        model_id: the model that answered.
        model_version: its version.
        q_clamped: as `DistanceResult.q_clamped`.
    """

    collided: np.ndarray
    min_distance: np.ndarray
    closest_link: np.ndarray
    closest_point: np.ndarray
    link_collided: np.ndarray | None
    model_id: str
    model_version: str
    q_clamped: bool = False


@dataclass(frozen=True)
class JointInfo:
    """One actuated joint, one column of q.

    Attributes:
        name: as in the URDF.
        type: ``"revolute"`` (radians), ``"continuous"`` (radians, no limits),
            ``"prismatic"`` (metres) or ``"unspecified"`` (unit unknown).
        lower, upper: position limits in the joint's unit; None when absent.
        trained_lower, trained_upper: the range the model was trained on (the limits
            widened by the training margin); q beyond it is refused by default. None
            when absent.
    """

    name: str
    type: str
    lower: float | None
    upper: float | None
    trained_lower: float | None = None
    trained_upper: float | None = None


@dataclass(frozen=True)
class Accuracy:
    """Errors of the signed distance against exact ground truth, metres.

    Attributes:
        rmse, mae, max_abs_error: metres, over every (q, point, link) sample; mae and
            max_abs_error are 0.0 where the model's evaluation did not record them.
        num_samples: (q, point) samples evaluated; 0 where not recorded.
        dataset: identifier (manifest hash) of the evaluation set.
        extra: further figures by name; the name ends with its unit (``_m``).
    """

    rmse: float
    mae: float
    max_abs_error: float
    num_samples: int
    dataset: str
    extra: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ModelInfo:
    """A model the server can evaluate: its robot, input and output order, accuracy.

    Attributes:
        id: the ``model_id`` to put in requests.
        version: checkpoint version.
        robot_name: the robot it describes.
        joints: the columns of q, in order (m entries).
        link_names: the link axis L of every output, in order.
        architecture: e.g. ``"rndf"`` or ``"mlp"``. Informational.
        accuracy: measured accuracy, or None when the checkpoint has none.
        compute_dtype, device: where and how the server computes. Informational.
        trained_box: (lower (3,), upper (3,)) corners (m, base frame) of the box the model
            was trained in, or None when the server reports none. Beyond it the server
            answers a lower bound of the distance from the model at the point's
            projection on the box, not the network's extrapolation.
    """

    id: str
    version: str
    robot_name: str
    joints: tuple[JointInfo, ...]
    link_names: tuple[str, ...]
    architecture: str = ""
    accuracy: Accuracy | None = None
    compute_dtype: str = ""
    device: str = ""
    trained_box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names of the m joints, in the column order of q."""
        return tuple(j.name for j in self.joints)

    @property
    def joint_limits(self) -> np.ndarray:
        """float64 ``(m, 2)``: lower and upper limit per joint, ±inf where absent."""
        return np.array(
            [
                [-math.inf if j.lower is None else j.lower, math.inf if j.upper is None else j.upper]
                for j in self.joints
            ],
            dtype=np.float64,
        ).reshape(len(self.joints), 2)

    @property
    def num_joints(self) -> int:
        """m, the number of columns of q."""
        return len(self.joints)

    @property
    def num_links(self) -> int:
        """L, the length of the link axis of the outputs."""
        return len(self.link_names)


@dataclass(frozen=True)
class ModelList:
    """Every model a server has loaded (ordered by id) and its default model's id.

    Iterating yields the `ModelInfo` entries; ``default_model_id`` is None when
    the server has no default (then every request must name a model).
    """

    models: tuple[ModelInfo, ...]
    default_model_id: str | None

    def __iter__(self) -> Iterator[ModelInfo]:
        return iter(self.models)

    def __len__(self) -> int:
        return len(self.models)
