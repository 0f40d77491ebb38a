"""The options of each query method, one frozen dataclass each, as every internal layer
takes them: the public methods build one from their keywords, the codec (`_messages`)
turns it into a request message and a parse plan.

A new Distance option goes into the proto, `DistanceOptions`, `_messages.build_distance`
(and the server's compute); the public methods only add its keyword.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from rndf_client._results import PointMode

__all__ = ["CollisionOptions", "DistanceOptions"]


@dataclass(frozen=True)
class DistanceOptions:
    """What a Distance query asks for besides q and the points; see `DistanceClient.distance`."""

    mode: PointMode | None = None  # None: inferred from the shapes
    jacobian: bool = False
    point_gradient: bool = False
    min_over_links: bool = False
    strict_joint_limits: bool = False
    model_id: str | None = None  # None: the stream's, the client's, else the server's default
    smooth_min_temperature: float = 0.0  # metres, with min_over_links; 0: the hard minimum

    def with_default_model(self, model_id: str | None) -> DistanceOptions:
        """These options with ``model_id`` where they name no model."""
        return self if self.model_id or not model_id else dataclasses.replace(self, model_id=model_id)


@dataclass(frozen=True)
class CollisionOptions:
    """What a CheckCollision query asks for besides q and the obstacles; see
    `DistanceClient.check_collision`."""

    safety_margin: float = 0.0
    link_collided: bool = False
    strict_joint_limits: bool = False
    model_id: str | None = None

    def with_default_model(self, model_id: str | None) -> CollisionOptions:
        """These options with ``model_id`` where they name no model."""
        return self if self.model_id or not model_id else dataclasses.replace(self, model_id=model_id)
